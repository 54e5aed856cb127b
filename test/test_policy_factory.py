"""The WMS's policy from its parameters, without ROS: start-up (heuristic, PPO act / learn /
resume) and run-time switches, each bad value refused with one line naming it."""

from __future__ import annotations

import dataclasses

import pytest
import torch

from sim_warehouse.config import ConfigError, load_preset
from sim_warehouse.world import SimWorld
from wms_scheduler.policies import make_policy
from wms_scheduler.policy_factory import POLICY_PARAMS, make_wms_policy, runtime_policy
from wms_scheduler.ppo import PPOConfig
from wms_scheduler.reward import RewardConfig
from wms_scheduler.scheduler import Scheduler
from wms_scheduler.trainer import WarehouseLearner

CFG = load_preset("paper")[0]
LEARN = {**POLICY_PARAMS, "policy": "ppo", "mode": "learn", "ppo.rollout_steps": 4,
         "ppo.update_epochs": 1}


def _one_line_error(p: dict, **kw) -> str:
    with pytest.raises(ConfigError) as err:
        make_wms_policy(p, CFG, **kw)
    assert "\n" not in str(err.value)
    return str(err.value)


def _run(policy, on_reward, slots: int) -> list:
    """The node's loop without ROS: report -> decision -> step; the decisions."""
    world, scheduler = SimWorld(CFG), Scheduler(CFG, policy, RewardConfig(), on_reward)
    decisions = []
    for _ in range(slots):
        decision, _ = scheduler.decide(world.report())
        world.apply(decision.slot, decision.assignments)
        decisions.append(decision)
    return decisions


def test_bad_start_up_values_are_refused_naming_them(tmp_path):
    why = _one_line_error({**POLICY_PARAMS, "policy": "fastest_first"})
    assert "'fastest_first'" in why and "fcfs_fastest" in why and "'ppo'" in why
    assert "fed.enabled" in _one_line_error(POLICY_PARAMS, federated=True)
    assert "mode: 'train'" in _one_line_error({**LEARN, "mode": "train"})
    assert "fed.enabled" in _one_line_error({**LEARN, "mode": "act"}, federated=True)
    assert "ppo.gamma" in _one_line_error({**LEARN, "ppo.gamma": 1.5})
    missing = str(tmp_path / "none.pt")
    why = _one_line_error({**LEARN, "mode": "act", "checkpoint": missing})
    assert why.startswith("checkpoint") and "no such file" in why


def test_mode_learn_gives_a_learner_that_records_rewards_and_updates():
    updates = []
    wms = make_wms_policy(LEARN, CFG, on_update=updates.append)
    assert wms.learner is wms.policy and not wms.resumed
    agent = wms.learner.agent
    rewards = [d.stats.reward for d in _run(wms.policy, wms.learner.reward, 4)]
    # the reward of slot t is recorded when slot t + 1 is decided, raw (update() scales it)
    assert [float(r[0]) for r in agent.rollout.reward] == rewards[:3]
    assert agent.updates == 0 and updates == []
    _run(wms.policy, wms.learner.reward, 2)   # a new world: what matters is the count
    assert agent.updates == 1 and len(updates) == 1 and agent.steps == 5


def test_resume_loads_the_checkpoints_agent_and_a_missing_file_starts_afresh(tmp_path):
    ckpt = tmp_path / "w1.pt"
    trained = WarehouseLearner.create(CFG, 1, 0, PPOConfig(rollout_steps=8, update_epochs=1))
    trained.rollout_and_update()
    trained.save(ckpt)
    wms = make_wms_policy({**LEARN, "checkpoint": str(ckpt)}, CFG)
    agent = wms.learner.agent
    assert wms.resumed and agent.updates == 1 and agent.config.rollout_steps == 8
    for ours, theirs in zip(agent.net.parameters(), trained.agent.net.parameters()):
        torch.testing.assert_close(ours, theirs, rtol=0, atol=0)
    fresh = make_wms_policy({**LEARN, "checkpoint": str(tmp_path / "new.pt")}, CFG)
    assert not fresh.resumed and fresh.learner.agent.updates == 0
    assert not all(torch.equal(a, b) for a, b in zip(fresh.learner.agent.net.parameters(),
                                                     agent.net.parameters()))


def test_run_time_switches_are_checked_by_the_core(tmp_path):
    heuristic = {**POLICY_PARAMS, "policy": "fcfs_fastest"}
    switched = _run(runtime_policy({"policy": "random"}, heuristic, CFG), None, 50)
    assert switched == _run(make_policy("random", CFG.layout, CFG.seed), None, 50)
    assert switched != _run(make_policy("fcfs_fastest", CFG.layout), None, 50)
    for change, why in [({"policy": "ppo"}, "only a switch between heuristics"),
                        ({"policy": "fastest_first"}, "'fastest_first': unknown"),
                        ({"checkpoint": "w1.pt"}, "policy:=ppo mode:=act only")]:
        with pytest.raises(ConfigError, match=why):
            runtime_policy(change, heuristic, CFG)
    ckpt = tmp_path / "w1.pt"
    WarehouseLearner.create(CFG, 1, 0, PPOConfig(rollout_steps=8)).save(ckpt)
    acting = {**POLICY_PARAMS, "policy": "ppo", "mode": "act", "checkpoint": str(ckpt)}
    assert callable(runtime_policy({"checkpoint": str(ckpt)}, acting, CFG))
    small = dataclasses.replace(CFG, fleet=CFG.fleet[:4])
    with pytest.raises(ConfigError, match="does not fit"):
        runtime_policy({"checkpoint": str(ckpt)}, acting, small)
    with pytest.raises(ConfigError, match="only a switch between heuristics"):
        runtime_policy({"policy": "nearest"}, acting, CFG)
