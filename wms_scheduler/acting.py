"""How a trained agent acts when it is deployed: one definition, used by evaluate, the WMS
node in act mode, the demo and the reproduction.

A PPO policy gives each robot a distribution over idle / storage / retrieval. Three ways to
turn it into a slot's decision (ACTING):

  deployed       the most probable action, made work-conserving: no free robot idles while
                 a task waits that no other robot takes. Every task the most probable
                 action gives a robot stays given; then, while tasks are left and free
                 robots idle, the (robot, kind) pair of highest probability among them takes
                 one (greedy). A young policy whose most probable action is "idle" (the
                 collapse of issue 14: 117 tasks waiting) cannot leave the queue to grow.
  most_probable  each robot's most probable action as it is (idling included)
  sample         drawn from the policy, as in training

"deployed" is the default everywhere a trained agent acts without learning. It gives up the
policy's choice to idle a free robot for a faster one to come; `most_probable` keeps it, and
`./wms evaluate --acting most_probable` measures what that choice is worth.
"""

from __future__ import annotations

import numpy as np

from sim_warehouse.kinds import IDLE, RETRIEVAL, STORAGE

ACTING = ("deployed", "most_probable", "sample")
DEFAULT_ACTING = "deployed"


def check_acting(name: str) -> str:
    """name, or ValueError of one line naming the known ones."""
    if name not in ACTING:
        raise ValueError(f"acting: {name!r}: expected one of {', '.join(ACTING)}")
    return name


def work_conserving(logp: np.ndarray, actions: np.ndarray, queue_len: np.ndarray,
                    free: np.ndarray) -> np.ndarray:
    """`actions` (N, K) with every task nobody takes given to a free idle robot.

    logp: (N, K, 3) masked log-probabilities; queue_len: (N, 2) tasks waiting per kind;
    free: (N, K) bool. A robot's request beyond what its queue holds is refused by the
    queues (it idles), so requests are counted against the queue: the first requests in
    fleet order are the ones granted (sim_warehouse.queues). Idle robots, and refused ones,
    then take the tasks left, the most probable (robot, kind) pair first.
    """
    out = np.asarray(actions, np.int8).copy()
    n, k = out.shape
    left = queue_len.astype(np.int64).copy()
    # requests the queues will grant, in fleet order; the rest are turned into idles
    for kind, q in ((STORAGE, 0), (RETRIEVAL, 1)):
        asks = (out == kind) & free
        granted = asks & (np.cumsum(asks, axis=1) <= left[:, q:q + 1])
        out[asks & ~granted] = IDLE
        left[:, q] -= granted.sum(1)
    score = np.where(free[..., None] & (out == IDLE)[..., None], logp[..., 1:3], -np.inf)
    score[left[:, None, :].repeat(k, 1) <= 0] = -np.inf
    rows = np.arange(n)
    for _ in range(k):                 # at most one robot assigned per row and pass
        flat = score.reshape(n, -1)
        best = flat.argmax(1)
        takes = np.isfinite(flat[rows, best])
        if not takes.any():
            break
        r, q = np.divmod(best, 2)
        r, q, at = r[takes], q[takes], rows[takes]
        out[at, r] = STORAGE + q
        score[at, r, :] = -np.inf
        left[at, q] -= 1
        full = left[at, q] <= 0
        score[at[full], :, q[full]] = -np.inf
    return out
