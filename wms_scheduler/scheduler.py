"""The WMS of one warehouse, as the wms_scheduler node runs it, without ROS.

It keeps its own two FCFS queues from the reports' arrivals and its own dispatches
(eq 10), checks them against the report's list of waiting tasks, and rebuilds them from
that list after a missed report, a restart, or any disagreement. A duplicate report
gets the decision already made for it.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import NamedTuple

import numpy as np

from sim_warehouse.config import WarehouseConfig
from sim_warehouse.kinds import RETRIEVAL, STORAGE
from sim_warehouse.queues import TaskQueues
from sim_warehouse.view import RobotArrays, action_mask, build_view
from sim_warehouse.world import Assignment, Report, Tasks

from .policies import Policy
from .reward import RewardConfig, reward


class QueueStats(NamedTuple):
    """One QueueState message."""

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


class Decision(NamedTuple):
    slot: int
    assignments: list[Assignment]
    stats: QueueStats


def kind_counts(tasks: Tasks) -> np.ndarray:
    """(1, 2) storage and retrieval tasks in a list."""
    return np.array([[(tasks.kind == STORAGE).sum(), (tasks.kind == RETRIEVAL).sum()]])


class Scheduler:
    def __init__(self, cfg: WarehouseConfig, policy: Policy, reward_cfg: RewardConfig,
                 on_reward: Callable[[float], None] | None = None):
        self.cfg = cfg
        self.policy = policy
        self.on_reward = on_reward   # a learning policy's feedback, once per decided slot
        self.reward_cfg = reward_cfg
        self.queues = TaskQueues(1)
        self.last: Decision | None = None
        self.dispatched = np.zeros((1, 2), np.int64)
        self.duplicates = 0
        self.gaps = 0
        self.resyncs = 0
        self._episode = -1
        self._queue_sum = 0.0
        self._episode_slots = 0

    def decide(self, report: Report) -> tuple[Decision, list[tuple[str, str]]]:
        """The decision for a report, and what is worth a log line as (code, text)."""
        notes = []
        if self.last is not None and report.slot == self.last.slot:
            self.duplicates += 1
            return self.last, [("duplicate", f"duplicate report for slot {report.slot}: "
                                             "sent the same decision again")]
        if self.last is not None and report.slot != self.last.slot + 1:
            self.gaps += 1
            notes.append(("gap", f"report for slot {report.slot} after slot {self.last.slot}: "
                                 "reports missing or out of order"))
        self.queues.push(np.zeros(len(report.arrivals.task_id), np.int64), *report.arrivals)
        if not self._mirror_matches(report.waiting):
            if self.last is not None:
                self.resyncs += 1
                notes.append(("resync", "queue mirror disagrees with the report at slot "
                                        f"{report.slot}: rebuilt from its waiting list"))
            self._rebuild(report.waiting)
        reported = report.robots
        robots = RobotArrays(~reported.busy[None], reported.speed_mps[None],
                             reported.pick_place_s[None], reported.remaining_s[None],
                             reported.row[None], reported.col[None])
        view = build_view(report.slot, report.now_s, self.queues, robots,
                          kind_counts(report.arrivals), self.dispatched)
        d = self.queues.dispatch(self.policy(view, action_mask(view)), robots.free)
        self.dispatched = d.counts
        queue_after = self.queues.length
        rew = float(reward(self.reward_cfg, d.counts, queue_after)[0])
        if self.on_reward is not None:
            self.on_reward(rew)
        assignments = [Assignment(int(k), int(d.task_id[0, k]), int(d.kind[0, k]))
                       for k in np.flatnonzero(d.kind[0])]
        stats = QueueStats(report.slot, int(queue_after[0, 0]), int(queue_after[0, 1]),
                           int(d.counts[0, 0]), int(d.counts[0, 1]),
                           len(report.completions.task_id), int(robots.free.sum()), rew,
                           *self._episode_stats(report.slot, int(queue_after.sum())))
        self.last = Decision(report.slot, assignments, stats)
        return self.last, notes

    def _episode_stats(self, slot: int, queue: int) -> tuple[int, float]:
        episode = slot // self.cfg.episode_slots
        if episode != self._episode:
            self._episode, self._queue_sum, self._episode_slots = episode, 0.0, 0
        self._queue_sum += queue
        self._episode_slots += 1
        return episode, self._queue_sum / self._episode_slots

    def _mirror_matches(self, waiting: Tasks) -> bool:
        length = self.queues.length[0]
        if not np.array_equal(length, kind_counts(waiting)[0]):
            return False
        heads = self.queues.peek(int(length.max()) if length.max() else 1)
        return np.array_equal(heads.task_id[0][heads.valid[0]], waiting.task_id)

    def _rebuild(self, waiting: Tasks) -> None:
        self.queues = TaskQueues(1)
        self.queues.push(np.zeros(len(waiting.task_id), np.int64), *waiting)
