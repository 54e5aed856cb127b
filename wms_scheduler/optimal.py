"""The optimum of a small warehouse: the engine's slotted MDP, solved exactly.

With ``service_model: exponential`` the batched engine (sim_warehouse.engine) is, slot by
slot, a Markov decision process in

  state   (Q, busy flag of every robot) at the decision of a slot, Q = Q_I + Q_O;
  action  which free robots start a task (a start mask), at most Q of them;
  cost    Q right after the decision (what RunSummary.mean_queue averages);
  then    every busy robot k (those just started included) finishes within the slot with
          p_k = 1 - exp(-slot_s / E[X_k]), independently, and is free at the next decision
          (an Exp(E[X_k]) service still running at a slot's start ends within it with that
          probability, whatever has gone before); then Poisson(lambda slot_s) tasks arrive,
          lambda = lambda_I + lambda_O.

E[X_k] is the engine's own ``exp_mean_s``. Why the total Q is the whole state: service
time does not depend on the task's kind, its item's block or the robot's position
(exponential with one mean per robot), and the two arrival streams are independent of
the decisions, so the law of (Q, busy) after any decision depends only on how many tasks
leave and which robots start. No scheduler of the engine, however much it sees (the
split Q_I/Q_O, ages, positions, remaining service), can do better than the optimum of
this MDP; any start mask is realised in the engine by asking for kinds the queues can
grant (:class:`TablePolicy`).

The one approximation: Q is cut at ``q_max`` (arrivals beyond it are dropped). A dropped
task would have kept the queue one higher until the queue next emptied, so a small drop
rate moves the mean a lot more than its size suggests: :func:`evaluate` reports the
probability of standing at the cut and the drops per slot, and :func:`solve` charges each
drop (``SlotMDP.drop_cost``) so the optimum gains nothing by filling the queue to the cut.

:func:`solve` is relative value iteration for the least long-run average cost;
:func:`evaluate` gives a policy's exact average from the stationary distribution of its
chain (a linear solve). The heuristics of wms_scheduler.policies go onto the chain by
running their own code on views of every state with many splits of Q
(:func:`heuristic_start`), which also checks that what they start does not depend on
the split (the random policy's does: it is left to simulation).
"""

from __future__ import annotations

import time
from typing import NamedTuple

import numpy as np
from scipy import stats

from sim_warehouse.config import Layout, WarehouseConfig
from sim_warehouse.kinds import IDLE, RETRIEVAL, STORAGE
from sim_warehouse.queues import TaskQueues
from sim_warehouse.view import RobotArrays, SlotView, action_mask, build_view

from .policies import Policy

MAX_ROBOTS = 4
"""2^K busy masks and 2^K start masks; the dense kernel has (q_max + 1)^2 4^K entries"""

DEFAULT_Q_MAX = 80


class ModelError(ValueError):
    """A warehouse or policy the MDP cannot model; the message is one line saying why."""


class SlotMDP:
    """The slotted MDP of one warehouse with exponential service.

    States are indexed s = q * 2^K + busy, where bit k of the busy mask is robot k (fleet
    order); actions are start masks a = 0 .. 2^K - 1 (bit k: robot k starts a task).
    """

    def __init__(self, p_done, arrival_mean: float, q_max: int = DEFAULT_Q_MAX, *,
                 fleet: tuple[str, ...] | None = None, speed_mps=None,
                 layout: Layout | None = None, mean_service_s=None):
        self.p_done = np.asarray(p_done, dtype=np.float64).ravel()
        k = self.p_done.size
        if not 1 <= k <= MAX_ROBOTS:
            raise ModelError(f"{k} robots: the exact MDP takes 1 to {MAX_ROBOTS}")
        if not ((self.p_done > 0) & (self.p_done <= 1)).all():
            raise ModelError(f"p_done: {self.p_done.tolist()}: need 0 < p_k <= 1")
        if not (np.isfinite(arrival_mean) and arrival_mean >= 0):
            raise ModelError(f"arrival_mean: {arrival_mean!r}: need a rate >= 0")
        if q_max < k:
            raise ModelError(f"q_max: {q_max}: must be >= the number of robots ({k})")
        self.k, self.q_max = k, int(q_max)
        self.arrival_mean = float(arrival_mean)
        self.fleet = tuple(fleet) if fleet is not None else tuple(f"robot{i}" for i in range(k))
        # speeds only order the robots (fastest first, slowest first); p_done orders them alike
        self.speed_mps = np.asarray(speed_mps if speed_mps is not None else self.p_done, float)
        self.layout = layout or Layout()
        self.mean_service_s = None if mean_service_s is None else np.asarray(mean_service_s, float)
        """E[X_k] [s] where known (from a config); only for reports"""
        self.n_masks = 1 << k
        self.nq = self.q_max + 1
        self.n_states = self.nq * self.n_masks
        s = np.arange(self.n_states)
        self.q_of, self.busy_of = s // self.n_masks, s % self.n_masks
        masks = np.arange(self.n_masks)
        self.bits = (masks[:, None] >> np.arange(k)) & 1   # (2^K, K): robots in a mask
        self.popcount = self.bits.sum(1)
        self.post = self._post_states()
        self.T_A = _arrival_matrix(self.arrival_mean, self.q_max)
        self.T_B = self._completion_matrix()
        self.dropped = _poisson_excess(self.q_max - np.arange(self.nq), self.arrival_mean)
        """(q_max + 1,) expected arrivals the cut drops in a slot, by Q after the decision"""
        spare = max(float(self.p_done.sum()) - self.arrival_mean, 0.05 * float(self.p_done.sum()))
        self.drop_cost = 2.0 * self.q_max / spare
        """what :func:`solve` charges per dropped arrival: in the uncut system that task
        would keep Q one higher for about q_max / (sum p_k - lambda slot_s) slots (the time
        to drain the cut at the fleet's spare rate); twice that, so no policy profits from
        drops. It acts only near the cut, where the optimum hardly goes."""

    @classmethod
    def from_config(cls, cfg: WarehouseConfig, q_max: int = DEFAULT_Q_MAX) -> SlotMDP:
        """The MDP of one warehouse as the engine runs it (ModelError if it is not one)."""
        if cfg.service_model != "exponential":
            raise ModelError(f"{cfg.name}: service_model: {cfg.service_model!r}: the exact MDP "
                             "needs 'exponential' (memoryless service)")
        if cfg.n_robots > MAX_ROBOTS:
            raise ModelError(f"{cfg.name}: {cfg.n_robots} robots: the exact MDP takes at most "
                             f"{MAX_ROBOTS}")
        from sim_warehouse.engine import BatchEngine

        mean_s = BatchEngine([cfg], seed=0).exp_mean_s[0]
        return cls(-np.expm1(-cfg.slot_s / mean_s), float(cfg.rate_per_s.sum() * cfg.slot_s),
                   q_max, fleet=cfg.fleet, speed_mps=cfg.speeds_mps, layout=cfg.layout,
                   mean_service_s=mean_s)

    def index(self, q, busy):
        return np.asarray(q) * self.n_masks + np.asarray(busy)

    @property
    def load(self) -> float:
        """rho of the slotted system: arrivals per slot over sum p_k, the tasks the fleet can
        finish per slot (a robot done mid-slot waits for the next decision, so this is
        above the continuous lambda / sum mu_k of ``./wms analyze``)."""
        return self.arrival_mean / float(self.p_done.sum())

    def _post_states(self) -> np.ndarray:
        """(S, 2^K): post-decision state of every (state, start mask); -1 where infeasible
        (a busy robot started, or more robots started than tasks wait)."""
        a = np.arange(self.n_masks)[None, :]
        q, b = self.q_of[:, None], self.busy_of[:, None]
        ok = ((a & b) == 0) & (self.popcount[None, :] <= q)
        return np.where(ok, self.index(q - self.popcount[None, :], b | a), -1)

    def _completion_matrix(self) -> np.ndarray:
        """T_B[b, b']: busy mask b after the decision -> b' at the next decision."""
        t = np.ones((self.n_masks, self.n_masks))
        for k, p in enumerate(self.p_done):
            was, now = self.bits[:, k][:, None], self.bits[:, k][None, :]
            t *= np.where(was == 1, np.where(now == 1, 1 - p, p), 1.0 - now)
        return t

    def expect(self, h: np.ndarray) -> np.ndarray:
        """E[h(next state) | post-decision state], for every post-decision state: arrivals
        move Q (T_A), completions move the busy mask (T_B), independently."""
        return (self.T_A @ h.reshape(self.nq, self.n_masks) @ self.T_B.T).ravel()

    def kernel(self) -> np.ndarray:
        """(S, S) dense: post-decision state -> next state (the same product, as a matrix)."""
        return np.kron(self.T_A, self.T_B)

    def describe_state(self, s: int) -> str:
        busy = [self.robot_name(k) for k in range(self.k) if self.busy_of[s] >> k & 1]
        return f"Q={self.q_of[s]} busy=[{', '.join(busy)}]"

    def robot_name(self, k: int) -> str:
        return f"{self.fleet[k]}#{k}"


def _arrival_matrix(mean: float, q_max: int) -> np.ndarray:
    """T[q, q'] = P(min(q + A, q_max) = q'), A ~ Poisson(mean)."""
    q = np.arange(q_max + 1)
    jump = q[None, :] - q[:, None]
    t = np.where(jump >= 0, stats.poisson.pmf(np.maximum(jump, 0), mean), 0.0)
    t[:, -1] = stats.poisson.sf(q_max - q - 1, mean)  # P(A >= q_max - q): the cut lumps here
    return t


def _poisson_excess(room: np.ndarray, mean: float) -> np.ndarray:
    """E[(A - r)^+] for A ~ Poisson(mean), for every r of `room` (r >= 0)."""
    # E[(A - r)^+] = mean - r + E[(r - A)^+] = mean - r + sum_{j < r} (r - j) P(A = j)
    out = np.array([mean - r + float(((r - np.arange(r)) * stats.poisson.pmf(np.arange(r), mean))
                                     .sum()) for r in np.asarray(room, int)])
    return np.maximum(out, 0.0)  # rounding leaves -1e-16 where the excess is nil


# Solving --------------------------------------------------------------------------
class Solution(NamedTuple):
    gain: float              # optimal long-run mean cost per slot (queue + drop charge)
    gain_error: float        # half the final span of T h - h: |gain - optimum| <= this
    start: np.ndarray        # (S,) start mask of the optimal policy in every state
    bias: np.ndarray         # (S,) relative values h, h(empty, all free) = 0
    iterations: int
    seconds: float
    converged: bool


def solve(mdp: SlotMDP, tol: float = 1e-9, tau: float = 1.0, max_iter: int = 100_000,
          tie_tol: float = 1e-9) -> Solution:
    """Relative value iteration for the least long-run average cost.

    Iterates h <- h + tau (T h - h), h(empty, all free) pinned to 0, until the span of
    T h - h is below ``tol``: for any h, min and max of T h - h bracket the optimal gain.
    tau < 1 is the aperiodicity transform (tau = 1 is plain RVI). The policy is greedy in
    the final h; among start masks within ``tie_tol`` of the best it starts the most
    robots, then the lowest mask (the robots first in fleet order).
    """
    t0 = time.perf_counter()
    cost = mdp.q_of + mdp.drop_cost * mdp.dropped[mdp.q_of]  # of a post-decision state
    feasible = mdp.post >= 0
    post = np.where(feasible, mdp.post, 0)
    h = np.zeros(mdp.n_states)
    lo = hi = 0.0
    it, converged = 0, False
    while it < max_iter:
        it += 1
        value = cost + mdp.expect(h)
        d = np.where(feasible, value[post], np.inf).min(1) - h
        lo, hi = float(d.min()), float(d.max())
        if hi - lo < tol:
            converged = True
            break
        h = h + tau * d
        h -= h[0]
    q_sa = np.where(feasible, (cost + mdp.expect(h))[post], np.inf)
    best = q_sa.min(1, keepdims=True)
    near = q_sa <= best + tie_tol * np.maximum(1.0, np.abs(best))
    preference = (mdp.k - mdp.popcount) * mdp.n_masks + np.arange(mdp.n_masks)  # smaller first
    start = np.where(near, preference[None, :], np.iinfo(np.int64).max).argmin(1)
    return Solution((lo + hi) / 2, (hi - lo) / 2, start, h, it, time.perf_counter() - t0,
                    converged)


class Evaluation(NamedTuple):
    mean_queue: float         # long-run mean Q right after a decision
    stationary: np.ndarray    # (S,) distribution of the state at a decision
    at_cut: float             # P(Q = q_max at a decision)
    dropped_per_slot: float   # arrivals the cut drops, per slot
    idle_while_waiting: float  # P(after the decision a robot is free and a task waits)
    utilization: float        # mean fraction of robots busy right after the decision


def evaluate(mdp: SlotMDP, start: np.ndarray) -> Evaluation:
    """Exact long-run averages of the stationary policy with start mask start[s] in state s:
    its chain's stationary distribution from one linear solve (pi P = pi, sum pi = 1)."""
    post = _post_of(mdp, start)
    p = mdp.kernel()[post]                   # (S, S): state -> next state under the policy
    a = p.T - np.eye(mdp.n_states)
    a[-1] = 1.0                              # one balance equation is redundant: normalise
    rhs = np.zeros(mdp.n_states)
    rhs[-1] = 1.0
    try:
        pi = np.linalg.solve(a, rhs)
    except np.linalg.LinAlgError:
        raise ModelError("policy: its chain has no unique stationary distribution") from None
    pi = np.maximum(pi, 0.0)                 # round-off below 0 in states never visited
    pi /= pi.sum()
    qp, bp = mdp.q_of[post], mdp.busy_of[post]
    free_left = mdp.popcount[bp] < mdp.k
    return Evaluation(float(pi @ qp), pi, float(pi[mdp.q_of == mdp.q_max].sum()),
                      float(pi @ mdp.dropped[qp]), float(pi[free_left & (qp > 0)].sum()),
                      float(pi @ mdp.popcount[bp]) / mdp.k)


def window_mean(mdp: SlotMDP, start: np.ndarray, warmup: int, slots: int) -> float:
    """Exact expected mean Q over the decisions warmup .. slots - 1 of a run from empty (what
    RunSummary.mean_queue averages with that warm-up): the state's law pushed slot by slot."""
    post = _post_of(mdp, start)
    pi = np.zeros(mdp.n_states)
    pi[0] = 1.0
    total = 0.0
    for t in range(slots):
        after = np.bincount(post, weights=pi, minlength=mdp.n_states)   # post-decision law
        if t >= warmup:
            total += float(after @ mdp.q_of)
        pi = (mdp.T_A.T @ after.reshape(mdp.nq, mdp.n_masks) @ mdp.T_B).ravel()
    return total / (slots - warmup)


def _post_of(mdp: SlotMDP, start: np.ndarray) -> np.ndarray:
    """(S,) post-decision state of every state under the start masks; ModelError if one is
    infeasible."""
    start = np.asarray(start, np.int64)
    post = mdp.post[np.arange(mdp.n_states), start]
    if (post < 0).any():
        s = int(np.flatnonzero(post < 0)[0])
        raise ModelError(f"policy: infeasible start mask {start[s]} in {mdp.describe_state(s)}")
    return post


# Policies on the chain --------------------------------------------------------------
def priority_start(mdp: SlotMDP, order) -> np.ndarray:
    """Start masks of the never-idle policy that gives the waiting tasks to the free robots
    in the priority `order` (a permutation of the robots)."""
    start = np.zeros(mdp.n_states, np.int64)
    taken = np.zeros(mdp.n_states, np.int64)
    for r in order:
        go = ((mdp.busy_of >> r & 1) == 0) & (taken < mdp.q_of)
        start |= go.astype(np.int64) << r
        taken += go
    return start


def fastest_free(mdp: SlotMDP) -> np.ndarray:
    """Never idle, tasks to the fastest free robots (ties in fleet order)."""
    return priority_start(mdp, np.argsort(-mdp.speed_mps, kind="stable"))


def slowest_free(mdp: SlotMDP) -> np.ndarray:
    """Never idle, tasks to the slowest free robots: the worst never-idle order, a reference."""
    return priority_start(mdp, np.argsort(mdp.speed_mps, kind="stable"))


def _splits(q: int, k: int) -> list[int]:
    """Values of Q_I to try for a queue of Q = q: all of them while a robot's choice could
    see every one (q <= 2K + 2); beyond, both extremes, the middle and K from each end."""
    if q <= 2 * k + 2:
        return list(range(q + 1))
    return sorted({0, 1, k, q // 2, q - k, q - 1, q})


def state_views(mdp: SlotMDP, seed: int = 0) -> tuple[np.ndarray, SlotView, TaskQueues]:
    """SlotView rows for every state, one per split Q_I + Q_O = Q of its queue (:func:`_splits`).

    Returns the state of each row, the view and its queues. Arrival times (hence which
    queue's head is older), items' blocks, robots' positions and the last slot's arrivals
    and dispatches are random (seeded): a policy of (Q, busy) must start the same robots
    whatever they are.
    """
    rng = np.random.default_rng(seed)
    per_q = [_splits(q, mdp.k) for q in range(mdp.nq)]
    state = np.concatenate([np.repeat(s, len(per_q[q])) for s, q in enumerate(mdp.q_of)])
    qi = np.concatenate([per_q[q] for q in mdp.q_of])
    counts = np.stack([qi, mdp.q_of[state] - qi], axis=1)           # (N, 2) Q_I, Q_O
    n, k, lay = state.size, mdp.k, mdp.layout
    queues = TaskQueues(n, capacity=mdp.nq)
    env = np.repeat(np.repeat(np.arange(n), 2), counts.ravel())
    kind = np.repeat(np.tile([STORAGE, RETRIEVAL], n), counts.ravel())
    arrival = rng.random(env.size) * 1000.0
    order = np.lexsort((arrival, kind, env))  # push wants each queue in arrival order
    env, kind, arrival = env[order], kind[order], arrival[order]
    rows = rng.integers(1, lay.P + 1, env.size).astype(np.int16)
    cols = rng.integers(1, lay.Q + 1, env.size).astype(np.int16)
    queues.push(env, np.arange(1, env.size + 1), kind, rows, cols, arrival)
    free = ((mdp.busy_of[state][:, None] >> np.arange(k)) & 1) == 0
    robots = RobotArrays(free, np.broadcast_to(mdp.speed_mps, (n, k)).copy(), np.zeros((n, k)),
                         np.where(free, 0.0, 50.0), rng.integers(0, lay.P + 1, (n, k), np.int16),
                         rng.integers(0, lay.Q + 1, (n, k), np.int16))
    view = build_view(0, 1000.0, queues, robots, rng.poisson(1.0, (n, 2)),
                      rng.integers(0, 2, (n, 2)))
    return state, view, queues


class StartMasks(NamedTuple):
    start: np.ndarray       # (S,) the start mask most views of each state gave
    agreement: np.ndarray   # (S,) the fraction of the state's views that gave it


def policy_start_masks(mdp: SlotMDP, policy: Policy, seeds=(0,)) -> StartMasks:
    """What a policy function (view, mask) -> actions starts in every state: its own code run
    on :func:`state_views` of each seed, its requests granted by the queues' own rule
    (TaskQueues.dispatch). Where agreement < 1 the policy looks at more than (Q, busy)
    (the split, ages, positions, its random draws) and ``start`` is its most common choice.
    """
    votes = np.zeros((mdp.n_states, mdp.n_masks), np.int64)
    for seed in seeds:
        state, view, queues = state_views(mdp, seed)
        actions = np.asarray(policy(view, action_mask(view)))
        granted = queues.dispatch(actions, view.robots.free).kind
        started = ((granted != IDLE).astype(np.int64) << np.arange(mdp.k)).sum(1)
        np.add.at(votes, (state, started), 1)
    return StartMasks(votes.argmax(1), votes.max(1) / votes.sum(1))


def heuristic_start(mdp: SlotMDP, name: str, seeds=(0, 1, 2)) -> np.ndarray:
    """Start masks of a heuristic of wms_scheduler.policies; ModelError unless it starts the
    same robots in every view of a state (a policy of (Q, busy), so this chain is exact)."""
    from .policies import make_policy

    votes = [policy_start_masks(mdp, make_policy(name, mdp.layout, seed=s), (s,)) for s in seeds]
    start = votes[0].start
    for v in votes:
        bad = np.flatnonzero((v.agreement < 1) | (v.start != start))
        if bad.size:
            raise ModelError(f"{name}: starts different robots in {mdp.describe_state(bad[0])} "
                             "as the split Q_I/Q_O or its random draws change: not a policy of "
                             "(Q, busy robots)")
    return start


class TablePolicy:
    """A table of start masks as a policy function (view, mask) -> actions (N, K).

    Looks up (min(Q, q_max), busy flags); the robots to start ask, in fleet order, for
    storage while storage tasks are left, then for retrieval, so the queues grant every
    request (the kinds are immaterial under exponential service).
    """

    def __init__(self, mdp: SlotMDP, start: np.ndarray):
        self.mdp = mdp
        self.start = np.asarray(start, np.int64)

    def __call__(self, view: SlotView, mask: np.ndarray) -> np.ndarray:
        m = self.mdp
        if view.n_robots != m.k:
            raise ValueError(f"view has {view.n_robots} robots, the policy {m.k}")
        q = np.minimum(view.queue_len.sum(1), m.q_max)
        busy = ((~view.robots.free).astype(np.int64) << np.arange(m.k)).sum(1)
        go = m.bits[self.start[m.index(q, busy)]].astype(bool)            # (N, K)
        nth = np.cumsum(go, axis=1)                                        # 1-based rank
        storage = nth <= view.queue_len[:, :1]
        return np.where(go, np.where(storage, STORAGE, RETRIEVAL), IDLE).astype(np.int8)


# Describing a policy -----------------------------------------------------------------
class Threshold(NamedTuple):
    busy: tuple[int, ...]     # robots busy at the decision
    robot: int                # a free robot
    starts_from: int | None   # it starts a task iff Q >= this (None: not at any Q <= q_limit)
    monotone: bool            # False: it starts at some Q and not at a larger one


def thresholds(mdp: SlotMDP, start: np.ndarray, q_limit: int | None = None) -> list[Threshold]:
    """For every busy pattern and free robot, from which Q (before the decision) the policy
    gives that robot a task, looking at Q <= q_limit (default: half the cut, away from
    where the cut shapes the policy)."""
    q_limit = mdp.q_max // 2 if q_limit is None else q_limit
    out = []
    for b in range(mdp.n_masks):
        sel = (mdp.busy_of == b) & (mdp.q_of <= q_limit)
        for r in range(mdp.k):
            if b >> r & 1:
                continue
            works = (start[sel] >> r & 1).astype(bool)    # by Q = 0 .. q_limit
            first = int(np.argmax(works)) if works.any() else None
            monotone = first is None or bool(works[first:].all())
            out.append(Threshold(tuple(int(i) for i in np.flatnonzero(mdp.bits[b])), r, first,
                                 monotone))
    return out


# PPO on the small preset (test/test_optimal.py, ./wms reproduce): overrides of Table I's
# PPOConfig that got within the test's time on this machine: eq 11's reward (its dispatch
# term marks a needless idle at once; with -Q, the objective itself, 2 of 7 seeds ended 34%
# and 115% above the optimum), a smaller network, no entropy bonus, a learning rate
# annealed to 0, a short discount; 150 updates (at 100, 1 of 4 seeds diverged).
SMALL_PPO_ENVS, SMALL_PPO_UPDATES = 16, 150
SMALL_PPO = dict(rollout_steps=128, minibatch_size=256, learning_rate=3e-4, ent_coef=0.0,
                 gamma=0.95, clip_vloss=False, anneal_lr=True, hidden=(64, 64, 64))
