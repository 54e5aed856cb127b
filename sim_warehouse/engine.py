"""The batched warehouse engine: N independent warehouses stepped together with numpy.

N = 1 inside a sim_warehouse node, N in the thousands for training. All warehouses of
one engine share the layout, fleet size and slot length; speeds and arrival rates may
differ. One numpy Generator drives the batch, so a trajectory is fixed by (configs, seed).

One slot t, in order:
  1. the decision: free robots take the next task of the kind they were given (FCFS,
     over-assignment granted in fleet order; see sim_warehouse.queues);
  2. each dispatched task gets its service time from the robot's route (layout.route_m)
     and speed, plus pick-and-place time (or an exponential time of the same mean);
  3. time advances slot_s; a robot whose task ends within the slot is free at the next
     decision, so a task occupies its robot for a whole number of slots;
  4. Poisson storage and retrieval arrivals of the slot join the queues, items uniform
     over the P x Q blocks, arrival times uniform within the slot.
Robots start free at the stations' corner and the queues start empty.

state_dict() is everything that changes as the engine runs, as named arrays (the random
stream's state included), so a checkpoint holds no pickled engine; load_state_dict() on an
engine of the same configs goes on exactly where the saved one was.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import NamedTuple

import numpy as np

from . import layout as travel
from .config import WarehouseConfig
from .kinds import IDLE, RETRIEVAL, STORAGE
from .queues import Dispatch, TaskQueues
from .state_file import rng_state, set_rng_state
from .trace import ArrivalTrace
from .view import RobotArrays, SlotView, build_view

_EPS_S = 1e-9  # a task ending exactly on a slot boundary frees its robot at that boundary
#: what state_dict saves besides the RNG, the slot and the last events: the engine's arrays
_STATE = ("next_task_id", "busy", "remaining_s", "task_id", "task_kind", "service_s", "wait_s",
          "row", "col", "last_arrivals", "last_dispatched")
#: and the queues' (their capacity is the arrays' last axis)
_QUEUE_STATE = ("head", "tail", "task_id", "row", "col", "arrival_s")


class Events(NamedTuple):
    """Flat event lists of one slot (index arrays into the batch)."""

    arrival_env: np.ndarray
    arrival_task: np.ndarray
    arrival_kind: np.ndarray
    arrival_row: np.ndarray
    arrival_col: np.ndarray
    arrival_s: np.ndarray
    done_env: np.ndarray
    done_robot: np.ndarray
    done_task: np.ndarray
    done_kind: np.ndarray
    done_service_s: np.ndarray
    done_wait_s: np.ndarray


class StepResult(NamedTuple):
    dispatch: Dispatch           # what the decision took from the queues
    queue_after: np.ndarray      # (N, 2) waiting right after the decision (before arrivals)
    completed: np.ndarray        # (N, 2) storage / retrieval tasks finished during the slot
    arrivals: np.ndarray         # (N, 2) arrived during the slot
    events: Events


class BatchEngine:
    def __init__(self, configs: list[WarehouseConfig], seed: int = 0,
                 traces: Sequence[ArrivalTrace] | None = None):
        """traces: one per warehouse, its recorded arrivals instead of Poisson draws
        (sim_warehouse.trace); the random stream then draws no arrivals."""
        if not configs:
            raise ValueError("BatchEngine needs at least one warehouse config")
        first = configs[0]
        for c in configs[1:]:
            if (c.layout, c.n_robots, c.slot_s) != (first.layout, first.n_robots, first.slot_s):
                raise ValueError("one engine needs one layout, fleet size and slot length; "
                                 f"{c.name} differs from {first.name}")
        self.configs = list(configs)
        self.layout = first.layout
        self.slot_s = first.slot_s
        self.n, self.k = len(configs), first.n_robots
        self.speed = np.stack([c.speeds_mps for c in configs])
        self.pick_place = np.stack([c.pick_place_s for c in configs])
        self.type_index = np.stack([c.type_index for c in configs])
        self.rate = np.stack([c.rate_per_s for c in configs])  # (N, 2) per second
        self.exponential = np.array([c.service_model == "exponential" for c in configs])
        storage_fraction = np.array([
            r[0] / r.sum() if r.sum() > 0 else 0.5 for r in self.rate])
        mean_route = np.array([travel.mean_route_m(self.layout, p) for p in storage_fraction])
        # exponential model: the same mean as the long-run route model
        self.exp_mean_s = mean_route[:, None] / self.speed + self.pick_place
        self.rng = np.random.default_rng(seed)
        if traces is not None:
            if len(traces) != len(configs):
                raise ValueError(f"{len(traces)} arrival traces for {len(configs)} warehouses")
            for trace, cfg in zip(traces, configs):
                trace.check(cfg)
        self.traces = None if traces is None else list(traces)
        # slot numbers, simulated time and task ids run on across episodes
        self.slot = 0
        self.next_task_id = np.ones(self.n, np.int64)
        self.reset()

    # State ------------------------------------------------------------------------
    def reset(self) -> SlotView:
        """Empty queues, robots free at the stations. The random stream, the slot number
        and the task ids run on, so slots and task ids stay unique within a run."""
        n, k = self.n, self.k
        self.queues = TaskQueues(n)
        self.busy = np.zeros((n, k), bool)
        self.remaining_s = np.zeros((n, k))
        self.task_id = np.zeros((n, k), np.int64)
        self.task_kind = np.zeros((n, k), np.int8)
        self.service_s = np.zeros((n, k))
        self.wait_s = np.zeros((n, k))
        self.row = np.zeros((n, k), np.int16)
        self.col = np.zeros((n, k), np.int16)
        self.last_arrivals = np.zeros((n, 2), np.int64)
        self.last_dispatched = np.zeros((n, 2), np.int64)
        self.last_events = _no_events()
        return self.view()

    @property
    def now_s(self) -> float:
        return self.slot * self.slot_s

    def robots(self) -> RobotArrays:
        return RobotArrays(~self.busy, self.speed, self.pick_place, self.remaining_s.copy(),
                           self.row.copy(), self.col.copy())

    def view(self) -> SlotView:
        return build_view(self.slot, self.now_s, self.queues, self.robots(),
                          self.last_arrivals, self.last_dispatched)

    # Saving -----------------------------------------------------------------------
    def state_dict(self) -> dict[str, np.ndarray]:
        """Everything that changes as the engine runs, as named arrays (copies)."""
        d = {"rng": rng_state(self.rng), "slot": np.array(self.slot, np.int64),
             **{name: getattr(self, name) for name in _STATE},
             **{f"queue.{name}": getattr(self.queues, name) for name in _QUEUE_STATE},
             **{f"events.{name}": a for name, a in self.last_events._asdict().items()}}
        return {name: np.array(a) for name, a in d.items()}

    def load_state_dict(self, d: Mapping[str, np.ndarray]) -> None:
        """Continue from a :meth:`state_dict` of an engine of the same configs; ValueError
        naming the first missing or misshapen array, and nothing changes then."""

        def get(name: str, like: np.ndarray | None = None) -> np.ndarray:
            if name not in d:
                raise ValueError(f"engine state: {name} missing")
            a = np.asarray(d[name])
            if like is None:
                return a.copy()
            if a.shape != like.shape:
                raise ValueError(f"engine state: {name} of shape {a.shape}, expected "
                                 f"{like.shape}")
            return a.astype(like.dtype)

        shape = np.shape(d["queue.task_id"]) if "queue.task_id" in d else ()
        queues = TaskQueues(self.n, shape[2] if len(shape) == 3 and shape[2] >= 1 else 1)
        state = {name: get(name, getattr(self, name)) for name in _STATE}
        queue_state = {name: get(f"queue.{name}", getattr(queues, name))
                       for name in _QUEUE_STATE}
        events = Events(*(get(f"events.{name}") for name in Events._fields))
        slot = int(get("slot", np.zeros((), np.int64)))
        rng = np.random.default_rng(0)
        set_rng_state(rng, get("rng"))
        # every array checked: now the engine changes
        for name, a in state.items():
            setattr(self, name, a)
        for name, a in queue_state.items():
            setattr(queues, name, a)
        self.queues, self.last_events, self.slot, self.rng = queues, events, slot, rng

    # One slot ---------------------------------------------------------------------
    def step(self, actions: np.ndarray) -> StepResult:
        """Apply one decision (N, K) of IDLE/STORAGE/RETRIEVAL and advance one slot."""
        actions = np.asarray(actions)
        if actions.shape != (self.n, self.k):
            raise ValueError(f"action shape {actions.shape}, expected {(self.n, self.k)}")
        now = self.now_s
        # 1. decision
        d = self.queues.dispatch(actions, ~self.busy)
        queue_after = self.queues.length.copy()
        # 2. service times from the routes, for the dispatched robots only
        env, robot = np.nonzero(d.kind)
        kind = d.kind[env, robot]
        route, end_row, end_col = travel.route_m(self.layout, kind, self.row[env, robot],
                                                 self.col[env, robot], d.row[env, robot],
                                                 d.col[env, robot])
        service = route / self.speed[env, robot] + self.pick_place[env, robot]
        if self.exponential.any():   # drawn for every robot: the stream stays the same
            draws = self.rng.exponential(1.0, size=(self.n, self.k)) * self.exp_mean_s
            service = np.where(self.exponential[env], draws[env, robot], service)
        self.busy[env, robot] = True
        self.remaining_s[env, robot] = service
        self.service_s[env, robot] = service
        self.wait_s[env, robot] = now - d.arrival_s[env, robot]
        self.task_id[env, robot] = d.task_id[env, robot]
        self.task_kind[env, robot] = kind
        self.row[env, robot] = end_row
        self.col[env, robot] = end_col
        # 3. time runs one slot
        self.remaining_s -= self.slot_s
        self.remaining_s[~self.busy] = 0.0
        done_env, done_robot = np.nonzero(self.busy & (self.remaining_s <= _EPS_S))
        done_kind = self.task_kind[done_env, done_robot]
        completed = np.zeros((self.n, 2), np.int64)
        np.add.at(completed, (done_env, done_kind.astype(np.int64) - 1), 1)
        done_fields = (self.task_id[done_env, done_robot], done_kind,
                       self.service_s[done_env, done_robot], self.wait_s[done_env, done_robot])
        self.busy[done_env, done_robot] = False
        self.remaining_s[done_env, done_robot] = 0.0
        self.task_id[done_env, done_robot] = 0
        self.task_kind[done_env, done_robot] = IDLE
        # 4. arrivals during the slot
        arrivals, arrival_fields = self._arrive(now)
        self.queues.push(*arrival_fields)
        self.slot += 1
        self.last_arrivals = arrivals
        self.last_dispatched = d.counts
        events = Events(*arrival_fields, done_env, done_robot, *done_fields)
        self.last_events = events
        return StepResult(d, queue_after, completed, arrivals, events)

    def _arrive(self, start_s: float) -> tuple[np.ndarray, _ArrivalFields]:
        """(N, 2) arrival counts, and the new tasks' env, task, kind, row, col, arrival_s."""
        if self.traces is not None:
            counts, env, kind, row, col, offset = self._recorded()
        else:
            counts = self.rng.poisson(self.rate * self.slot_s)  # (N, 2)
            total = int(counts.sum())
            env = np.repeat(np.repeat(np.arange(self.n), 2), counts.ravel())
            kind = np.repeat(np.tile([STORAGE, RETRIEVAL], self.n), counts.ravel())
            row = self.rng.integers(1, self.layout.P + 1, size=total)
            col = self.rng.integers(1, self.layout.Q + 1, size=total)
            offset = self.rng.random(total) * self.slot_s
        # FCFS needs each queue's new tasks in time order; group order is (env, kind)
        order = np.lexsort((offset, kind, env))
        env, kind, row, col, offset = env[order], kind[order], row[order], col[order], offset[order]
        total = len(env)
        # task ids count up per warehouse, in the order the tasks are listed
        per_env = counts.sum(1)
        first_of_env = np.repeat(np.cumsum(per_env) - per_env, per_env)
        task = np.repeat(self.next_task_id, per_env) + np.arange(total) - first_of_env
        self.next_task_id += per_env
        return counts, (env, task, kind, row.astype(np.int16), col.astype(np.int16),
                        start_s + offset)


    def _recorded(self) -> tuple[np.ndarray, ...]:
        """This slot's arrivals from the traces: counts, env, kind, row, col, offset."""
        parts = [(m, tr, tr.at(self.slot)) for m, tr in enumerate(self.traces or [])]
        kind = np.concatenate([tr.kind[s] for _m, tr, s in parts]).astype(np.int64)
        env = np.concatenate([np.full(s.stop - s.start, m) for m, _tr, s in parts])
        counts = np.zeros((self.n, 2), np.int64)
        np.add.at(counts, (env, kind - 1), 1)
        return (counts, env.astype(np.int64), kind,
                np.concatenate([tr.row[s] for _m, tr, s in parts]).astype(np.int64),
                np.concatenate([tr.col[s] for _m, tr, s in parts]).astype(np.int64),
                np.concatenate([tr.offset_s[s] for _m, tr, s in parts]))


_ArrivalFields = tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]
"""the arrival_* fields of :class:`Events`, in order"""


def _no_events() -> Events:
    e = np.zeros(0, np.int64)
    f = np.zeros(0)
    return Events(e, e, e, e, e, f, e, e, e, e, f, f)
