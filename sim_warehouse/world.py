"""One warehouse as the sim_warehouse node runs it: the engine at N = 1, plus checking.

The node turns a :class:`Report` into a WarehouseReport message and an AssignmentArray
into a list of :class:`Assignment`; everything else happens here, without ROS.

An assignment is refused, with its reason, when its slot is not the current one, its
robot is unknown, busy or already assigned this slot, its kind is unknown, or its task
is not waiting or not next in its FCFS queue. Refused assignments leave the robot idle
and lose nothing: the task stays waiting.

A slot has one decision. Over ROS every AssignmentArray is offered (:meth:`SimWorld.offer`):
the first one for the current slot is kept and applied when the slot ends; any other, for
another slot or a second one for this slot (two deciders: one of them is an impostor), is
refused whole and counted, never silently replacing the first.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

from .config import WarehouseConfig
from .engine import BatchEngine
from .kinds import IDLE, KIND_NAMES, RETRIEVAL, STORAGE

#: The most waiting tasks a report lists (and so arrivals, which are among them). Every
#: waiting task travels in every report, so this bounds a report (24 bytes a task): 10,000
#: is far beyond the queues of the presets (an overloaded paper warehouse gains about half
#: a task a slot), and the WMS refuses a longer list as malformed (the sim warns once).
MAX_WAITING = 10_000
#: The most rejection reasons a report carries; later refusals of the slot are counted only.
MAX_REASONS = 100


class Tasks(NamedTuple):
    """A list of tasks as parallel arrays."""

    task_id: np.ndarray
    kind: np.ndarray
    row: np.ndarray
    col: np.ndarray
    arrival_s: np.ndarray


class Completions(NamedTuple):
    task_id: np.ndarray
    kind: np.ndarray
    robot: np.ndarray
    service_s: np.ndarray
    wait_s: np.ndarray


class Robots(NamedTuple):
    """Each (K,), fleet order."""

    type_index: np.ndarray
    busy: np.ndarray
    speed_mps: np.ndarray
    pick_place_s: np.ndarray
    remaining_s: np.ndarray
    task_id: np.ndarray
    row: np.ndarray
    col: np.ndarray


class Report(NamedTuple):
    """Everything the WMS needs for one slot (one WarehouseReport)."""

    slot: int
    now_s: float
    warehouse_id: int
    slot_s: float
    arrivals: Tasks
    waiting: Tasks
    completions: Completions
    robots: Robots
    rejected_total: int
    missed_total: int
    rejection_reasons: list[str]
    refused_decisions: int       # AssignmentArrays refused whole
    extra_publisher_slots: int   # slots with more than one publisher on a lockstep topic


class Refusal(NamedTuple):
    """Why an assignment was refused: a code to count and log by, and a sentence."""

    code: str   # wrong_slot, second_decision, malformed (a whole decision); unknown_robot,
                # assigned_twice, busy_robot, unknown_kind, not_waiting, not_next (one)
    text: str


class Assignment(NamedTuple):
    robot: int
    task_id: int
    kind: int


class QueueStats(NamedTuple):
    """One QueueState message: the WMS's queues after its decision for a slot, what it
    dispatched and the slot's reward. Defined with the world's other message types, so the
    ROS conversions of the sim and the WMS (ros_adapters.convert) need no WMS code."""

    slot: int
    queue_storage: int
    queue_retrieval: int
    dispatched_storage: int
    dispatched_retrieval: int
    completed: int
    free_robots: int
    reward: float
    episode: int
    mean_queue: float


def waiting_tasks(engine: BatchEngine, env: int = 0) -> Tasks:
    depth = int(engine.queues.length[env].max())
    task_id, row, col, arrival_s, valid = engine.queues.peek(max(depth, 1))
    kind = np.where(valid[env], np.array([[STORAGE], [RETRIEVAL]]), 0)
    v = valid[env].ravel()
    return Tasks(task_id[env].ravel()[v], kind.ravel()[v], row[env].ravel()[v],
                 col[env].ravel()[v], arrival_s[env].ravel()[v])


class SimWorld:
    def __init__(self, cfg: WarehouseConfig):
        self.cfg = cfg
        self.engine = BatchEngine([cfg], seed=cfg.seed)
        self.rejected_total = 0
        self.missed_total = 0
        self.refused_decisions = 0
        self.extra_publisher_slots = 0      # counted by the node, which sees the graph
        self._decision: list[Assignment] | None = None  # the current slot's, once offered
        self._reasons: list[str] = []   # refusals while deciding the current slot
        self._reported: list[str] = []  # refusals of the slot before, in the next report

    @property
    def slot(self) -> int:
        return self.engine.slot

    def report(self) -> Report:
        e = self.engine
        ev = e.last_events
        arrivals = Tasks(ev.arrival_task, ev.arrival_kind, ev.arrival_row, ev.arrival_col,
                         ev.arrival_s)
        done = Completions(ev.done_task, ev.done_kind, ev.done_robot, ev.done_service_s,
                           ev.done_wait_s)
        robots = Robots(e.type_index[0], e.busy[0].copy(), e.speed[0], e.pick_place[0],
                        e.remaining_s[0].copy(), e.task_id[0].copy(), e.row[0].copy(),
                        e.col[0].copy())
        return Report(e.slot, e.now_s, self.cfg.warehouse_id, e.slot_s, arrivals,
                      waiting_tasks(e), done, robots, self.rejected_total, self.missed_total,
                      list(self._reported), self.refused_decisions, self.extra_publisher_slots)

    def check(self, slot: int,
              assignments: list[Assignment]) -> tuple[np.ndarray, list[Refusal]]:
        """The actions (1, K) to step with, and the reasons of every refused assignment."""
        e = self.engine
        actions = np.zeros((1, e.k), np.int8)
        if slot != e.slot:
            return actions, [Refusal("wrong_slot", f"{len(assignments)} assignments for slot "
                                                   f"{slot}, but the current slot is {e.slot}")]
        reasons = []
        heads = e.queues.peek(e.k)
        waiting = set(waiting_tasks(e).task_id.tolist())
        taken = {STORAGE: 0, RETRIEVAL: 0}
        for a in sorted(assignments, key=lambda a: a.robot):
            if not 0 <= a.robot < e.k:
                reasons.append(Refusal("unknown_robot",
                                       f"robot {a.robot} unknown (fleet of {e.k})"))
            elif actions[0, a.robot] != IDLE:
                reasons.append(Refusal("assigned_twice", f"robot {a.robot} assigned twice"))
            elif e.busy[0, a.robot]:
                reasons.append(Refusal("busy_robot",
                                       f"robot {a.robot} busy with task {e.task_id[0, a.robot]}"))
            elif a.kind not in KIND_NAMES:
                reasons.append(Refusal("unknown_kind", f"task {a.task_id}: kind {a.kind} unknown"))
            elif a.task_id not in waiting:
                reasons.append(Refusal("not_waiting", f"task {a.task_id} is not waiting"))
            else:
                q, n = a.kind - 1, taken[a.kind]
                head_valid = n < e.k and heads.valid[0, q, n]
                expected = int(heads.task_id[0, q, n]) if head_valid else None
                if a.task_id != expected:
                    reasons.append(Refusal("not_next", f"task {a.task_id} is not next in the "
                                           f"{KIND_NAMES[a.kind]} queue (next is {expected})"))
                else:
                    actions[0, a.robot] = a.kind
                    taken[a.kind] += 1
        return actions, reasons

    @property
    def decided(self) -> bool:
        """A decision for the current slot has been offered."""
        return self._decision is not None

    def offer(self, slot: int, assignments: list[Assignment]) -> list[Refusal]:
        """An AssignmentArray arrived. The first one for the current slot is kept for
        :meth:`finish`; any other is refused whole and counted (the refusals returned)."""
        if slot == self.slot and self._decision is None:
            self._decision = assignments
            return []
        if slot == self.slot:
            refusal = Refusal("second_decision", f"a second decision for slot {slot} "
                                                 f"({len(assignments)} assignments): refused, "
                                                 "the first one stands")
        else:
            refusal = Refusal("wrong_slot", f"{len(assignments)} assignments for slot {slot}, "
                                            f"but the current slot is {self.slot}")
        self.refuse(refusal, len(assignments))
        return [refusal]

    def refuse(self, refusal: Refusal, n_assignments: int) -> None:
        """Count a decision refused whole (the node's converter refuses malformed ones)."""
        self.refused_decisions += 1
        self.rejected_total += n_assignments
        self._note(refusal.text)

    def finish(self) -> list[Refusal] | None:
        """Run the current slot with the decision offered for it, and return the refusals
        of its assignments; None when none was offered: the slot ran idle (missed)."""
        if self._decision is None:
            self.skip()
            return None
        actions, refusals = self.check(self.slot, self._decision)
        self.rejected_total += len(refusals)
        for r in refusals:
            self._note(r.text)
        self._step(actions)
        return refusals

    def apply(self, slot: int, assignments: list[Assignment]) -> list[Refusal]:
        """Check a decision and run the slot with it (in-process: one decision a slot); a
        decision for another slot is refused and the slot does not run. The refusals."""
        refusals = self.offer(slot, assignments)
        if refusals:
            return refusals
        return self.finish() or []

    def skip(self) -> None:
        """No decision came in time (lockstep timeout): the slot runs with every robot idle."""
        self.missed_total += 1
        self._step(np.zeros((1, self.engine.k), np.int8))

    def _note(self, reason: str) -> None:
        if len(self._reasons) < MAX_REASONS:
            self._reasons.append(reason)

    def _step(self, actions: np.ndarray) -> None:
        # the next report carries the refusals gathered while this slot was decided
        self._reported, self._reasons = self._reasons, []
        self._decision = None
        self.engine.step(actions)
