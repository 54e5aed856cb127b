"""The rollout reference (wms_scheduler/rollout.py): its copies reproduce the warehouse they
plan for, it keeps the action mask and its seed, and on the heavy preset it is no worse
than its base heuristic and clearly better than fcfs_fastest."""

from __future__ import annotations

import numpy as np
import pytest

from sim_warehouse.config import ConfigError, load_preset
from sim_warehouse.engine import BatchEngine
from sim_warehouse.kinds import IDLE, RETRIEVAL, STORAGE
from sim_warehouse.stats import mean_ci
from sim_warehouse.view import action_mask
from sim_warehouse.world import SimWorld
from wms_scheduler.evaluation import evaluate, evaluation_seed
from wms_scheduler.policies import nearest
from wms_scheduler.policy_factory import POLICY_PARAMS, make_wms_policy
from wms_scheduler.policy_spec import resolve
from wms_scheduler.reward import RewardConfig
from wms_scheduler.rollout import Rollout, idle_slowest
from wms_scheduler.scheduler import Scheduler

HEAVY = load_preset("paper_heavy")[0]        # warehouse 1, rho about 0.875


def test_idle_slowest_idles_the_slowest_assigned_robot_only():
    actions = np.array([[STORAGE, RETRIEVAL, IDLE, STORAGE], [IDLE] * 4], np.int8)
    speed = np.array([[2.0, 1.0, 0.5, 1.0]] * 2)
    # robots 1 and 3 tie as the slowest assigned: the later one stays idle
    assert idle_slowest(actions, speed).tolist() == [[STORAGE, RETRIEVAL, IDLE, IDLE], [IDLE] * 4]


def test_the_copies_replay_the_warehouse_exactly_without_arrivals():
    """With no arrivals and every waiting task among the view's heads, nothing is sampled:
    the copies' cost of the base's decision is the cost the warehouse itself then has."""
    busy_start = HEAVY.replace(rate_storage_per_min=8.0, rate_retrieval_per_min=8.0)
    quiet = HEAVY.replace(rate_storage_per_min=0.0, rate_retrieval_per_min=0.0)
    filled = BatchEngine([busy_start] * 6, seed=3)
    base = nearest(HEAVY.layout)
    for t in range(8):          # a few slots of load, then robots busy and tasks waiting
        v = filled.view()
        filled.step(base(v, action_mask(v)) if t % 2 else np.zeros((6, HEAVY.n_robots), int))
    world = BatchEngine([quiet] * 6, seed=0)
    world.load_state_dict(filled.state_dict())
    view = world.view()
    assert (view.queue_len <= HEAVY.n_robots).all() and view.queue_len.sum() > 0
    horizon = 7
    planned = Rollout(quiet, horizon=horizon, samples=2).costs(
        view, np.arange(6), base(view, action_mask(view)))
    real = np.zeros(6)
    for _ in range(horizon):
        v = world.view()
        real += world.step(base(v, action_mask(v))).queue_after.sum(1)
    assert planned.tolist() == np.stack([real, real], 1).tolist()


def _decisions(policy, slots: int = 25, n: int = 3, seed: int = 7):
    engine = BatchEngine([HEAVY] * n, seed=seed)
    out = []
    for _ in range(slots):
        view = engine.view()
        mask = action_mask(view)
        actions = policy(view, mask)
        out.append((actions, mask))
        engine.step(actions)
    return out


def test_rollout_keeps_the_action_mask():
    for actions, mask in _decisions(Rollout(HEAVY, horizon=4, samples=3, seed=1)):
        allowed = np.take_along_axis(mask, actions[..., None].astype(np.int64), -1)[..., 0]
        assert allowed.all()        # never a busy robot, never a kind with nothing waiting


def test_rollout_is_reproducible_from_its_seed():
    runs = [_decisions(Rollout(HEAVY, horizon=4, samples=3, seed=s)) for s in (5, 5)]
    assert all((a == b).all() for (a, _), (b, _) in zip(*runs))


def test_rollout_by_name_in_evaluate_and_in_the_wms_node():
    pols, sources = resolve("rollout", load_preset("paper"))
    assert all(isinstance(p, Rollout) for p in pols) and len({id(p) for p in pols}) == 3
    assert sources[0].kind == "reference"
    # the node's loop without ROS: report -> decision (view from the queue mirror) -> step
    policy = make_wms_policy({**POLICY_PARAMS, "policy": "rollout"}, HEAVY).policy
    world, scheduler = SimWorld(HEAVY), Scheduler(HEAVY, policy, RewardConfig())
    for _ in range(5):
        decision, _ = scheduler.decide(world.report())
        world.apply(decision.slot, decision.assignments)
    with pytest.raises(ConfigError, match="rollout"):
        make_wms_policy({**POLICY_PARAMS, "policy": "nearst"}, HEAVY)


@pytest.mark.slow
def test_rollout_no_worse_than_nearest_and_better_than_fcfs_fastest_at_heavy_load():
    """Paired over the same evaluation seeds (the same arrivals for every policy): the
    interval of rollout - nearest reaches 0 or below, that of rollout - fcfs_fastest lies
    below 0."""
    configs, episodes = [load_preset("paper_heavy")[1]], 15     # rho 0.883
    queue = {}
    for name in ("rollout", "nearest", "fcfs_fastest"):
        pols, _ = resolve(name, configs, seed=evaluation_seed(0))
        (res,) = evaluate(configs, pols, episodes=episodes, seed=0)
        queue[name] = res.samples["mean_queue"]
    mean, half = mean_ci(queue["rollout"] - queue["nearest"], 0.95)
    assert mean - half <= 0, (mean, half)
    mean, half = mean_ci(queue["rollout"] - queue["fcfs_fastest"], 0.95)
    assert mean + half < 0, (mean, half)
