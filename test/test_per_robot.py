"""The per-robot agent: one model for any fleet size (observation and network "per_robot"),
so warehouses of 6, 10 and 14 robots federate; equivariance, masks, learning, checkpoints."""

from __future__ import annotations

import copy
import dataclasses

import numpy as np
import pytest
import torch

from fed_server.rounds import FedConfig
from sim_warehouse.config import Layout, WarehouseConfig, load_preset
from sim_warehouse.kinds import IDLE, RETRIEVAL, STORAGE
from sim_warehouse.view import action_mask
from wms_scheduler.agent_weights import agent_architecture, agent_weights, load_weights
from wms_scheduler.env import WarehouseVecEnv
from wms_scheduler.federated import FederatedTrainer
from wms_scheduler.observation import (
    PER_ROBOT_FEATURES,
    PER_ROBOT_GLOBAL,
    encode,
    observation_size,
)
from wms_scheduler.policies import random_policy
from wms_scheduler.ppo import PPO, PPOConfig
from wms_scheduler.trainer import PROFILES, WarehouseLearner, load_agent
from wms_tools.cli import train as cmd_train

PER_ROBOT = PROFILES["per_robot"]   # the widths and epochs we recommend

torch.set_num_threads(1)
MIXED = load_preset("mixed_fleets")
SMALL = PPOConfig(network="per_robot", hidden=(32, 32), rollout_steps=16, minibatch_size=16,
                  update_epochs=1, seed=3)
G, F = PER_ROBOT_GLOBAL, PER_ROBOT_FEATURES


def _busy_env(cfg: WarehouseConfig, n: int, seed: int, slots: int = 30) -> WarehouseVecEnv:
    """Environments after `slots` of random dispatching: some robots busy, tasks waiting."""
    env = WarehouseVecEnv([cfg] * n, seed, "per_robot")
    _, mask = env.reset()
    rng = np.random.default_rng(seed)
    policy = random_policy(rng)
    for _ in range(slots):
        _, mask, *_ = env.step(policy(env.view, mask))
    return env


def test_the_mixed_preset_has_three_fleet_sizes_at_moderate_load():
    from wms_scheduler.evaluation import rho_of

    assert [c.n_robots for c in MIXED] == [6, 10, 14]
    assert all(len(set(c.fleet)) == 3 for c in MIXED)          # mixed types
    for c in MIXED:
        assert 0.5 <= rho_of(c) <= 0.7, c.name


def test_the_observation_is_global_values_then_one_block_per_robot():
    cfg = MIXED[1].replace(rate_storage_per_min=3.3, rate_retrieval_per_min=3.3)  # rho ~1
    env = _busy_env(cfg, 16, seed=4)
    view, layout = env.view, env.engine.layout
    obs = encode("per_robot", view, layout)
    k = cfg.n_robots
    assert obs.shape == (16, observation_size("per_robot", k)) == (16, G + F * k)
    np.testing.assert_array_equal(obs[:, :2], view.queue_len)
    np.testing.assert_array_equal(obs[:, G - 1], view.robots.free.sum(1))
    blocks = obs[:, G:].reshape(16, k, F)
    np.testing.assert_array_equal(blocks[..., 0], ~view.robots.free)
    assert (view.queue_len > 0).any() and view.robots.free.any() and (~view.robots.free).any()
    # the head-task times are the engine's service times: every free robot takes the head
    # task of one kind (the queue hands the head to the first robot asking); the engine's
    # remaining service after the slot is that time less one slot
    checked = 0
    for kind, col in ((STORAGE, 5), (RETRIEVAL, 6)):
        free, has = view.robots.free, view.queue_len[:, kind - 1] > 0
        for robot in range(k):
            rows = np.flatnonzero(free[:, robot] & has)
            engine = copy.deepcopy(env.engine)   # a branch off the same state
            actions = np.full((16, k), IDLE, np.int8)
            actions[rows, robot] = kind
            engine.step(actions)
            expected = engine.service_s[rows, robot]
            np.testing.assert_allclose(blocks[rows, robot, col] * 100.0, expected, rtol=1e-5)
            checked += len(rows)
    assert checked > 20
    # the gap to the quickest free robot: >= 0 for free robots, 0 for the quickest
    for col in (7, 8):
        gap = np.where(view.robots.free, blocks[..., col], np.inf)
        waiting = view.queue_len[:, col - 7] > 0
        rows = waiting & view.robots.free.any(1)
        assert rows.sum() > 2 and (gap[rows] >= 0).all()
        np.testing.assert_allclose(gap[rows].min(1), 0.0, atol=1e-6)


def test_one_agent_acts_on_any_fleet_size_and_its_weights_load_across_fleets():
    agents = {}
    for cfg in MIXED:
        env = WarehouseVecEnv([cfg] * 3, 0, "per_robot")
        agents[cfg.n_robots] = PPO(env.obs_dim, env.nvec, SMALL)
    archs = {agent_architecture(a) for a in agents.values()}
    assert len(archs) == 1   # same id, tensor names and shapes: FedAvg takes them
    # the agent made for 6 robots acts on every fleet
    six = agents[6]
    assert all(six.fits(observation_size("per_robot", k), k) for k in (1, 6, 14))
    assert not six.fits(observation_size("rich", 6), 6)
    mlp = PPO(observation_size("per_robot", 6), [3] * 6, dataclasses.replace(SMALL, network="mlp"))
    assert mlp.fits(G + 6 * F, 6) and not mlp.fits(G + 10 * F, 10)
    for cfg in MIXED:
        env = _busy_env(cfg, 4, seed=1, slots=10)
        obs, mask = encode("per_robot", env.view, env.engine.layout), action_mask(env.view)
        action = six.act(obs, mask, learn=False)
        assert action.shape == (4, cfg.n_robots)
        assert np.take_along_axis(mask, action[..., None].astype(np.int64), -1).all()
    # the 14-robot agent's weights load into the 6-robot agent: then they act alike
    load_weights(six, agent_weights(agents[14]))
    env = _busy_env(MIXED[0], 4, seed=2, slots=10)
    obs, mask = encode("per_robot", env.view, env.engine.layout), action_mask(env.view)
    np.testing.assert_array_equal(six.act(obs, mask, learn=False, deterministic=True),
                                  agents[14].act(obs, mask, learn=False, deterministic=True))
    with pytest.raises(ValueError, match="observation shape"):
        six.act(np.zeros((1, G + F + 1), np.float32))
    with pytest.raises(ValueError, match="mask shape"):
        six.act(obs, mask[:, :-1])


def test_the_recommended_widths_act_on_any_fleet_with_one_architecture():
    """The per_robot profile, what the bench measures as per_robot_small: no tensor's
    shape depends on K, so agents made for 1, 6 and 14 robots average their weights, and
    after loading the same weights they give the same logits on the same fleet."""
    ppo = dataclasses.replace(SMALL, hidden=PER_ROBOT.hidden,
                              update_epochs=PER_ROBOT.update_epochs)
    agents = {k: PPO(observation_size("per_robot", k), [3] * k, ppo) for k in (1, 6, 14)}
    assert len({agent_architecture(a) for a in agents.values()}) == 1
    assert f"h={'x'.join(map(str, PER_ROBOT.hidden))}" in agents[1].architecture_id
    env = _busy_env(MIXED[2], 4, seed=6, slots=10)
    obs, mask = encode("per_robot", env.view, env.engine.layout), action_mask(env.view)
    load_weights(agents[1], agent_weights(agents[14]))
    with torch.no_grad():
        for agent in agents.values():
            assert agent.fits(obs.shape[1], 14)
            assert agent.act(obs, mask, learn=False).shape == (4, 14)
        x = agents[14]._obs(obs, learn=False)   # the same (fresh) normaliser in both
        np.testing.assert_allclose(agents[1].net.logits(x).numpy(),
                                   agents[14].net.logits(x).numpy(), atol=1e-5)
        np.testing.assert_allclose(agents[1].net.value(x).numpy(),
                                   agents[14].net.value(x).numpy(), atol=1e-5)


def _reference(net, obs: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Logits and value of a per_robot network written out plainly from its docstring:
    [global, robot k] concatenated into the embedding, torch.tanh, mean and max over
    robots, the heads on the concatenations."""
    def pooled(m, per_robot_out):
        g = obs[:, :G]
        robots = obs[:, G:].reshape(len(obs), -1, F)
        k = robots.shape[1]
        e = torch.tanh(m.embed(torch.cat([g[:, None].expand(-1, k, -1), robots], -1)))
        mean, top = e.mean(1), e.amax(1)
        if per_robot_out:
            x = torch.cat([e, mean[:, None].expand(-1, k, -1), top[:, None].expand(-1, k, -1)], -1)
        else:
            x = torch.cat([g, mean, top], -1)
        for layer in m.head:
            x = layer(x) if isinstance(layer, torch.nn.Linear) else torch.tanh(x)
        return x

    return pooled(net.policy, True), pooled(net.value, False)


@pytest.mark.parametrize("hidden", [PER_ROBOT.hidden, (16, 8, 8)])
def test_the_network_computes_what_its_docstring_says_on_any_fleet(hidden):
    """The per-robot split of the first layers and the sigmoid-based tanh give the plain
    network's outputs and gradients (to 1e-5), for 1, 6 and 14 robots."""
    agent = PPO(G + F * 6, [3] * 6, dataclasses.replace(SMALL, hidden=hidden))
    gen = torch.Generator().manual_seed(8)
    with torch.no_grad():   # random weights of a trained net's scale: units rarely saturate
        for p in agent.net.parameters():
            p.copy_(torch.randn(p.shape, generator=gen) / np.sqrt(p.shape[-1]))
    for k in (1, 6, 14):
        obs = torch.randn(5, G + F * k, generator=gen)   # normalised observations
        logits, value = agent.net.logits(obs), agent.net.value(obs)
        ref_logits, ref_value = _reference(agent.net, obs)
        assert logits.shape == (5, k, 3) and value.shape == (5, 1)
        np.testing.assert_allclose(logits.detach(), ref_logits.detach(), atol=1e-5)
        np.testing.assert_allclose(value.detach(), ref_value.detach(), atol=1e-5)
        params = list(agent.net.parameters())
        got = torch.autograd.grad((logits ** 2).sum() + value.sum(), params)
        want = torch.autograd.grad((ref_logits ** 2).sum() + ref_value.sum(), params)
        for a, b in zip(got, want):   # to 1e-5 of the largest: float32 sums in other orders
            np.testing.assert_allclose(a, b, atol=1e-5 * float(b.abs().max()))
    assert logits.std(1).min() > 0.01   # the robots' logits differ: the checks can fail


def _scrambled_agent() -> PPO:
    """A per-robot agent with large random weights, so robots' logits clearly differ."""
    agent = PPO(G + F * 10, [3] * 10, SMALL)
    gen = torch.Generator().manual_seed(5)
    with torch.no_grad():
        for p in agent.net.parameters():
            p.copy_(torch.randn(p.shape, generator=gen) * 0.5)
    return agent


def test_permuting_the_robots_permutes_their_logits_and_keeps_the_value():
    agent = _scrambled_agent()
    env = _busy_env(MIXED[1], 8, seed=3)
    obs = encode("per_robot", env.view, env.engine.layout)
    mask = action_mask(env.view)
    agent._obs(obs, learn=True)   # fill the normaliser
    perm = np.random.default_rng(0).permutation(10)
    blocks = obs[:, G:].reshape(8, 10, F)
    obs_p = np.concatenate([obs[:, :G], blocks[:, perm].reshape(8, -1)], 1)
    x, x_p = agent._obs(obs, False), agent._obs(obs_p, False)
    m, m_p = torch.as_tensor(mask), torch.as_tensor(mask[:, perm])
    with torch.no_grad():
        logp, logp_p = agent.net.dist(x, m), agent.net.dist(x_p, m_p)
        value, value_p = agent.net.value(x), agent.net.value(x_p)
        logits, logits_p = agent.net.policy(x), agent.net.policy(x_p)   # before masking
    np.testing.assert_allclose(logits_p.numpy(), logits[:, perm].numpy(), atol=1e-5)
    np.testing.assert_allclose(logp_p.numpy(), logp[:, perm].numpy(), atol=1e-5)
    np.testing.assert_allclose(value_p.numpy(), value.numpy(), rtol=1e-5, atol=1e-5)
    # the robots' logits do differ, so the checks above can fail
    assert logits.std(1).min() > 0.05


def test_sampled_actions_respect_the_masks_on_every_fleet():
    agent = _scrambled_agent()
    for cfg in MIXED:
        env = WarehouseVecEnv([cfg] * 32, seed=2, observation="per_robot")
        obs, mask = env.reset()
        acted = 0
        for _ in range(40):
            action = agent.act(obs, mask, learn=False)
            assert np.take_along_axis(mask, action[..., None], -1).all()
            acted += (action != IDLE).sum()
            obs, mask, *_ = env.step(action)
        assert acted > 0


def _learners(ppo: PPOConfig, seed: int = 0) -> list[WarehouseLearner]:
    return [WarehouseLearner.create(dataclasses.replace(c, episode_slots=32), 2, seed, ppo,
                                    "per_robot") for c in MIXED]


def test_warehouses_of_6_10_and_14_robots_federate(capture_updates):
    trainer = FederatedTrainer(_learners(SMALL), FedConfig(m_bar=2, local_epochs=1, seed=1),
                               init_seed=0)
    sent = capture_updates(trainer)
    for _ in range(2):
        sent.clear()
        result = trainer.round()
        assert len(result.selected) == 2 and result.accepted == result.selected
        glob = result.global_weights.arrays()
        for name, value in glob.items():   # eq 18 over the selected, whatever their fleets
            mean = np.mean([np.float64(u[name]) for u in sent.values()], axis=0)
            np.testing.assert_array_equal(value, mean.astype(np.float32))
        for m, ln in trainer.learners.items():
            mine = agent_weights(ln.agent)
            assert all(np.array_equal(mine[k], glob[k]) for k in glob) == (m in result.selected)
    # the normalisers stay local and are K-independent in shape
    rms = [ln.agent.obs_rms for ln in trainer.learners.values()]
    assert {r.block_rms.mean.shape for r in rms} == {(F,)}
    assert not np.array_equal(rms[0].block_rms.mean, rms[2].block_rms.mean)
    # what still keeps warehouses apart: another architecture (here hidden sizes)
    other = _learners(dataclasses.replace(SMALL, hidden=(16,)))[2]
    with pytest.raises(ValueError, match="one architecture"):
        FederatedTrainer([_learners(SMALL)[0], other], FedConfig(m_bar=1), init_seed=0)


def test_the_train_command_takes_the_network_and_refuses_a_fleet_sized_observation():
    args = cmd_train.parser().parse_args(["--network", "per_robot", "--observation",
                                          "per_robot", "--hidden", "64,32"])
    ppo = cmd_train.ppo_config(args)
    assert ppo.network == "per_robot" and ppo.hidden == (64, 32)
    assert cmd_train.ppo_config(cmd_train.parser().parse_args([])).network == "mlp"
    # the per_robot network brings its profile, observation and warm start
    args = cmd_train.parser().parse_args(["--network", "per_robot"])
    ppo = cmd_train.ppo_config(args)
    assert (ppo.hidden, ppo.update_epochs) == ((64, 64), 2)
    assert (args.profile, args.observation, args.warm_start) == ("per_robot", "per_robot",
                                                                "nearest")
    bad = ["--network", "per_robot", "--observation", "paper"]
    with pytest.raises(ValueError, match="--observation per_robot"):
        cmd_train.ppo_config(cmd_train.parser().parse_args(bad))
    assert cmd_train.main([*bad, "--preset", "mixed_fleets"]) == 2


def _wasted(cfg: WarehouseConfig, act, slots: int = 100, seed: int = 7) -> float:
    """Needless idling: robots left idle with a task still waiting that they could have
    taken, over the chances to dispatch (min(free robots, tasks waiting) per slot)."""
    env = WarehouseVecEnv([cfg] * 8, seed, "per_robot")
    obs, mask = env.reset()
    wasted = chances = 0
    for _ in range(slots):
        free, waiting = env.view.robots.free.sum(1), env.view.queue_len.sum(1)
        actions = act(obs, mask, env.view)
        obs, mask, _, _, _, info = env.step(actions)
        wasted += np.minimum(free - info["dispatched"].sum(1), info["queue"]).sum()
        chances += np.minimum(free, waiting).sum()
    return wasted / chances


@pytest.mark.slow
def test_the_per_robot_agent_learns_to_dispatch():
    # a small busy warehouse (rho 0.83): many chances to dispatch per update. The discount
    # is shorter than Table I's: at 0.995 the gain of dispatching one slot earlier drowns
    # in the noise of the next hundreds of slots (measured: 0.24 after 40 updates).
    cfg = WarehouseConfig(layout=Layout(P=4, Q=5), fleet=("AGV", "AMR", "cobot", "cobot"),
                          slot_s=10.0, rate_storage_per_min=2.0, rate_retrieval_per_min=2.0,
                          episode_slots=64)
    ppo = PPOConfig(network="per_robot", learning_rate=1e-3, hidden=(64, 64),
                    rollout_steps=32, minibatch_size=64, gamma=0.95, gae_lambda=0.8, seed=0)
    learner = WarehouseLearner.create(cfg, 8, 0, ppo, "per_robot")
    rand = random_policy(np.random.default_rng(0))
    random_waste = _wasted(cfg, lambda obs, mask, view: rand(view, mask))

    def agent(obs, mask, view):
        return learner.agent.act(obs, mask, learn=False)

    before = _wasted(cfg, agent)
    for _ in range(40):
        learner.rollout_and_update()
    after = _wasted(cfg, agent)
    # measured: random 0.36, untrained 0.36, after 40 updates 0.09 (PPO seeds 1-5: 0.07
    # to 0.11)
    assert random_waste > 0.25 and before > 0.25
    print(f"needless idling: random {random_waste:.3f}, untrained {before:.3f}, "
          f"trained {after:.3f}")
    assert after < 0.5 * random_waste, (random_waste, before, after)


def test_a_per_robot_checkpoint_resumes_exactly_and_serves_other_fleets(tmp_path):
    cfg = dataclasses.replace(MIXED[0], episode_slots=20)
    straight = WarehouseLearner.create(cfg, 2, 7, SMALL, "per_robot")
    for _ in range(2):
        straight.rollout_and_update()
    straight.save(tmp_path / "ckpt.pt")
    for _ in range(2):
        straight.rollout_and_update()
    resumed = WarehouseLearner.load(tmp_path / "ckpt.pt")
    assert resumed.agent.config == SMALL
    assert resumed.agent.architecture_id == straight.agent.architecture_id
    for _ in range(2):
        resumed.rollout_and_update()
    for a, b in zip(straight.agent.net.parameters(), resumed.agent.net.parameters()):
        np.testing.assert_array_equal(a.detach().numpy(), b.detach().numpy())
    for part in ("global_rms", "block_rms"):
        s, r = getattr(straight.agent.obs_rms, part), getattr(resumed.agent.obs_rms, part)
        np.testing.assert_array_equal(s.mean, r.mean)
        np.testing.assert_array_equal(s.var, r.var)
    # the 6-robot checkpoint's agent schedules the 14-robot warehouse
    agent, state = load_agent(tmp_path / "ckpt.pt")
    assert state["observation"] == "per_robot" and len(agent.nvec) == 6
    env = _busy_env(MIXED[2], 2, seed=5, slots=5)
    obs, mask = encode("per_robot", env.view, env.engine.layout), action_mask(env.view)
    assert agent.act(obs, mask, learn=False).shape == (2, 14)
