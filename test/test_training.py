"""The one training driver (wms_scheduler.training): the warm start in DL and FL (an
imitation epoch is a local epoch the server averages after), exact FL resume, and
./wms train --warm-start end to end."""

from __future__ import annotations

import csv
import json

import numpy as np
import pytest
import torch

from fed_server.rounds import FedConfig
from sim_warehouse.config import ConfigError, load_preset
from wms_scheduler.agent_weights import agent_weights
from wms_scheduler.imitation import ImitationConfig
from wms_scheduler.policy_spec import load_agent_for
from wms_scheduler.ppo import PPOConfig
from wms_scheduler.trainer import checkpoint_path
from wms_scheduler.training import TrainingRun, train
from wms_tools.cli import train as cmd_train

torch.set_num_threads(1)
PAPER = load_preset("paper")
SMALL = PPOConfig(rollout_steps=8, update_epochs=1, num_minibatches=2)
WARM = ImitationConfig(iterations=1, steps=4, minibatches=2, minibatch_size=32)


def _same(a: dict, b: dict) -> bool:
    return a.keys() == b.keys() and all(np.array_equal(a[k], b[k]) for k in a)


def _first_epoch(mode: str) -> tuple[list[dict], list[dict], list[int]]:
    """Every warehouse's weights before and after the first epoch (or round) of a warm
    start, and its PPO updates then."""
    seen: dict[str, list] = {}

    def first(learners):
        if "after" not in seen:
            seen["after"] = [agent_weights(ln.agent) for ln in learners]
            seen["updates"] = [ln.agent.updates for ln in learners]

    run = TrainingRun(PAPER, SMALL, envs=2, mode=mode, updates=1, warm_start=WARM,
                      fed=FedConfig(m_bar=3, local_epochs=1))
    fresh = TrainingRun(PAPER, SMALL, envs=2, mode=mode, updates=0,
                        fed=FedConfig(m_bar=3, local_epochs=1))
    before = [agent_weights(ln.agent) for ln in train(fresh).learners]
    train(run, on_progress=first)
    return before, seen["after"], seen["updates"]


def test_an_fl_warm_start_round_averages_after_the_imitation_epochs():
    before, after, updates = _first_epoch("fl")
    assert updates == [0, 0, 0]                     # the round's epochs were imitation's
    assert all(_same(after[0], w) for w in after)   # every selected one holds the average
    assert not _same(after[0], before[0])           # which imitation moved


def test_a_dl_warm_start_leaves_every_warehouse_its_own_weights():
    before, after, updates = _first_epoch("dl")
    assert updates == [0, 0, 0]
    assert not _same(after[0], after[1]) and not _same(after[0], before[0])


def test_an_fl_run_resumed_goes_on_exactly(tmp_path):
    """Resumed learners keep their checkpoints' weights (the server its state), so two
    rounds in two runs equal two rounds in one."""
    fed = FedConfig(m_bar=2, local_epochs=1)
    straight = train(TrainingRun(PAPER, SMALL, envs=2, mode="fl", fed=fed, updates=3),
                     tmp_path / "a")
    train(TrainingRun(PAPER, SMALL, envs=2, mode="fl", fed=fed, updates=1), tmp_path / "b")
    resumed = train(TrainingRun(PAPER, SMALL, envs=2, mode="fl", fed=fed, updates=3),
                    tmp_path / "b", resume=True)
    for a, b in zip(straight.learners, resumed.learners):
        assert _same(agent_weights(a.agent), agent_weights(b.agent)), a.config.name
        assert a.agent.steps == b.agent.steps
    rounds = [(tmp_path / d / "fed_rounds.csv").read_text() for d in ("a", "b")]
    assert rounds[0] == rounds[1] and len(rounds[0].splitlines()) == 4


def test_a_training_run_needs_one_budget():
    with pytest.raises(ConfigError, match="episodes or updates"):
        TrainingRun(PAPER, SMALL, envs=2)
    with pytest.raises(ConfigError, match="mode: 'xl'"):
        TrainingRun(PAPER, SMALL, envs=2, mode="xl", episodes=1)


@pytest.mark.slow
def test_train_with_a_warm_start_end_to_end(tmp_path, capsys):
    out = tmp_path / "run"
    rc = cmd_train.main(["--preset", "small", "--envs", "4", "--episodes", "1",
                         "--warm-start", "nearest", "--warm-start-iterations", "2",
                         "--out", str(out)])
    assert rc == 0, capsys.readouterr().err
    summary = json.loads((out / "summary.json").read_text())
    assert summary["warm_start"]["teacher"] == "nearest"
    assert summary["warm_start"]["iterations"] == 2
    (cfg,) = load_preset("small")
    rows = list(csv.DictReader(open(out / cfg.name / "log.csv")))
    assert len(rows) == summary["warehouses"][cfg.name]["episodes"] >= 4
    agent, _ = load_agent_for(checkpoint_path(out, cfg), cfg)
    # 2 imitation epochs of 32 slots, then PPO for the rest of the 720-slot episode
    assert agent.steps == summary["warehouses"][cfg.name]["steps"] >= 4 * 720
    assert cmd_train.main(["--warm-start", "fcfs", "--out", str(tmp_path / "x")]) == 2
