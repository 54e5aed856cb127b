"""wms_scheduler node: the WMS of one warehouse on ROS 2.

Subscribes to `report` (WarehouseReport), decides with the policy named by the `policy`
parameter, publishes `assignments` (AssignmentArray) for the same slot and `queue`
(QueueState: Q_I, Q_O, I, O, reward, episode statistics).
"""

from __future__ import annotations

import sys
import time

import rclpy
from rcl_interfaces.msg import SetParametersResult
from rclpy.executors import ExternalShutdownException
from rclpy.node import Node
from wms_msgs.msg import AssignmentArray, QueueState, WarehouseReport

from sim_warehouse.config import ConfigError
from wms_scheduler.policies import HEURISTICS, make_policy
from wms_scheduler.reward import RewardConfig
from wms_scheduler.scheduler import Scheduler
from wms_tools import qos, ros_convert, ros_params
from wms_tools.logging_once import OnceLogger

NODE_DEFAULTS = {"policy": "fcfs_fastest", "policy_seed": -1, "observation": "paper",
                 "reward.kind": "paper", "reward.k1": 1.0, "reward.k2": 1.0,
                 "wait_for_recorder": False, "startup_timeout_s": 60.0}


class WmsScheduler(Node):
    def __init__(self):
        super().__init__("wms_scheduler")
        self.cfg = ros_params.warehouse_config(self)
        p = ros_params.declare(self, NODE_DEFAULTS)
        try:
            reward_cfg = RewardConfig(p["reward.kind"], float(p["reward.k1"]),
                                      float(p["reward.k2"]))
        except (ValueError, TypeError) as e:
            raise ConfigError(str(e)) from None
        seed = p["policy_seed"] if p["policy_seed"] >= 0 else self.cfg.seed
        try:
            policy = make_policy(p["policy"], self.cfg.layout, seed)
        except ValueError as e:
            raise ConfigError(str(e)) from None
        self.scheduler = Scheduler(self.cfg, policy, reward_cfg)
        self.opts = p
        self.matched = False
        self.log = OnceLogger(self.get_logger())
        self.add_on_set_parameters_callback(self.on_set_parameters)
        self.assign_pub = self.create_publisher(AssignmentArray, "assignments", qos.SLOT_TOPICS)
        self.queue_pub = self.create_publisher(QueueState, "queue", qos.SLOT_TOPICS)
        self.create_subscription(WarehouseReport, "report", self.on_report, qos.SLOT_TOPICS)
        self.get_logger().info(f"{self.cfg.name}: policy {p['policy']}")

    def on_set_parameters(self, params) -> SetParametersResult:
        for param in params:
            if param.name == "policy" and param.value not in HEURISTICS:
                return SetParametersResult(
                    successful=False,
                    reason=f"policy: {param.value!r}: unknown (known: {', '.join(HEURISTICS)})")
            if param.name != "policy" and param.name in NODE_DEFAULTS:
                return SetParametersResult(successful=False,
                                           reason=f"{param.name}: read at start-up only")
        for param in params:
            if param.name == "policy":
                self.scheduler.policy = make_policy(param.value, self.cfg.layout, self.cfg.seed)
        return SetParametersResult(successful=True)

    def on_report(self, msg: WarehouseReport) -> None:
        if msg.warehouse_id != self.cfg.warehouse_id or len(msg.robots) != self.cfg.n_robots:
            self.log.warning("foreign_report",
                             f"ignored a report of warehouse {msg.warehouse_id} with "
                             f"{len(msg.robots)} robots (this WMS: {self.cfg.name}, "
                             f"{self.cfg.n_robots} robots)")
            return
        if not self.matched:
            self.wait_for_readers()
        decision, notes = self.scheduler.decide(ros_convert.msg_to_report(msg))
        for code, text in notes:
            self.log.warning(code, text)
        stamp = ros_convert.from_time(msg.header.stamp)
        self.assign_pub.publish(ros_convert.assignments_to_msg(
            decision.slot, self.cfg.warehouse_id, stamp, decision.assignments))
        self.queue_pub.publish(ros_convert.queue_stats_to_msg(
            decision.stats, self.cfg.warehouse_id, stamp))


    def wait_for_readers(self) -> None:
        """Before the first decision: wait until the sim (and the recorder) matched our
        publishers, so no slot's decision or queue state is published into the void."""
        rec = self.opts["wait_for_recorder"]
        need = ((self.assign_pub, 2 if rec else 1), (self.queue_pub, 1 if rec else 0))
        end = time.monotonic() + self.opts["startup_timeout_s"]
        while any(p.get_subscription_count() < n for p, n in need):
            if time.monotonic() > end:
                self.get_logger().warning("readers of assignments/queue missing at start-up")
                break
            time.sleep(0.01)  # matching happens in DDS threads; nothing to spin for
        self.matched = True


def main(args=None) -> int:
    rclpy.init(args=args)
    code = 0
    try:
        rclpy.spin(WmsScheduler())
    except ConfigError as e:
        print(f"wms_scheduler: {e}", file=sys.stderr)
        code = 2
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    finally:
        rclpy.try_shutdown()
    return code


if __name__ == "__main__":
    sys.exit(main())
