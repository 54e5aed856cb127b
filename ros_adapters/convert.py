"""Core types <-> wms_msgs messages, for the nodes. Nothing else happens here."""

from __future__ import annotations

import numpy as np
from builtin_interfaces.msg import Time
from wms_msgs.msg import (
    Assignment as AssignmentMsg,
)
from wms_msgs.msg import (
    AssignmentArray,
    QueueState,
    RobotStatus,
    TaskArrival,
    TaskCompletion,
    WarehouseReport,
)

from sim_warehouse.kinds import RETRIEVAL, STORAGE
from sim_warehouse.world import Assignment, Completions, Report, Robots, Tasks
from wms_scheduler.scheduler import QueueStats


def to_time(seconds: float) -> Time:
    sec = int(seconds // 1)
    return Time(sec=sec, nanosec=int(round((seconds - sec) * 1e9)) % 1_000_000_000)


def from_time(t: Time) -> float:
    return t.sec + t.nanosec * 1e-9


def _tasks_to_msgs(t: Tasks) -> list[TaskArrival]:
    return [TaskArrival(task_id=int(i), kind=int(k), block_row=int(r), block_col=int(c),
                        arrival_stamp=to_time(float(s)))
            for i, k, r, c, s in zip(*t)]


def _msgs_to_tasks(msgs) -> Tasks:
    return Tasks(np.array([m.task_id for m in msgs], np.int64),
                 np.array([m.kind for m in msgs], np.int64),
                 np.array([m.block_row for m in msgs], np.int16),
                 np.array([m.block_col for m in msgs], np.int16),
                 np.array([from_time(m.arrival_stamp) for m in msgs], np.float64))


def report_to_msg(r: Report, frame_id: str) -> WarehouseReport:
    msg = WarehouseReport(slot=r.slot, warehouse_id=r.warehouse_id, slot_s=r.slot_s,
                          queue_storage=int((r.waiting.kind == STORAGE).sum()),
                          queue_retrieval=int((r.waiting.kind == RETRIEVAL).sum()),
                          rejected_assignments=r.rejected_total, missed_slots=r.missed_total,
                          rejection_reasons=r.rejection_reasons)
    msg.header.stamp = to_time(r.now_s)
    msg.header.frame_id = frame_id
    msg.arrivals = _tasks_to_msgs(r.arrivals)
    msg.waiting = _tasks_to_msgs(r.waiting)
    c = r.completions
    msg.completions = [TaskCompletion(task_id=int(i), kind=int(k), robot_id=int(b),
                                      service_s=float(s), wait_s=float(w))
                       for i, k, b, s, w in zip(*c)]
    b = r.robots
    msg.robots = [
        RobotStatus(robot_id=k, robot_type=int(b.type_index[k]),
                    state=RobotStatus.STATE_BUSY if b.busy[k] else RobotStatus.STATE_FREE,
                    speed_mps=float(b.speed_mps[k]), pick_place_s=float(b.pick_place_s[k]),
                    remaining_s=float(b.remaining_s[k]), task_id=int(b.task_id[k]),
                    position_kind=(RobotStatus.POSITION_BLOCK if b.row[k]
                                   else RobotStatus.POSITION_STATION),
                    block_row=int(b.row[k]), block_col=int(b.col[k]))
        for k in range(len(b.busy))]
    return msg


def msg_to_report(m: WarehouseReport) -> Report:
    rs = m.robots
    robots = Robots(
        np.array([x.robot_type for x in rs], np.uint8),
        np.array([x.state == RobotStatus.STATE_BUSY for x in rs], bool),
        np.array([x.speed_mps for x in rs], np.float64),
        np.array([x.pick_place_s for x in rs], np.float64),
        np.array([x.remaining_s for x in rs], np.float64),
        np.array([x.task_id for x in rs], np.int64),
        np.array([x.block_row for x in rs], np.int16),
        np.array([x.block_col for x in rs], np.int16),
    )
    cs = m.completions
    completions = Completions(np.array([x.task_id for x in cs], np.int64),
                              np.array([x.kind for x in cs], np.int64),
                              np.array([x.robot_id for x in cs], np.int64),
                              np.array([x.service_s for x in cs]),
                              np.array([x.wait_s for x in cs]))
    return Report(m.slot, from_time(m.header.stamp), m.warehouse_id, m.slot_s,
                  _msgs_to_tasks(m.arrivals), _msgs_to_tasks(m.waiting), completions, robots,
                  m.rejected_assignments, m.missed_slots, list(m.rejection_reasons))


def assignments_to_msg(slot: int, warehouse_id: int, stamp_s: float,
                       assignments: list[Assignment]) -> AssignmentArray:
    msg = AssignmentArray(slot=slot, warehouse_id=warehouse_id)
    msg.header.stamp = to_time(stamp_s)
    msg.assignments = [AssignmentMsg(robot_id=a.robot, task_id=a.task_id, kind=a.kind)
                       for a in assignments]
    return msg


def msg_to_assignments(m: AssignmentArray) -> list[Assignment]:
    return [Assignment(a.robot_id, a.task_id, a.kind) for a in m.assignments]


def queue_stats_to_msg(s: QueueStats, warehouse_id: int, stamp_s: float) -> QueueState:
    msg = QueueState(warehouse_id=warehouse_id, **s._asdict())
    msg.header.stamp = to_time(stamp_s)
    return msg
