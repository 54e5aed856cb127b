"""The warm start (wms_scheduler.imitation): after it alone the deployed policy acts as its
teacher does on held-out states and queues no more than the teacher; PPO goes on from it."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from sim_warehouse.config import load_preset
from wms_scheduler.evaluation import evaluate, evaluation_seed
from wms_scheduler.imitation import Imitation, ImitationConfig, agreement
from wms_scheduler.policies import make_policy
from wms_scheduler.trainer import PROFILES, agent_policy, learners_for

pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def imitated():
    torch.set_num_threads(1)
    cfg = load_preset("paper_heavy")[0]
    ppo = PROFILES["per_robot"].ppo(seed=0)
    (learner,) = learners_for([cfg], 64, 0, ppo, "per_robot")
    imitation = Imitation(learner, ImitationConfig(), seed=0)
    stats = []
    while not imitation.done:
        stats.append(imitation.epoch())
    return learner, stats


def test_the_warm_start_agrees_with_nearest_on_held_out_states(imitated):
    learner, stats = imitated
    assert stats[0]["beta"] == 1.0 and stats[-1]["beta"] < 0.01   # DAgger: the student drives
    assert stats[-1]["imitation_loss"] < stats[0]["imitation_loss"]
    held_out = agreement(learner, "nearest", 720, evaluation_seed(0))
    assert held_out["decisions"] > 1000
    # the same kinds to the same types of robot on 95% of the decisions (which of several
    # free robots of one type takes a task is the teacher's fleet order: see agreement)
    assert held_out["type_agreement"] >= 0.95, held_out
    assert held_out["decision_agreement"] >= 0.9, held_out


def test_after_the_warm_start_the_queue_is_no_longer_than_nearests(imitated):
    learner, _ = imitated
    cfg = learner.config
    student = agent_policy(learner.agent, "per_robot", cfg.layout)
    mine, near = evaluate([cfg, cfg], [student, make_policy("nearest", cfg.layout)],
                          episodes=20)
    m, n = mine.estimates["time_avg_queue"], near.estimates["time_avg_queue"]
    assert m.mean <= n.mean + n.half_width, (m, n)


def test_the_imitation_counts_its_steps_and_ppo_goes_on_from_it(imitated):
    learner, _ = imitated
    c = ImitationConfig()
    assert learner.agent.steps == c.iterations * c.steps * learner.env.num_envs
    assert learner.agent.return_rms.count > 1    # the reward scale PPO goes on with
    before = [p.detach().clone() for p in learner.agent.net.parameters()]
    stats = learner.rollout_and_update()
    assert np.isfinite(stats["policy_loss"])
    assert any(not torch.equal(a, b) for a, b in zip(before, learner.agent.net.parameters()))


def test_bad_imitation_settings_are_one_line():
    with pytest.raises(ValueError, match="warm-start: 'closest': not a heuristic"):
        ImitationConfig(teacher="closest")
    with pytest.raises(ValueError, match=r"imitation.beta: 1.5: out of range"):
        ImitationConfig(beta=1.5)
