"""In-process federated training: the server core's rounds applied to the learners."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch

from fed_server.rounds import FedConfig
from sim_warehouse.config import load_preset
from wms_scheduler.agent_weights import agent_weights
from wms_scheduler.federated import FederatedTrainer
from wms_scheduler.ppo import PPOConfig
from wms_scheduler.trainer import WarehouseLearner

torch.set_num_threads(1)
PPO = PPOConfig(rollout_steps=16, minibatch_size=16, update_epochs=1)


def _learners(seed: int = 0):
    return [WarehouseLearner.create(dataclasses.replace(c, episode_slots=32), 2, seed, PPO)
            for c in load_preset("paper")]


def test_a_round_averages_the_selected_updates_and_only_they_load_it(capture_updates):
    trainer = FederatedTrainer(_learners(), FedConfig(m_bar=2, local_epochs=2), init_seed=0)
    start = [agent_weights(ln.agent) for ln in trainer.learners.values()]
    for a, b in zip(start[0].values(), start[2].values()):
        np.testing.assert_array_equal(a, b)      # the common initial model
    sent = capture_updates(trainer)
    result = trainer.round()
    assert len(result.selected) == 2 and result.accepted == result.selected
    glob = result.global_weights.arrays()
    for name, value in glob.items():  # eq 18: the plain mean of the selected updates
        mean = np.mean([np.float64(u[name]) for u in sent.values()], axis=0)
        np.testing.assert_array_equal(value, mean.astype(np.float32))
    for m, ln in trainer.learners.items():
        mine = agent_weights(ln.agent)
        same = all(np.array_equal(mine[k], glob[k]) for k in glob)
        assert same == (m in result.selected), m
        assert ln.agent.updates == 2
    # what stays local: the observation normalisers differ between warehouses
    rms = [ln.agent.obs_rms.mean for ln in trainer.learners.values()]
    assert not np.array_equal(rms[0], rms[1])


def test_rounds_are_reproducible_and_the_selection_follows_the_seed():
    runs = []
    for _ in range(2):
        trainer = FederatedTrainer(_learners(), FedConfig(m_bar=1, seed=4), init_seed=0)
        runs.append([trainer.round() for _ in range(3)])
    for a, b in zip(*runs):
        assert a.selected == b.selected
        assert a.global_weights.digest == b.global_weights.digest


def test_warehouses_of_different_fleets_cannot_federate():
    cfgs = load_preset("paper")
    small = dataclasses.replace(cfgs[1], fleet=cfgs[1].fleet[:4])
    learners = [WarehouseLearner.create(c, 1, 0, PPO) for c in (cfgs[0], small)]
    with pytest.raises(ValueError, match="one architecture"):
        FederatedTrainer(learners, FedConfig(m_bar=1), init_seed=0)
