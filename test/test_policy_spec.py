"""The one resolver (wms_scheduler.policy_spec): every kind of spec, the one fit check and
its one error text, every acting mode reachable from ./wms evaluate --acting."""

from __future__ import annotations

import json

import pytest
import torch

from sim_warehouse.config import ConfigError, load_preset
from wms_scheduler.acting import ACTING
from wms_scheduler.evaluation import evaluate
from wms_scheduler.federated import server_initial_model
from wms_scheduler.policy_factory import POLICY_PARAMS, make_wms_policy
from wms_scheduler.policy_spec import load_agent_for, resolve
from wms_scheduler.ppo import PPOConfig, RolloutBuffer
from wms_scheduler.rollout import Rollout
from wms_scheduler.trainer import WarehouseLearner, agent_policy, checkpoint_path, load_agent
from wms_tools.cli import evaluate as cmd_evaluate
from wms_tools.launch import workspace

torch.set_num_threads(1)
PAPER = load_preset("paper")
W1, W2 = PAPER[0], PAPER[1]
SMALL = PPOConfig(rollout_steps=8, update_epochs=1)
EIGHT = W1.replace(fleet=("AGV",) * 4 + ("AMR",) * 2 + ("cobot",) * 2)


def _run_dir(tmp_path, configs):
    for cfg in configs:
        learner = WarehouseLearner.create(cfg, 1, 0, SMALL)
        learner.rollout_and_update()
        learner.save(checkpoint_path(tmp_path, cfg))
    return tmp_path


def test_a_heuristic_is_one_object_per_layout_and_a_reference_one_per_configuration():
    pols, sources = resolve("nearest", PAPER)
    assert len({id(p) for p in pols}) == len({c.layout for c in PAPER})
    assert {s.kind for s in sources} == {"heuristic"}
    refs, sources = resolve("rollout", PAPER, seed=5)
    assert all(isinstance(p, Rollout) for p in refs) and len({id(p) for p in refs}) == 3
    assert [s.kind for s in sources] == ["reference"] * 3


def test_a_file_serves_every_configuration_and_a_run_directory_each_its_own(tmp_path):
    run = _run_dir(tmp_path, PAPER[:2])
    one = checkpoint_path(run, W1)
    pols, sources = resolve(str(one), PAPER[:2])
    assert pols[0] is pols[1]            # one agent, one layout: one forward per slot
    assert [s.trained_on for s in sources] == ["warehouse_1"] * 2
    pols, sources = resolve(str(run), PAPER[:2])
    assert pols[0] is not pols[1]
    assert [s.name for s in sources] == [str(checkpoint_path(run, c)) for c in PAPER[:2]]
    assert [s.trained_on for s in sources] == ["warehouse_1", "warehouse_2"]
    with pytest.raises(ValueError, match="warehouse_3/checkpoint.pt"):
        resolve(str(run), PAPER)
    with pytest.raises(ConfigError, match="'fcfs': unknown: not a heuristic"):
        resolve("fcfs", PAPER)
    with pytest.raises(ValueError, match="acting: 'greedy'"):
        resolve(str(one), PAPER[:1], acting="greedy")


def test_a_misfit_is_the_one_error_text_of_every_loader(tmp_path):
    """An mlp checkpoint of 10 robots on a fleet of 8: the resolver, the node's act and
    resume, the trainer's loader and fed_server's initial model all say the same."""
    ckpt = checkpoint_path(_run_dir(tmp_path, [W1]), W1)
    expected = (f"checkpoint {str(ckpt)!r} (trained on warehouse_1) does not fit "
                f"{EIGHT.name}: robots 10, not 8")
    act = {**POLICY_PARAMS, "policy": "ppo", "mode": "act", "checkpoint": str(ckpt)}
    learn = {**act, "mode": "learn"}
    loaders = [lambda: resolve(str(ckpt), [EIGHT]), lambda: load_agent_for(ckpt, EIGHT),
               lambda: make_wms_policy(act, EIGHT), lambda: make_wms_policy(learn, EIGHT)]
    for load in loaders:
        with pytest.raises(ConfigError) as err:
            load()
        assert str(err.value).endswith(expected) and "\n" not in str(err.value), err.value
    with pytest.raises(ConfigError) as err:
        server_initial_model({"n_robots": 8, "observation": "paper",
                              "initial_model": str(ckpt)})
    assert "does not fit" in str(err.value) and "robots 10, not 8" in str(err.value)
    assert resolve(str(ckpt), [W1])[1][0].kind == "checkpoint"   # its own fleet fits


def test_the_committed_model_still_loads_after_the_buffer_rename():
    model = workspace.ROOT / "docs" / "results" / "model" / "paper.npz"
    agent, observation = load_agent_for(model, W1)
    assert isinstance(agent.rollout, RolloutBuffer) and observation == "paper"
    (policy,), _ = resolve(str(model), [W1])
    assert callable(policy)


def _cli(capsys, *argv):
    rc = cmd_evaluate.main(list(argv))
    out, err = capsys.readouterr()
    assert rc == 0, err
    return json.loads(out)["warehouses"][0], json.loads(out)["acting"]


@pytest.mark.slow
def test_every_acting_mode_is_reachable_from_the_evaluate_command(tmp_path, capsys):
    (tiny,) = load_preset("small")          # 3 robots: quick episodes
    ckpt = checkpoint_path(_run_dir(tmp_path, [tiny]), tiny)
    agent, state = load_agent(ckpt)
    queues = {}
    for acting in ACTING:
        w, said = _cli(capsys, "--policy", str(ckpt), "--preset", "small", "--episodes", "2",
                       "--acting", acting, "--json")
        (direct,) = evaluate([tiny], agent_policy(agent, state["observation"], tiny.layout, acting),
                             episodes=2)
        assert said == acting and w["mean_queue"]["mean"] == pytest.approx(
            direct.estimates["mean_queue"].mean, rel=1e-12), acting
        queues[acting] = w["mean_queue"]["mean"]
    assert len(set(queues.values())) == len(ACTING), queues    # three different policies
    w, said = _cli(capsys, "--policy", str(ckpt), "--preset", "small", "--episodes", "2",
                   "--sample", "--json")                        # the old flag: --acting sample
    assert said == "sample" and w["mean_queue"]["mean"] == queues["sample"]
    _, default = _cli(capsys, "--policy", str(ckpt), "--preset", "small", "--episodes", "1",
                      "--json")
    assert default == "deployed"
    assert cmd_evaluate.main(["--policy", str(ckpt), "--acting", "greedy"]) == 2
    assert "invalid choice" in capsys.readouterr().err
