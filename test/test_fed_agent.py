"""The PPO agent's weights in and out of the federation: what travels, what stays local."""

from __future__ import annotations

import re

import numpy as np
import pytest
import torch

from fed_server.client import FedClient
from fed_server.rounds import FedConfig, FedServerCore
from fed_server.signing import AllowList, SigningKey
from fed_server.weights import WeightsError
from sim_warehouse.config import ConfigError
from sim_warehouse.kinds import N_ACTIONS
from wms_scheduler.agent_weights import agent_architecture, agent_weights, load_weights
from wms_scheduler.federated import server_initial_model
from wms_scheduler.observation import observation_size
from wms_scheduler.ppo import PPO, PPOConfig

OBS, NVEC = 5, [3, 3]


def agent(seed: int) -> PPO:
    return PPO(OBS, NVEC, PPOConfig(hidden=(8, 8), seed=seed))


def test_only_policy_and_value_parameters_travel():
    a = agent(0)
    w = agent_weights(a)
    assert all(k.startswith(("policy.", "value.")) for k in w)
    assert "valid" not in w and not any("valid" in k for k in w)
    assert set(w) == {k for k, _ in a.net.named_parameters()}
    for k, p in a.net.named_parameters():
        np.testing.assert_array_equal(w[k], p.detach().numpy())
    assert all(v.dtype == np.float32 for v in w.values())
    arch = agent_architecture(a)
    assert arch.id == a.architecture_id and arch.size == sum(p.numel() for p in a.net.parameters())


def test_load_weights_is_in_place_and_leaves_local_state_alone():
    a, b = agent(0), agent(1)
    a.obs_rms.update(np.arange(20, dtype=np.float32).reshape(4, OBS))
    rms_before = a.obs_rms.state_dict()
    valid_before = a.net.valid.clone()
    params_before = [id(p) for p in a.net.parameters()]
    opt_params = [id(p) for g in a.optimizer.param_groups for p in g["params"]]
    load_weights(a, agent_weights(b))
    for (k, p), (_, q) in zip(a.net.named_parameters(), b.net.named_parameters()):
        assert torch.equal(p, q), k
    # the same parameter objects, so the optimizer (its moments local) still drives them
    assert [id(p) for p in a.net.parameters()] == params_before
    assert sorted(opt_params) == sorted(params_before)
    assert torch.equal(a.net.valid, valid_before)
    assert np.array_equal(a.obs_rms.mean, rms_before["mean"])
    assert a.obs_rms.count == rms_before["count"]


@pytest.mark.parametrize("change, match", [
    (lambda w: w.pop("value.0.bias"), "missing \\['value.0.bias'\\]"),
    (lambda w: w.update(extra=np.zeros(2)), "unexpected \\['extra'\\]"),
    (lambda w: w.update({"policy.0.weight": np.zeros((8, 6))}), "shape \\(8, 6\\)"),
    (lambda w: w["value.0.weight"].__setitem__((0, 0), np.inf), "not finite"),
])
def test_load_weights_refuses_what_does_not_fit_and_changes_nothing(change, match):
    a = agent(0)
    before = {k: v.copy() for k, v in agent_weights(a).items()}
    w = agent_weights(agent(1))
    change(w)
    with pytest.raises(WeightsError, match=match):
        load_weights(a, w)
    after = agent_weights(a)
    assert all(np.array_equal(before[k], after[k]) for k in before)


def test_a_federated_round_between_agents_gives_every_agent_the_average():
    agents = {m: agent(m) for m in (1, 2, 3)}
    keys = {m: SigningKey.generate(f"warehouse_{m}") for m in agents}
    server_key = SigningKey.generate("fed_server")
    arch = agent_architecture(agents[1])
    core = FedServerCore(agents, arch, FedConfig(m_bar=3), initial_weights=agent_weights(agents[1]),
                         allow_list=AllowList([k.public for k in keys.values()]),
                         server_key=server_key)
    clients = {m: FedClient(m, arch, keys[m], server_key.public) for m in agents}
    want = {k: np.mean([agent_weights(a)[k].astype(np.float64) for a in agents.values()], 0)
            for k in agent_weights(agents[1])}
    ann = core.start_round(0.0)
    for m in ann.selected:
        update = clients[m].make_update(agent_weights(agents[m]), ann.round, 256)
        assert core.receive(update, 1.0) is None
    res = core.finish_round(1.0)
    for m, a in agents.items():
        assert clients[m].accept_global(res.global_weights) is None
        load_weights(a, res.global_weights.arrays())
        got = agent_weights(a)
        for k in want:
            np.testing.assert_allclose(got[k], want[k], rtol=0, atol=1e-7)
    assert clients[1].version == 1
    # the loaded weights are what the nets compute with: identical outputs everywhere
    x = torch.as_tensor(np.random.default_rng(0).standard_normal((4, OBS)), dtype=torch.float32)
    outs = [a.net.value(x) for a in agents.values()]
    assert all(torch.equal(outs[0], o) for o in outs)


def test_the_servers_version_0_is_a_fresh_agent_of_the_wms_architecture():
    arch, init = server_initial_model({"n_robots": 2, "observation": "paper", "init_seed": 5})
    wms = PPO(observation_size("paper", 2), [N_ACTIONS] * 2, PPOConfig(seed=5))
    assert arch == agent_architecture(wms)
    want = agent_weights(wms)
    assert list(init) == list(want)
    assert all(np.array_equal(init[k], want[k]) for k in want)


@pytest.mark.parametrize("params, message", [
    ({"n_robots": 0}, "n_robots: 0: out of range"),
    ({"init_seed": -1}, "init_seed: -1: out of range"),
    ({"observation": "x"}, "observation: 'x'"),
    ({"network": "cnn"}, "ppo.network: 'cnn'"),
    ({"n_robots": 2.5}, "n_robots: 2.5: expected int"),
])
def test_bad_initial_model_params_name_the_parameter(params, message):
    with pytest.raises(ConfigError, match=f"^{re.escape(message)}"):
        server_initial_model(params)
