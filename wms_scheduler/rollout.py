"""Rollout (Bertsekas): a non-learning reference for how much better than a heuristic any
scheduler can do, one step of policy iteration on the base heuristic by simulation.

At each decision, for every warehouse of the batch, a few candidate decisions: those of
the deterministic heuristics (CANDIDATES, the base first) and, for each, its variant
that leaves the slowest assigned robot idle, deduplicated. Each candidate is applied in
copies of the warehouse, which then run H - 1 more slots under the base heuristic in
S sampled futures; the candidate with the lowest mean cost is taken if it beats the
base's own decision by more than `margin` standard errors. The cost is the after-decision
waiting count (eq 10's Q, what `evaluate` reports as mean_queue) summed over the H slots;
the time-average count would rank the candidates alike, since it adds the same in-slot
arrivals to each. Every candidate of a warehouse sees the same S futures (common random
numbers), so the comparison is paired, and the base's own decision is always a
candidate: no worse than the base by construction, up to simulation noise and the
horizon's truncation. A warehouse whose candidates all agree (nothing waits, no robot
is free, one sensible choice) is not simulated.

What the copies know: only the SlotView, as a WMS would. Robots' positions, freedom and
remaining service are the view's; a queue's first K tasks are the view's heads, the
unseen rest are sampled as arrivals are (blocks uniform, arrival times within the time
since the last head); future arrivals are Poisson at the configuration's rates. So the
policy runs unchanged in the WMS node and in-process, and never reads the true engine.

All copies (warehouses x candidates x futures) are rows of ONE BatchEngine, stepped H
slots together. The engine is built from the configuration with zero arrival rates (the
futures are pushed into its queues slot by slot instead, so they are common to the
candidates), and each decision loads the copies' state with load_state_dict; engines are
kept per batch size, rounded up to a multiple of _BUCKET (the padding rows are empty
warehouses). Under the exponential service model the copies' service times are the
engine's own draws, not common to the candidates: noisier, still unbiased.
"""

from __future__ import annotations

import numpy as np

from sim_warehouse.config import WarehouseConfig
from sim_warehouse.engine import BatchEngine
from sim_warehouse.kinds import IDLE, STORAGE
from sim_warehouse.state_file import rng_state
from sim_warehouse.view import SlotView, action_mask

from .policies import REFERENCES, make_policy

#: the deterministic heuristics whose decisions are candidates (the base is put first)
CANDIDATES = ("nearest", "fcfs_fastest", "longest_queue")
#: horizon H [slots], futures S, base heuristic and margin [standard errors]: H 10 to 40 and
#: S 4 to 8 did alike on paper_heavy warehouse 1 (6 episodes), so the cheapest (README)
HORIZON, SAMPLES, BASE, MARGIN = 10, 8, "nearest", 1.0
_BUCKET = 64


def idle_slowest(actions: np.ndarray, speed: np.ndarray) -> np.ndarray:
    """The decision with its slowest assigned robot (the last in fleet order among equals)
    left idle; unchanged where no robot is assigned."""
    assigned = actions != IDLE
    # slowest first, later robots before earlier ones at equal speed
    key = np.where(assigned, speed - 1e-9 * np.arange(speed.shape[-1]), np.inf)
    slowest = key.argmin(-1)
    out = actions.copy()
    rows = np.arange(actions.shape[0])
    out[rows, slowest] = np.where(assigned.any(-1), IDLE, actions[rows, slowest])
    return out


class Rollout:
    """The rollout policy of one configuration (its layout, slot, rates and service model;
    every row of a view it is given is this warehouse). ValueError for bad parameters.

    margin: a candidate replaces the base's decision only when its mean paired gain over
    the S futures exceeds `margin` standard errors (0: the plain minimum), so the noise of
    a few futures does not pick among near-ties."""

    def __init__(self, cfg: WarehouseConfig, horizon: int = HORIZON, samples: int = SAMPLES,
                 base: str = BASE, margin: float = MARGIN, seed: int = 0):
        if horizon < 1 or samples < 1 or margin < 0:
            raise ValueError(f"rollout: horizon {horizon} and samples {samples} must be >= 1, "
                             f"margin {margin} >= 0")
        self.cfg, self.horizon, self.samples, self.margin = cfg, horizon, samples, margin
        self.base = make_policy(base, cfg.layout, seed)
        self.heuristics = [self.base] + [make_policy(n, cfg.layout)
                                         for n in CANDIDATES if n != base]
        self.quiet = cfg.replace(rate_storage_per_min=0.0, rate_retrieval_per_min=0.0)
        self.rng = np.random.default_rng(seed)
        self.seed = seed
        self.engines: dict[int, tuple[BatchEngine, dict[str, np.ndarray]]] = {}

    def candidates(self, view: SlotView, mask: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(N, C, K) candidate decisions, the base's first, and (N, C) which are not
        repeats of an earlier one."""
        decided = [h(view, mask) for h in self.heuristics]
        speed = view.robots.speed_mps
        cands = np.stack(decided + [idle_slowest(a, speed) for a in decided], 1)
        same = (cands[:, :, None, :] == cands[:, None, :, :]).all(-1)            # (N, C, C)
        return cands, ~np.tril(same, -1).any(-1)

    def __call__(self, view: SlotView, mask: np.ndarray) -> np.ndarray:
        cands, unique = self.candidates(view, mask)
        out = cands[:, 0].copy()
        rows = np.flatnonzero(unique.sum(1) > 1)
        if rows.size:
            pair_row, pair_cand = np.nonzero(unique[rows])          # (row, candidate) pairs
            cost = self.costs(view, rows[pair_row], cands[rows[pair_row], pair_cand])
            # paired with the base (candidate 0, each row's first pair) on the same futures
            diff = cost - cost[np.flatnonzero(pair_cand == 0)][pair_row]
            mean = diff.mean(1)
            se = diff.std(1, ddof=1) / np.sqrt(self.samples) if self.samples > 1 else 0 * mean
            gain = np.zeros(unique.shape)
            gain[rows[pair_row], pair_cand] = np.where(mean + self.margin * se < 0, mean, 0.0)
            out[rows] = cands[rows, gain[rows].argmin(1)]           # ties: the earlier one
        return out

    def costs(self, view: SlotView, pair_row: np.ndarray, first: np.ndarray) -> np.ndarray:
        """(pairs, S): the cost of decision first[p] (K,) in view row pair_row[p] (sorted),
        then the base, in each of the S futures of that row (common to its pairs)."""
        s, cfg = self.samples, self.cfg
        rows, row_of_pair, per_row = np.unique(pair_row, return_inverse=True,
                                               return_counts=True)
        copy_row = np.repeat(pair_row, s)             # copy = (pair, future), future fastest
        fut_of = np.repeat(row_of_pair, s) * s + np.tile(np.arange(s), pair_row.size)
        m = copy_row.size
        engine, empty = self._engine(m)
        state = _copies_state(view, empty, copy_row, fut_of, rows.size * s, cfg, self.rng)
        state["rng"] = rng_state(engine.rng)          # its exponential draws run on
        engine.load_state_dict(state)
        pushes = _futures(rows.size, s, self.horizon - 1, per_row, cfg, view.now_s, self.rng)
        actions = np.full((engine.n, engine.k), IDLE, np.int8)
        actions[:m] = np.repeat(first, s, axis=0)
        total = np.zeros(engine.n)
        for h in range(self.horizon):
            if h:
                v = engine.view()
                actions = self.base(v, action_mask(v))
            total += engine.step(actions).queue_after.sum(1)
            if h < self.horizon - 1:
                engine.queues.push(*pushes[h])
        return total[:m].reshape(-1, s)

    def _engine(self, m: int) -> tuple[BatchEngine, dict[str, np.ndarray]]:
        """An engine of at least m copies (a multiple of _BUCKET), kept, with its empty state."""
        size = -(-m // _BUCKET) * _BUCKET
        if size not in self.engines:
            engine = BatchEngine([self.quiet] * size, self.seed)
            self.engines[size] = engine, engine.state_dict()
        return self.engines[size]


def reference_policy(name: str, cfg: WarehouseConfig, seed: int = 0) -> Rollout:
    """A policy of policies.REFERENCES by name, with its default parameters."""
    if name not in REFERENCES:
        raise ValueError(f"policy: {name!r}: not a reference (known: {', '.join(REFERENCES)})")
    return Rollout(cfg, seed=seed)


def _copies_state(view: SlotView, empty: dict[str, np.ndarray], copy_row: np.ndarray,
                  fut_of: np.ndarray, futures: int, cfg: WarehouseConfig,
                  rng: np.random.Generator) -> dict[str, np.ndarray]:
    """The engine state whose first copies are the view's rows `copy_row`, each queue
    filled past its K known heads with tasks sampled once per future (`fut_of`)."""
    m, depth = copy_row.size, view.head_valid.shape[2]
    r = view.robots
    d = dict(empty)
    busy = ~r.free[copy_row]
    for name, value in (("busy", busy), ("remaining_s", r.remaining_s[copy_row]),
                        ("row", r.row[copy_row]), ("col", r.col[copy_row]),
                        ("task_kind", np.where(busy, STORAGE, IDLE))):
        d[name] = d[name].copy()
        d[name][:m] = value
    d["slot"] = np.array(view.slot, np.int64)
    length = view.queue_len[copy_row].astype(np.int64)                 # (m, 2)
    cap = max(int(length.max()), 1)
    pos = np.arange(cap)
    known = pos < depth
    # the unseen tasks: blocks uniform, arrival times after the last head's, in order
    shape = (futures, 2, cap)
    row = rng.integers(1, cfg.layout.P + 1, shape)[fut_of]
    col = rng.integers(1, cfg.layout.Q + 1, shape)[fut_of]
    last = view.head_arrival_s[copy_row, :, -1:]
    last = np.where(np.isfinite(last), last, view.now_s)
    arrival = last + np.sort(rng.random(shape), -1)[fut_of] * (view.now_s - last)
    task_id = np.zeros((m, 2, cap), np.int64)
    for name, head, fill in (("row", view.head_row, row), ("col", view.head_col, col),
                             ("arrival_s", view.head_arrival_s, arrival),
                             ("task_id", view.head_task_id, task_id)):
        filled = fill.astype(np.float64)
        filled[..., known] = head[copy_row][..., : min(cap, depth)]
        whole = np.zeros((len(d["busy"]), 2, cap), d[f"queue.{name}"].dtype)
        whole[:m] = filled
        d[f"queue.{name}"] = whole
    d["queue.head"] = np.zeros_like(d["queue.head"])
    d["queue.tail"] = np.zeros_like(d["queue.tail"])
    d["queue.tail"][:m] = length
    return d


def _futures(rows: int, s: int, slots: int, per_row: np.ndarray, cfg: WarehouseConfig,
             now_s: float, rng: np.random.Generator) -> list[tuple]:
    """The arrivals of each of `slots` slots as TaskQueues.push arguments for the copies:
    drawn once per (contested row, future) and pushed into each candidate's copy of it."""
    counts = rng.poisson(cfg.rate_per_s * cfg.slot_s, size=(slots, rows, s, 2))
    n = int(counts.sum())
    group = np.repeat(np.arange(counts.size), counts.ravel())     # (slot, row, future, kind)
    slot, row, fut, q = np.unravel_index(group, counts.shape)
    block_row = rng.integers(1, cfg.layout.P + 1, n)
    block_col = rng.integers(1, cfg.layout.Q + 1, n)
    offset = rng.random(n)
    order = np.lexsort((offset, group))
    slot, row, fut, q = slot[order], row[order], fut[order], q[order]
    block_row, block_col, offset = block_row[order], block_col[order], offset[order]
    # one copy per candidate of the row: copy index = (first pair of the row + c) * s + future
    first_pair = np.cumsum(per_row) - per_row
    reps = per_row[row]
    task = np.repeat(np.arange(n), reps)
    cand = np.arange(task.size) - np.repeat(np.cumsum(reps) - reps, reps)
    env = (first_pair[row[task]] + cand) * s + fut[task]
    at = now_s + (slot[task] + offset[task]) * cfg.slot_s
    bounds = np.searchsorted(slot[task], np.arange(slots + 1))
    fields = (env, np.zeros(task.size, np.int64), q[task] + STORAGE, block_row[task],
              block_col[task], at)
    return [tuple(f[a:b] for f in fields) for a, b in zip(bounds[:-1], bounds[1:])]
