"""In-process runs: a policy scheduling warehouses on the batched engine, no ROS.

The same core calls as the graph (engine step, view, policy, reward), so a run here and
a lockstep run over ROS with the same seed give the same trajectory.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

from sim_warehouse.config import WarehouseConfig
from sim_warehouse.engine import BatchEngine, StepResult
from sim_warehouse.kinds import IDLE
from sim_warehouse.trace import ArrivalTrace
from sim_warehouse.view import action_mask

from .policies import Policy
from .reward import RewardConfig, reward


class SlotRecord(NamedTuple):
    """One slot of every warehouse, each (N, ...)."""

    queue_after: np.ndarray   # (N, 2) waiting after the decision
    dispatched: np.ndarray    # (N, 2) I(t), O(t)
    completed: np.ndarray     # (N, 2)
    arrivals: np.ndarray      # (N, 2)
    busy: np.ndarray          # (N,) robots busy after the decision
    reward: np.ndarray        # (N,)


class RunSummary(NamedTuple):
    """Per warehouse, (N,) arrays."""

    slots: int
    mean_queue: np.ndarray        # mean tasks waiting after each decision
    time_avg_queue: np.ndarray    # time-average tasks waiting (slot_waiting_time_average)
    mean_wait_s: np.ndarray       # mean time from arrival to dispatch of dispatched tasks
    throughput_per_min: np.ndarray
    utilization: np.ndarray       # fraction of robot-slots busy
    mean_reward: np.ndarray
    arrived: np.ndarray
    completed: np.ndarray


def slot_waiting_time_average(step: StepResult, start_s: float, slot_s: float) -> np.ndarray:
    """(N,) time-average number of tasks waiting over the slot [start_s, start_s + slot_s)
    that `step` advanced: what Little's law, eqs 1 and 7 and the CTMC describe.

    The queue after the decision waits the whole slot; a task that arrives during it waits
    from its arrival to the slot's end (the next decision), so the after-decision count
    misses about lambda slot_s / 2 tasks.
    """
    ev = step.events
    late = np.bincount(ev.arrival_env, weights=start_s + slot_s - ev.arrival_s,
                       minlength=step.queue_after.shape[0])
    return step.queue_after.sum(1) + late / slot_s


def run_policy(configs: list[WarehouseConfig], policy: Policy, slots: int, seed: int,
               reward_cfg: RewardConfig | None = None, warmup: int = 0,
               keep_records: bool = False, traces: list[ArrivalTrace] | None = None,
               ) -> tuple[RunSummary, list[SlotRecord]]:
    """Run `slots` slots (statistics skip the first `warmup`) from empty warehouses.
    traces: each warehouse's recorded arrivals instead of Poisson ones (what-if)."""
    reward_cfg = reward_cfg or RewardConfig()
    engine = BatchEngine(configs, seed=seed, traces=traces)
    n = engine.n
    records: list[SlotRecord] = []
    q_sum = np.zeros(n)
    q_time_sum = np.zeros(n)
    reward_sum = np.zeros(n)
    busy_sum = np.zeros(n)
    wait_sum = np.zeros(n)
    waits = np.zeros(n)
    arrived = np.zeros(n, np.int64)
    done = np.zeros(n, np.int64)
    view = engine.view()
    for t in range(slots):
        step = engine.step(policy(view, action_mask(view)))
        rewards = reward(reward_cfg, step.dispatch.counts, step.queue_after)
        busy = engine.busy.sum(1) + step.completed.sum(1)  # busy during the slot
        if keep_records:
            records.append(SlotRecord(step.queue_after, step.dispatch.counts, step.completed,
                                      step.arrivals, busy, rewards))
        if t >= warmup:
            q_sum += step.queue_after.sum(1)
            q_time_sum += slot_waiting_time_average(step, view.now_s, engine.slot_s)
            reward_sum += rewards
            busy_sum += busy
            go = step.dispatch.kind != IDLE
            wait_sum += np.where(go, view.now_s - step.dispatch.arrival_s, 0.0).sum(1)
            waits += go.sum(1)
            arrived += step.arrivals.sum(1)
            done += step.completed.sum(1)
        view = engine.view()
    counted = max(slots - warmup, 1)
    minutes = counted * engine.slot_s / 60
    summary = RunSummary(
        slots=counted,
        mean_queue=q_sum / counted,
        time_avg_queue=q_time_sum / counted,
        mean_wait_s=wait_sum / np.maximum(waits, 1),
        throughput_per_min=done / minutes,
        utilization=busy_sum / (counted * engine.k),
        mean_reward=reward_sum / counted,
        arrived=arrived,
        completed=done,
    )
    return summary, records
