"""A recorded run as the engine would have summarised it: what-if on real logs.

From a bag's reports alone, for each warehouse: its arrivals as a
sim_warehouse.trace.ArrivalTrace (the tasks listed in report t + 1 arrived during slot t),
its fleet as recorded, each completed task's service (robot, start, block, time: what
`./wms calibrate` fits), and the run's statistics with the definitions of
wms_scheduler.runner.RunSummary (queue after each decision, time average, wait from
arrival to dispatch, throughput, utilisation, reward), so `./wms evaluate --trace BAG`
sets another policy's replay of the same arrivals beside what the recorded policy did, like
for like. The report of slot t + 1 tells slot t: the queue after its decision (the sim's
count less the slot's arrivals), its dispatched tasks (waiting at t, gone at t + 1), the
robots busy during it (busy at t + 1, or done within it). Replaying the recorded policy
gives the recorded statistics exactly (a test).
"""

from __future__ import annotations

import os
from typing import NamedTuple

import numpy as np

from sim_warehouse.config import ConfigError, WarehouseConfig
from sim_warehouse.trace import ArrivalTrace
from wms_scheduler.reward import RewardConfig, reward
from wms_scheduler.runner import RunSummary
from wms_tools.recording.bag_info import REPORT_TYPE, bag_file, decoded
from wms_tools.recording.mcap_ros2 import RecordingError, open_recording


class RecordedRun(NamedTuple):
    namespace: str
    warehouse_id: int
    slot_s: float
    speeds_mps: np.ndarray     # (K,) as recorded, fleet order
    pick_place_s: np.ndarray   # (K,)
    robot_types: np.ndarray    # (K,) RobotStatus.TYPE_*
    trace: ArrivalTrace
    summary: RunSummary        # of the recorded slots, N = 1
    services: dict[str, np.ndarray]
    """each completed task: robot, kind, start_row, start_col (where its robot stood at
    dispatch; 0, 0 the stations), item_row, item_col, service_s"""


def _stamp_s(t) -> float:
    return t.sec + t.nanosec * 1e-9


def recorded_runs(path: str | os.PathLike,
                  reward_cfg: RewardConfig | None = None) -> dict[str, RecordedRun]:
    """Every warehouse of a bag, by namespace. RecordingError (one line) for a bag whose
    reports do not start at slot 0 or skip slots: a replay needs the whole run."""
    reward_cfg = reward_cfg or RewardConfig()
    file = bag_file(path)
    topics = [t.name for t in open_recording(file).topics if t.type == REPORT_TYPE]
    reports: dict[str, list] = {}
    for topic, _t, msg in decoded(file, topics):
        reports.setdefault(topic.rsplit("/", 1)[0] or "/", []).append(msg)
    return {ns: _run(ns, sorted(rs, key=lambda r: r.slot), reward_cfg)
            for ns, rs in sorted(reports.items())}


def _run(ns: str, reports: list, reward_cfg: RewardConfig) -> RecordedRun:
    slots = [r.slot for r in reports]
    if slots != list(range(len(slots))) or len(slots) < 2:
        raise RecordingError(f"{ns}: reports of slots {slots[0]}..{slots[-1]} "
                             f"({len(slots)} of them): a replay needs every slot from 0")
    first = reports[0]
    slot_s, k = float(first.slot_s), len(first.robots)
    n = len(reports) - 1          # slots 0..n-1 are told by reports 1..n
    trace_rows = []
    arrival_s: dict[int, float] = {}
    q_after = np.zeros(n)
    q_time = np.zeros(n)
    busy = np.zeros(n)
    dispatched = np.zeros((n, 2), np.int64)
    waits: list[float] = []
    completed = 0
    blocks: dict[int, tuple[int, int]] = {}
    dispatched_at: dict[int, int] = {}
    services: list[tuple] = []
    for t in range(n):
        now, nxt = reports[t], reports[t + 1]
        for a in now.arrivals if t == 0 else ():
            arrival_s[a.task_id] = _stamp_s(a.arrival_stamp)   # none at slot 0: empty
        end = (t + 1) * slot_s
        arrived = [(a.task_id, a.kind, a.block_row, a.block_col, _stamp_s(a.arrival_stamp))
                   for a in nxt.arrivals]
        for task, kind, row, col, at in arrived:
            trace_rows.append((t, kind, row, col, at - t * slot_s))
            arrival_s[task], blocks[task] = at, (row, col)
        q_after[t] = nxt.queue_storage + nxt.queue_retrieval - len(arrived)
        q_time[t] = q_after[t] + sum(end - at for *_x, at in arrived) / slot_s
        new = {task for task, *_x in arrived}
        left = {w.task_id for w in nxt.waiting}
        for w in now.waiting:
            if w.task_id not in left and w.task_id not in new:   # dispatched at slot t
                dispatched[t, w.kind - 1] += 1
                dispatched_at[w.task_id] = t
                waits.append(t * slot_s - arrival_s.get(w.task_id, _stamp_s(w.arrival_stamp)))
        busy[t] = sum(r.task_id != 0 for r in nxt.robots) + len(nxt.completions)
        completed += len(nxt.completions)
        for c in nxt.completions:
            d = dispatched_at.get(c.task_id)
            if d is None or c.task_id not in blocks or c.robot_id >= k:
                continue   # dispatched before the recording's tasks could be followed
            at = reports[d].robots[c.robot_id]
            services.append((c.robot_id, c.kind, at.block_row, at.block_col,
                             *blocks[c.task_id], c.service_s))
    slot, kind, row, col, offset = (zip(*trace_rows) if trace_rows else ([],) * 5)
    trace = ArrivalTrace.of(slot, kind, row, col, offset, n)
    rewards = _rewards(reward_cfg, dispatched, reports[1:])
    minutes = n * slot_s / 60
    summary = RunSummary(
        slots=n, mean_queue=np.array([q_after.mean()]), time_avg_queue=np.array([q_time.mean()]),
        mean_wait_s=np.array([np.mean(waits) if waits else 0.0]),
        throughput_per_min=np.array([completed / minutes]),
        utilization=np.array([busy.sum() / (n * k)]), mean_reward=np.array([rewards.mean()]),
        arrived=np.array([len(trace.slot)]), completed=np.array([completed]))
    speeds = np.array([r.speed_mps for r in first.robots], np.float64)
    pick = np.array([r.pick_place_s for r in first.robots], np.float64)
    types = np.array([r.robot_type for r in first.robots], np.int64)
    columns = ("robot", "kind", "start_row", "start_col", "item_row", "item_col",
               "service_s")
    table = np.array(services, np.float64).reshape(-1, len(columns))
    return RecordedRun(ns, int(first.warehouse_id), slot_s, speeds, pick, types, trace,
                       summary, {c: table[:, i] for i, c in enumerate(columns)})


def _rewards(cfg: RewardConfig, dispatched: np.ndarray, later: list) -> np.ndarray:
    """Each slot's reward from its dispatch counts and its queue after the decision, per
    kind (the sim's count at t + 1 less that slot's arrivals of the kind)."""
    out = []
    for t, nxt in enumerate(later):
        kinds = np.bincount([a.kind - 1 for a in nxt.arrivals], minlength=2)
        after = np.array([[nxt.queue_storage - kinds[0], nxt.queue_retrieval - kinds[1]]])
        out.append(float(reward(cfg, dispatched[t][None], after)[0]))
    return np.array(out)


def check_fleet(run: RecordedRun, cfg: WarehouseConfig) -> None:
    """ConfigError of one line unless the preset's warehouse is the recorded one (slot
    length, robots' speeds and pick-and-place times, in fleet order)."""
    same = (abs(run.slot_s - cfg.slot_s) < 1e-6 and len(run.speeds_mps) == cfg.n_robots
            and np.allclose(run.speeds_mps, cfg.speeds_mps, rtol=1e-5)
            and np.allclose(run.pick_place_s, cfg.pick_place_s, rtol=1e-5, atol=1e-3))
    if not same:
        raise ConfigError(f"{run.namespace}: the recording's fleet ({len(run.speeds_mps)} "
                          f"robots, slot {run.slot_s} s) is not {cfg.name}'s of the preset "
                          f"({cfg.n_robots} robots, slot {cfg.slot_s} s): pass the preset "
                          "the run was made with (--preset)")
