"""wms_scheduler node: the WMS of one warehouse on ROS 2.

Subscribes to `report` (WarehouseReport), decides with the policy named by the `policy`
parameter, publishes `assignments` (AssignmentArray) for the same slot and `queue`
(QueueState: Q_I, Q_O, I, O, reward, episode statistics).

`policy:=ppo` runs a PPO agent: `mode:=act` loads `checkpoint` and only acts (a new
`checkpoint` can be set at run time; a bad one is refused and the old policy stays);
`mode:=learn` trains online from the report stream, saving `checkpoint` every
`checkpoint_every` updates, and resumes from it after a restart. `ppo.*` parameters are
the PPOConfig of a new agent; `policy_seed` seeds it.
"""

from __future__ import annotations

import sys
import time
from pathlib import Path

import torch
from rcl_interfaces.msg import SetParametersResult
from rclpy.executors import (
    MultiThreadedExecutor,
    SingleThreadedExecutor,
)
from rclpy.node import Node
from wms_msgs.msg import AssignmentArray, QueueState, WarehouseReport

from ros_adapters import convert, qos
from ros_adapters.node_main import run_node
from ros_adapters.once_logger import OnceLogger
from ros_adapters.params import declare, warehouse_config
from sim_warehouse.config import ConfigError
from sim_warehouse.kinds import N_ACTIONS
from wms_scheduler.fed_link import FED_DEFAULTS, FedLink
from wms_scheduler.observation import observation_size
from wms_scheduler.policies import HEURISTICS, make_policy
from wms_scheduler.ppo import PPO, PPOConfig
from wms_scheduler.reward import RewardConfig
from wms_scheduler.scheduler import Scheduler
from wms_scheduler.trainer import OnlineLearner, agent_policy, load_agent_for, save_checkpoint

MODES = ("act", "learn")
PPO_FIELDS = {k: v.default for k, v in PPOConfig.__dataclass_fields__.items()
              if k not in ("hidden", "seed")}
NODE_DEFAULTS = {"policy": "fcfs_fastest", "policy_seed": -1, "observation": "paper",
                 "reward.kind": "paper", "reward.k1": 1.0, "reward.k2": 1.0,
                 "mode": "act", "checkpoint": "", "checkpoint_every": 1, "torch_threads": 1,
                 "wait_for_recorder": False, "startup_timeout_s": 60.0,
                 **FED_DEFAULTS, **{f"ppo.{k}": v for k, v in PPO_FIELDS.items()}}


class WmsScheduler(Node):
    def __init__(self):
        super().__init__("wms_scheduler")
        self.cfg = warehouse_config(self)
        p = declare(self, NODE_DEFAULTS)
        self.opts = p
        try:
            reward_cfg = RewardConfig(p["reward.kind"], float(p["reward.k1"]),
                                      float(p["reward.k2"]))
        except (ValueError, TypeError) as e:
            raise ConfigError(str(e)) from None
        self.learner: OnlineLearner | None = None
        self.fed: FedLink | None = None
        self.log = OnceLogger(self.get_logger())
        self.saved_updates = 0
        policy = self.make_policy(p)
        on_reward = self.learner.reward if self.learner else None
        self.scheduler = Scheduler(self.cfg, policy, reward_cfg, on_reward)
        self.matched = False
        self.add_on_set_parameters_callback(self.on_set_parameters)
        self.assign_pub = self.create_publisher(AssignmentArray, "assignments", qos.SLOT_TOPICS)
        self.queue_pub = self.create_publisher(QueueState, "queue", qos.SLOT_TOPICS)
        self.create_subscription(WarehouseReport, "report", self.on_report, qos.SLOT_TOPICS)
        mode = f" ({p['mode']}, checkpoint {p['checkpoint']!r})" if p["policy"] == "ppo" else ""
        self.get_logger().info(f"{self.cfg.name}: policy {p['policy']}{mode}")

    @property
    def seed(self) -> int:
        return self.opts["policy_seed"] if self.opts["policy_seed"] >= 0 else self.cfg.seed

    def make_policy(self, p: dict):
        """The start-up policy; ConfigError (exit 2, one line) for a bad name or checkpoint."""
        if p["policy"] != "ppo":
            if p["fed.enabled"]:
                raise ConfigError(f"fed.enabled: true needs policy:=ppo, not {p['policy']!r}")
            try:
                return make_policy(p["policy"], self.cfg.layout, self.seed)
            except ValueError as e:
                raise ConfigError(f"{e} or 'ppo'") from None
        if p["mode"] not in MODES:
            raise ConfigError(f"mode: {p['mode']!r}: expected one of {', '.join(MODES)}")
        if not isinstance(p["torch_threads"], int) or p["torch_threads"] < 1:
            raise ConfigError(f"torch_threads: {p['torch_threads']!r}: must be an integer >= 1")
        torch.set_num_threads(p["torch_threads"])
        if p["fed.enabled"] and p["mode"] != "learn":
            raise ConfigError("fed.enabled: true needs mode:=learn (a federated WMS trains)")
        path = p["checkpoint"]
        if p["mode"] == "act" or (path and Path(path).exists()):
            try:
                agent, observation = load_agent_for(path, self.cfg)
            except ValueError as e:
                raise ConfigError(f"checkpoint: {e}") from None
            if p["mode"] == "act":
                return agent_policy(agent, observation, self.cfg.layout)
            self.get_logger().info(f"resuming from {path} after {agent.updates} updates")
        else:
            try:
                config = PPOConfig(seed=self.seed, **{k: p[f"ppo.{k}"] for k in PPO_FIELDS})
                obs_dim = observation_size(p["observation"], self.cfg.n_robots)
            except (ValueError, TypeError) as e:
                raise ConfigError(str(e)) from None
            agent = PPO(obs_dim, [N_ACTIONS] * self.cfg.n_robots, config)
            observation = p["observation"]
        self.learner = OnlineLearner(agent, observation, self.cfg.layout, self.on_update)
        if p["fed.enabled"]:
            self.fed = FedLink(self, agent, self.cfg.warehouse_id, p)
        self.saved_updates = agent.updates
        return self.learner

    def on_set_parameters(self, params) -> SetParametersResult:
        ppo = self.opts["policy"] == "ppo"
        changes = {}
        for param in params:
            if param.name == "policy" and not ppo and param.value in HEURISTICS:
                changes["policy"] = make_policy(param.value, self.cfg.layout, self.seed)
            elif param.name == "checkpoint" and ppo and self.opts["mode"] == "act":
                try:
                    agent, observation = load_agent_for(param.value, self.cfg)
                except ValueError as e:
                    self.get_logger().error(f"kept the previous policy: {e}")
                    return SetParametersResult(successful=False, reason=str(e))
                changes["policy"] = agent_policy(agent, observation, self.cfg.layout)
            elif param.name == "policy":
                return SetParametersResult(successful=False, reason=(
                    f"policy: {param.value!r}: only a switch between heuristics "
                    f"({', '.join(HEURISTICS)}) is possible at run time"))
            elif param.name in NODE_DEFAULTS:
                return SetParametersResult(successful=False,
                                           reason=f"{param.name}: read at start-up only")
        if "policy" in changes:
            self.scheduler.policy = changes["policy"]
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
            if self.fed is not None:
                self.fed.start()
        decision, notes = self.scheduler.decide(convert.msg_to_report(msg))
        for code, text in notes:
            self.log.warning(code, text)
        stamp = convert.from_time(msg.header.stamp)
        self.assign_pub.publish(convert.assignments_to_msg(
            decision.slot, self.cfg.warehouse_id, stamp, decision.assignments))
        self.queue_pub.publish(convert.queue_stats_to_msg(
            decision.stats, self.cfg.warehouse_id, stamp))

    def on_update(self, u: dict) -> None:
        agent = self.learner.agent
        self.get_logger().info(f"update {agent.updates}: {agent.steps} steps, policy loss "
                               f"{u['policy_loss']:.4f}, value loss {u['value_loss']:.4f}, "
                               f"entropy {u['entropy']:.3f}")
        if self.fed is not None:
            self.fed.after_update()   # the round's barrier: may load the global model
        path = self.opts["checkpoint"]
        if path and agent.updates - self.saved_updates >= self.opts["checkpoint_every"]:
            save_checkpoint(Path(path), {**self.learner.state_dict(), "config": self.cfg})
            self.saved_updates = agent.updates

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
    def body():
        node = WmsScheduler()
        # federated: the round callbacks must run while the report callback waits
        executor = MultiThreadedExecutor(2) if node.fed else SingleThreadedExecutor()
        executor.add_node(node)
        executor.spin()

    return run_node("wms_scheduler", body, args)


if __name__ == "__main__":
    sys.exit(main())
