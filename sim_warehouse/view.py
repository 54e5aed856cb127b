"""What the WMS knows at a decision time, for N warehouses: the input of every policy.

The engine builds it from its own state; the WMS node builds it from a WarehouseReport
and its queue mirror. Both call :func:`build_view`, so a policy sees the same arrays
in-process and over ROS.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

from .kinds import IDLE, N_ACTIONS, RETRIEVAL, STORAGE
from .queues import TaskQueues


class RobotArrays(NamedTuple):
    """Per-robot state, each (N, K)."""

    free: np.ndarray          # bool
    speed_mps: np.ndarray
    pick_place_s: np.ndarray
    remaining_s: np.ndarray   # service left; 0 when free
    row: np.ndarray           # where the robot stands (busy: where its task ends); 0 = stations
    col: np.ndarray


class SlotView(NamedTuple):
    slot: int
    now_s: float
    queue_len: np.ndarray       # (N, 2) Q_I, Q_O waiting
    head_task_id: np.ndarray    # (N, 2, K) the first K waiting tasks of each queue
    head_row: np.ndarray
    head_col: np.ndarray
    head_arrival_s: np.ndarray  # inf where there is no task
    head_valid: np.ndarray
    robots: RobotArrays
    arrivals: np.ndarray        # (N, 2) Lambda_I(t), Lambda_O(t): arrived since the last decision
    dispatched: np.ndarray      # (N, 2) I(t-1), O(t-1): dispatched at the last decision

    @property
    def n(self) -> int:
        return self.queue_len.shape[0]

    @property
    def n_robots(self) -> int:
        return self.robots.free.shape[1]


def build_view(slot: int, now_s: float, queues: TaskQueues, robots: RobotArrays,
               arrivals: np.ndarray, dispatched: np.ndarray) -> SlotView:
    depth = robots.free.shape[1]  # no slot can dispatch more than K tasks of one kind
    task_id, row, col, arrival_s, valid = queues.peek(depth)
    return SlotView(slot, now_s, queues.length.copy(), task_id, row, col, arrival_s, valid,
                    robots, np.asarray(arrivals), np.asarray(dispatched))


def action_mask(view: SlotView) -> np.ndarray:
    """(N, K, 3) bool: idle is always allowed; a kind only for a free robot with a task waiting."""
    free = view.robots.free
    mask = np.zeros(free.shape + (N_ACTIONS,), bool)
    mask[..., IDLE] = True
    mask[..., STORAGE] = free & (view.queue_len[:, 0:1] > 0)
    mask[..., RETRIEVAL] = free & (view.queue_len[:, 1:2] > 0)
    return mask
