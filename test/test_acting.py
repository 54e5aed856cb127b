"""The deployed policy (wms_scheduler.acting): work-conserving, the policy's choices kept,
and no collapse of a policy whose most probable action is to idle."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from sim_warehouse.config import load_preset
from sim_warehouse.kinds import IDLE, RETRIEVAL, STORAGE
from wms_scheduler.acting import ACTING, check_acting, work_conserving
from wms_scheduler.evaluation import evaluate
from wms_scheduler.observation import observation_size
from wms_scheduler.policies import make_policy
from wms_scheduler.ppo import PPO, PPOConfig
from wms_scheduler.trainer import agent_policy


def _granted(actions, queue_len, free):
    """What the queues hand out (sim_warehouse.queues): requests in fleet order, up to
    each queue's length; the rest idle."""
    out = np.where(free, actions, IDLE)
    for kind, q in ((STORAGE, 0), (RETRIEVAL, 1)):
        asks = out == kind
        out[asks & (np.cumsum(asks, 1) > queue_len[:, q:q + 1])] = IDLE
    return out


@settings(max_examples=200, deadline=None)
@given(st.integers(1, 4), st.integers(1, 8), st.data())
def test_work_conserving_keeps_the_grants_and_leaves_no_task_to_an_idle_robot(n, k, data):
    rng = np.random.default_rng(data.draw(st.integers(0, 2**31)))
    free = rng.random((n, k)) < 0.6
    queue_len = rng.integers(0, 4, (n, 2))
    mask = np.ones((n, k, 3), bool)
    mask[..., STORAGE] = free & (queue_len[:, :1] > 0)
    mask[..., RETRIEVAL] = free & (queue_len[:, 1:] > 0)
    logp = np.log(rng.dirichlet(np.ones(3), (n, k)))
    logp = np.where(mask, logp, -1e9)
    chosen = logp.argmax(-1).astype(np.int8)
    out = work_conserving(logp, chosen, queue_len, free)
    granted = _granted(chosen, queue_len, free)
    # every task the chosen actions would get stays with its robot
    assert np.all(out[granted != IDLE] == granted[granted != IDLE])
    # never more requests than tasks, nothing for a busy robot
    assert np.all(out[~free] == IDLE)
    for kind, q in ((STORAGE, 0), (RETRIEVAL, 1)):
        assert np.all((out == kind).sum(1) <= queue_len[:, q])
    # work-conserving: robots dispatched = min(free robots, tasks waiting)
    assert np.array_equal((out != IDLE).sum(1), np.minimum(free.sum(1), queue_len.sum(1)))


def test_work_conserving_gives_a_left_task_to_the_most_probable_robot():
    # one storage task, three free robots that all prefer idle; robot 2 least so
    logp = np.log(np.array([[[0.9, 0.1, 0.0], [0.8, 0.2, 0.0], [0.6, 0.4, 0.0]]]) + 1e-12)
    out = work_conserving(logp, logp.argmax(-1), np.array([[1, 0]]), np.ones((1, 3), bool))
    assert out.tolist() == [[IDLE, IDLE, STORAGE]]


def test_acting_names_are_checked():
    assert [check_acting(a) for a in ACTING] == list(ACTING)
    with pytest.raises(ValueError, match="acting: 'greedy': expected one of deployed"):
        check_acting("greedy")


def test_a_policy_that_prefers_to_idle_collapses_unless_deployed():
    # the collapse of issue 14: a young policy whose most probable action is "idle" lets
    # the queue grow; the deployed policy still serves every task it can
    cfg = dataclasses.replace(load_preset("paper_heavy")[0], episode_slots=240)
    k = cfg.n_robots
    agent = PPO(observation_size("per_robot", k), [3] * k,
                PPOConfig(network="per_robot", hidden=(16, 16)))
    with torch.no_grad():
        last = agent.net.policy.head[-1]
        last.weight.zero_()
        last.bias.copy_(torch.tensor([3.0, 0.0, 0.0]))   # idle e^3 = 20x as probable
    queues = {}
    for acting in ("most_probable", "deployed"):
        pol = agent_policy(agent, "per_robot", cfg.layout, acting)
        queues[acting] = evaluate([cfg], pol, episodes=2)[0].estimates["time_avg_queue"].mean
    fcfs = evaluate([cfg], make_policy("fcfs_fastest", cfg.layout), episodes=2)[0]
    assert queues["most_probable"] > 20 * fcfs.estimates["time_avg_queue"].mean
    assert queues["deployed"] < 2 * fcfs.estimates["time_avg_queue"].mean
