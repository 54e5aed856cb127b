"""./wms train: the files it writes, resume, bad input."""

from __future__ import annotations

import csv
import json
import subprocess

import pytest

from sim_warehouse.config import load_preset
from wms_scheduler.policy_spec import load_agent_for
from wms_tools.cli import train as cmd_train
from wms_tools.launch import workspace

WMS = str(workspace.ROOT / "wms")


def _train(*args, timeout=300):
    return subprocess.run([WMS, "train", *args], capture_output=True, text=True,
                          timeout=timeout)


@pytest.mark.slow
def test_train_writes_logs_checkpoints_and_a_plot_and_resumes(tmp_path):
    out = tmp_path / "run"
    run = _train("--episodes", "2", "--envs", "2", "--rollout-steps", "128", "--out", str(out))
    assert run.returncode == 0, run.stderr[-2000:]
    summary = json.loads((out / "summary.json").read_text())
    assert (out / "training.png").stat().st_size > 10_000
    for cfg in load_preset("paper"):
        rows = list(csv.DictReader(open(out / cfg.name / "log.csv")))
        # 2 copies end their 720-slot window together: episodes come in pairs
        assert len(rows) == summary["warehouses"][cfg.name]["episodes"] >= 2
        assert all(float(r["mean_queue"]) >= 0 for r in rows)
        agent, _ = load_agent_for(out / cfg.name / "checkpoint.pt", cfg)
        assert agent.steps == summary["warehouses"][cfg.name]["steps"]
    again = _train("--episodes", "4", "--envs", "2", "--rollout-steps", "128", "--out",
                   str(out), "--resume")
    assert again.returncode == 0, again.stderr[-2000:]
    rows = list(csv.DictReader(open(out / "warehouse_1" / "log.csv")))
    assert [int(r["episode"]) for r in rows] == list(range(len(rows))) and len(rows) >= 4


def test_bad_training_input_exits_2_with_one_line(tmp_path, capsys):
    for args, key in ((["--seed", "1000"], "seed: 1000"), (["--episodes", "0"], "--episodes"),
                      (["--preset", "nowhere"], "nowhere"),
                      (["--learning-rate", "-1"], "learning_rate")):
        assert cmd_train.main([*args, "--out", str(tmp_path / "x")]) == 2, args
        err = capsys.readouterr().err
        assert len(err.strip().splitlines()) == 1 and key in err, err
    assert not (tmp_path / "x").exists()


@pytest.mark.parametrize("mode, damaged", [("dl", "warehouse_1/checkpoint.pt"),
                                           ("fl", "fed_server.pt")])
def test_resume_from_an_empty_checkpoint_exits_2_with_one_line(tmp_path, capsys, mode, damaged):
    (tmp_path / damaged).parent.mkdir(parents=True, exist_ok=True)
    (tmp_path / damaged).write_bytes(b"")   # what a crash between create and write leaves
    assert cmd_train.main(["--mode", mode, "--resume", "--out", str(tmp_path)]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and damaged in err and "empty file" in err, err



def test_the_profile_sets_the_batch_and_flags_override_it():
    from wms_scheduler.ppo import PPOConfig
    from wms_scheduler.trainer import PROFILES

    parse = cmd_train.parser().parse_args
    assert cmd_train.ppo_config(parse(["--profile", "paper"])) == PPOConfig(seed=0)
    fast = cmd_train.ppo_config(parse([]))    # the default profile
    assert fast == PROFILES["fast"].ppo(seed=0)
    mine = cmd_train.ppo_config(parse(["--num-minibatches", "4", "--learning-rate", "1e-3"]))
    assert (mine.num_minibatches, mine.learning_rate, mine.rollout_steps) == \
        (4, 1e-3, PROFILES["fast"].rollout_steps)
