"""The WMS node with policy:=ppo: learning over ROS = learning in-process; act mode; bad
checkpoints refused."""

from __future__ import annotations

import dataclasses
import subprocess
import time

import numpy as np
import pytest
import torch
from graph_util import (
    graph_env,
    node_command,
    probe_node,
    set_parameter,
    spin_until,
    start,
    stop,
)

from ros_adapters import qos
from sim_warehouse.config import load_preset
from wms_scheduler.policy_spec import load_agent_for
from wms_scheduler.ppo import PPOConfig
from wms_scheduler.trainer import WarehouseLearner

CFG = load_preset("paper")[0]
ROLLOUT = 32
UPDATES = 3
SLOTS = ROLLOUT * UPDATES + 1   # the report of slot 32 u closes the u-th rollout
PPO_PARAMS = {"ppo__rollout_steps": ROLLOUT, "ppo__update_epochs": 2}

# every test starts WMS node processes
pytestmark = pytest.mark.ros


def _learn_in_process() -> tuple[WarehouseLearner, list[float]]:
    """The trainer with one parallel warehouse: seed 0 gives the engine seed
    train_seed(0, 1) = 1, the seed the paper preset gives warehouse 1's sim node."""
    torch.set_num_threads(1)
    assert CFG.seed == 1
    learner = WarehouseLearner.create(CFG, 1, 0, PPOConfig(rollout_steps=ROLLOUT,
                                                           update_epochs=2, seed=0))
    rewards = []
    step = learner.env.step

    def recording_step(action):
        out = step(action)
        rewards.append(float(out[2][0]))
        return out

    learner.env.step = recording_step
    for _ in range(UPDATES):
        learner.rollout_and_update()
    return learner, rewards


def test_learning_over_ros_gives_the_in_process_rewards_and_weights(tmp_path):
    from wms_msgs.msg import AssignmentArray, QueueState, WarehouseReport

    ckpt = tmp_path / "w1.pt"
    env = graph_env()
    queue = {}
    with probe_node(env) as (node, executor):
        node.create_subscription(QueueState, "/warehouse_1/queue",
                                 lambda m: queue.setdefault(m.slot, m), qos.SLOT_TOPICS)
        node.create_subscription(WarehouseReport, "/warehouse_1/report", lambda m: None,
                                 qos.SLOT_TOPICS)
        node.create_subscription(AssignmentArray, "/warehouse_1/assignments", lambda m: None,
                                 qos.SLOT_TOPICS)
        wms = start(node_command("wms_scheduler", policy="ppo", mode="learn", policy_seed=0,
                                 checkpoint=str(ckpt), wait_for_recorder=True, **PPO_PARAMS),
                    env, tmp_path / "wms.log")
        sim = start(node_command("sim_warehouse", max_slots=SLOTS, wait_for_recorder=True,
                                 lockstep_timeout_s=30.0), env, tmp_path / "sim.log")
        try:
            assert spin_until(executor, lambda: len(queue) >= SLOTS, timeout=90), (
                (tmp_path / "wms.log").read_text()[-3000:])
            assert sim.wait(20) == 0
        finally:
            stop(sim, wms)
    learner, rewards = _learn_in_process()
    ros_rewards = [queue[t].reward for t in range(ROLLOUT * UPDATES)]
    np.testing.assert_allclose(ros_rewards, rewards, rtol=0, atol=1e-12)
    agent, observation = load_agent_for(ckpt, CFG)
    assert agent.updates == UPDATES and observation == "paper"
    for ours, theirs in zip(agent.net.parameters(), learner.agent.net.parameters()):
        torch.testing.assert_close(ours, theirs, rtol=0, atol=0)
    np.testing.assert_array_equal(agent.obs_rms.mean, learner.agent.obs_rms.mean)
    log = (tmp_path / "wms.log").read_text()
    assert f"update {UPDATES}:" in log

    # restarted, the learner resumes from its checkpoint
    restarted = start(node_command("wms_scheduler", policy="ppo", mode="learn",
                                   checkpoint=str(ckpt), **PPO_PARAMS), env,
                      tmp_path / "again.log")
    try:
        end = time.monotonic() + 30
        while "resuming" not in (tmp_path / "again.log").read_text():
            assert time.monotonic() < end and restarted.poll() is None, (
                (tmp_path / "again.log").read_text())
            time.sleep(0.2)
        assert f"after {UPDATES} updates" in (tmp_path / "again.log").read_text()
    finally:
        stop(restarted)


@pytest.fixture(scope="module")
def checkpoints(tmp_path_factory):
    d = tmp_path_factory.mktemp("ckpt")
    learner = WarehouseLearner.create(CFG, 2, 0, PPOConfig(rollout_steps=16))
    learner.rollout_and_update()
    learner.save(d / "w1.pt")
    other = dataclasses.replace(CFG, fleet=CFG.fleet[:4])
    WarehouseLearner.create(other, 1, 0, PPOConfig(rollout_steps=16)).save(d / "small.pt")
    (d / "corrupt.pt").write_bytes(b"\x80\x02garbage")
    (d / "empty.pt").write_bytes(b"")   # what a crash between creating and writing leaves
    return d


def test_act_mode_schedules_and_refuses_a_bad_checkpoint_at_run_time(tmp_path, checkpoints,
                                                                     crafted_pickles):
    from wms_msgs.msg import QueueState

    crafted, marker = crafted_pickles   # anyone on the domain may set `checkpoint`
    env = graph_env()
    queue = {}
    with probe_node(env) as (node, executor):
        node.create_subscription(QueueState, "/warehouse_1/queue",
                                 lambda m: queue.setdefault(m.slot, m), qos.SLOT_TOPICS)
        wms = start(node_command("wms_scheduler", policy="ppo", mode="act",
                                 checkpoint=str(checkpoints / "w1.pt")), env,
                    tmp_path / "wms.log")
        sim = start(node_command("sim_warehouse", lockstep_timeout_s=30.0), env,
                    tmp_path / "sim.log")
        try:
            assert spin_until(executor, lambda: len(queue) >= 50, timeout=60), (
                (tmp_path / "wms.log").read_text()[-3000:])
            results = {name: set_parameter(node, executor, "/warehouse_1/wms_scheduler",
                                           "checkpoint", str(checkpoints / name))
                       for name in ("corrupt.pt", "small.pt", "w1.pt")}
            for path in crafted:
                results[path.name] = set_parameter(node, executor, "/warehouse_1/wms_scheduler",
                                                   "checkpoint", str(path))
            results["nearest"] = set_parameter(node, executor, "/warehouse_1/wms_scheduler",
                                               "policy", "nearest")
            seen = len(queue)
            assert spin_until(executor, lambda: len(queue) >= seen + 20, timeout=30)
            assert wms.poll() is None and sim.poll() is None   # both kept running
        finally:
            stop(sim, wms)
    assert not results["corrupt.pt"].successful and "unreadable" in results["corrupt.pt"].reason
    assert not results["small.pt"].successful and "does not fit" in results["small.pt"].reason
    assert results["w1.pt"].successful
    assert not marker.exists(), "the crafted pickle ran in the WMS"
    for path in crafted:
        assert not results[path.name].successful and "unreadable" in results[path.name].reason
    assert not results["nearest"].successful
    assert "only a switch between heuristics" in results["nearest"].reason
    assert sum(m.dispatched_storage + m.dispatched_retrieval for m in queue.values()) > 0


@pytest.mark.parametrize("name, why", [("missing.pt", "no such file"),
                                       ("corrupt.pt", "unreadable"),
                                       ("empty.pt", "empty file"),
                                       ("small.pt", "does not fit")])
def test_act_mode_with_a_bad_checkpoint_exits_2_with_one_line(checkpoints, name, why):
    run = subprocess.run(node_command("wms_scheduler", policy="ppo", mode="act",
                                      checkpoint=str(checkpoints / name)),
                         env=graph_env(), capture_output=True, text=True, timeout=60)
    assert run.returncode == 2, run.stderr
    lines = [ln for ln in run.stderr.splitlines() if ln.startswith("wms_scheduler:")]
    assert len(lines) == 1 and why in lines[0] and "checkpoint" in lines[0], run.stderr
