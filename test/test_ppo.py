"""The PPO agent and its environments: masks, learning, exact resume, bad checkpoints."""

from __future__ import annotations

import dataclasses

import gymnasium as gym
import numpy as np
import pytest
import torch
from gymnasium.utils.env_checker import check_env

from sim_warehouse.config import load_preset
from sim_warehouse.engine import BatchEngine
from wms_scheduler.env import GymVecEnv, WarehouseEnv, WarehouseVecEnv
from wms_scheduler.policy_spec import load_agent_for
from wms_scheduler.ppo import PPO, PPOConfig
from wms_scheduler.trainer import WarehouseLearner, save_checkpoint

torch.set_num_threads(1)
PAPER = load_preset("paper")
SMALL = PPOConfig(rollout_steps=16, minibatch_size=16, update_epochs=2, seed=3)


def test_warehouse_env_passes_gymnasiums_checker():
    env = WarehouseEnv(dataclasses.replace(PAPER[0], episode_slots=30))
    check_env(env, skip_render_check=True)
    obs, info = env.reset(seed=5)
    assert env.observation_space.contains(obs)
    assert info["action_mask"].shape == (PAPER[0].n_robots, 3)
    # an episode is truncated at its time limit, never terminated
    ends = [env.step(env.action_space.sample())[2:4] for _ in range(30)]
    assert ends[-1] == (False, True) and not any(t or tr for t, tr in ends[:-1])


def test_vec_env_is_continuing_with_episode_windows():
    cfg = dataclasses.replace(PAPER[0], episode_slots=10)
    env = WarehouseVecEnv([cfg] * 3, seed=1)
    env.reset()
    plain = BatchEngine([cfg] * 3, seed=1)   # the same warehouses, never reset
    rng = np.random.default_rng(0)
    for t in range(1, 41):
        # mostly idle, so tasks pile up and stay across the windows' ends
        actions = rng.choice(3, (3, cfg.n_robots), p=[0.9, 0.05, 0.05]).astype(np.int8)
        _, _, _, term, trunc, info = env.step(actions)
        step = plain.step(actions)
        assert not term.any() and not trunc.any()
        assert info["episode_end"] == (t % 10 == 0)
        np.testing.assert_array_equal(info["queue"], step.queue_after.sum(1))
    assert info["queue"].sum() > 0


def test_sampled_actions_respect_the_masks():
    env = WarehouseVecEnv([PAPER[1]] * 64, seed=2)
    obs, mask = env.reset()
    agent = PPO(env.obs_dim, env.nvec, SMALL)
    for _ in range(50):
        action = agent.act(obs, mask, learn=False)
        assert np.take_along_axis(mask, action[..., None], -1).all()
        obs, mask, *_ = env.step(action)


class MatchTheSign(gym.Env):
    """Observation a random +-1 per dimension; reward 1 per action matching its sign
    (action 1 for +1, 0 for -1). Learnable only by reading the observation."""

    def __init__(self, dims: int = 2):
        self.observation_space = gym.spaces.Box(-1.0, 1.0, (dims,), np.float32)
        self.action_space = (gym.spaces.Discrete(2) if dims == 1
                             else gym.spaces.MultiDiscrete([2] * dims))
        self._t = 0

    def _draw(self):
        self._obs = self.np_random.choice([-1.0, 1.0], self.observation_space.shape)
        return self._obs.astype(np.float32)

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self._t = 0
        return self._draw(), {}

    def step(self, action):
        right = np.atleast_1d(action) == (self._obs > 0)
        self._t += 1
        return self._draw(), float(right.mean()), False, self._t >= 20, {}


@pytest.mark.parametrize("dims", [1, 3])
@pytest.mark.slow
def test_the_agent_learns_any_gymnasium_env_with_discrete_actions(dims):
    env = GymVecEnv([MatchTheSign(dims) for _ in range(8)], seed=0)
    cfg = PPOConfig(rollout_steps=32, minibatch_size=64, learning_rate=3e-3, ent_coef=0.0,
                    seed=0)
    agent = PPO(env.obs_dim, env.nvec, cfg)
    obs, mask = env.reset()
    for _ in range(30):
        while not agent.ready:
            action = agent.act(obs, mask)
            obs, mask, r, term, trunc, info = env.step(action)
            agent.record(r, term, trunc, info.get("final_obs"))
        agent.update(obs)
    test = np.random.default_rng(9).choice([-1.0, 1.0], (500, dims)).astype(np.float32)
    greedy = agent.act(test, learn=False, deterministic=True)
    assert (greedy == (test > 0)).mean() > 0.95   # chance is 0.5


def _weights(agent: PPO) -> list[np.ndarray]:
    return [p.detach().numpy().copy() for p in agent.net.parameters()]


def test_a_resumed_run_continues_exactly_as_if_never_stopped(tmp_path):
    cfg = dataclasses.replace(PAPER[0], episode_slots=20)
    straight = WarehouseLearner.create(cfg, 2, 7, SMALL)
    for _ in range(2):
        straight.rollout_and_update()
    straight.save(tmp_path / "ckpt.pt")
    for _ in range(3):
        straight.rollout_and_update()
    resumed = WarehouseLearner.load(tmp_path / "ckpt.pt")
    for _ in range(3):
        resumed.rollout_and_update()
    for a, b in zip(_weights(straight.agent), _weights(resumed.agent)):
        np.testing.assert_array_equal(a, b)
    assert [vars(e) for e in straight.log] == [vars(e) for e in resumed.log]
    assert straight.agent.obs_rms.mean.tolist() == resumed.agent.obs_rms.mean.tolist()
    assert resumed.agent.updates == 5 and len(resumed.log) > 0


def test_checkpoints_that_do_not_fit_are_refused_with_one_line(tmp_path):
    learner = WarehouseLearner.create(PAPER[0], 1, 0, SMALL)
    good = tmp_path / "w1.pt"
    learner.save(good)
    agent, observation = load_agent_for(good, PAPER[0])
    assert observation == "paper" and agent.obs_dim == 6 + PAPER[0].n_robots
    corrupt = tmp_path / "corrupt.pt"
    corrupt.write_bytes(b"not a checkpoint at all")
    foreign = tmp_path / "foreign.pt"
    save_checkpoint(foreign, {"something": 1})
    smaller = dataclasses.replace(PAPER[0], fleet=PAPER[0].fleet[:3])
    cases = [(tmp_path / "missing.pt", PAPER[0], "no such file"),
             (corrupt, PAPER[0], "unreadable"),
             (foreign, PAPER[0], "not a fed_wms checkpoint"),
             (good, smaller, "does not fit")]
    for path, cfg, why in cases:
        with pytest.raises(ValueError) as err:
            load_agent_for(path, cfg)
        assert why in str(err.value) and "\n" not in str(err.value)


def test_an_observation_of_the_wrong_size_is_refused():
    agent = PPO(8, [3, 3], SMALL)
    with pytest.raises(ValueError, match=r"observation shape \(1, 9\)"):
        agent.act(np.zeros((1, 9), np.float32))


def test_an_update_takes_the_optimizer_steps_the_config_states():
    # 16 steps x 5 environments = 80 samples: minibatches of 7 give 11 full and one of 3
    cfg = PPOConfig(rollout_steps=16, minibatch_size=7, update_epochs=3, seed=0)
    assert (cfg.batch_size(5), cfg.minibatches_per_epoch(5)) == (80, 12)
    learner = WarehouseLearner.create(PAPER[0], 5, 0, cfg)
    learner.rollout_and_update()
    steps = {int(s["step"]) for s in learner.agent.optimizer.state.values()}
    assert steps == {cfg.optimizer_steps_per_update(5)} == {36}
    # the defaults' figures in the docstring: Table I with 8 environments, and the WMS node
    assert PPOConfig().optimizer_steps_per_update(8) == 412
    assert PPOConfig().optimizer_steps_per_update(1) == 52


def test_num_minibatches_splits_each_epoch_into_that_many_steps():
    # 16 steps x 5 environments = 80 samples in 3 minibatches: of 27, 27 and 26
    cfg = PPOConfig(rollout_steps=16, num_minibatches=3, update_epochs=2, seed=0)
    assert cfg.samples_per_minibatch(80) == 27 and cfg.minibatches_per_epoch(5) == 3
    learner = WarehouseLearner.create(PAPER[0], 5, 0, cfg)
    learner.rollout_and_update()
    assert {int(s["step"]) for s in learner.agent.optimizer.state.values()} == {6}
    # 0 keeps Table I's minibatches of minibatch_size samples
    assert PPOConfig().samples_per_minibatch(80) == 20
    with pytest.raises(ValueError, match="num_minibatches"):
        PPOConfig(num_minibatches=-1)


def test_the_profiles_are_table_i_and_the_fast_setting():
    from wms_scheduler.trainer import PROFILES

    assert PROFILES["paper"].ppo(seed=3) == PPOConfig(seed=3)   # Table I: the defaults
    fast = PROFILES["fast"].ppo()
    assert fast.num_minibatches == 16 and PROFILES["fast"].envs == 256
    assert fast.samples_per_minibatch(fast.batch_size(256)) == 1024


def test_each_warehouse_of_a_run_draws_from_its_own_streams():
    from wms_scheduler.trainer import learners_for, train_seed

    learners = learners_for(PAPER, 1, 3, SMALL)
    assert [ln.agent.config.seed for ln in learners] == \
        [train_seed(3, c.warehouse_id) for c in PAPER]
    states = [ln.agent.sample_gen.get_state() for ln in learners]
    assert not any(torch.equal(states[0], s) for s in states[1:])
