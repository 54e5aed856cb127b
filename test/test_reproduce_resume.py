"""./wms reproduce --resume: a stopped reproduction goes on with the plan it started with,
and its training runs end as runs never stopped would."""

from __future__ import annotations

import dataclasses
import json

import pytest

from sim_warehouse.config import ConfigError
from wms_tools.experiments import reproduce

# two copies of each warehouse, 3 updates per episode: seconds per training run
PLAN = dataclasses.replace(reproduce.QUICK, envs=2, rollout_steps=240, checkpoint_every=1)


def _run(out, episodes: int, resume: bool = False) -> dict:
    return reproduce.train_job("paper", "fl", 0, PLAN, 1, 3, out, episodes=episodes,
                               resume=resume)


def test_a_stopped_run_resumed_ends_as_one_never_stopped(tmp_path):
    whole = _run(tmp_path / "whole", episodes=4)
    _run(tmp_path / "stopped", episodes=2)   # stopped halfway, its checkpoints kept
    resumed = _run(tmp_path / "stopped", episodes=4, resume=True)
    assert whole["updates"] == resumed["updates"] > PLAN.updates(2, 720)
    assert resumed["logs"] == whole["logs"]
    assert resumed["episodes"] == whole["episodes"] == 4
    again = _run(tmp_path / "stopped", episodes=4, resume=True)   # finished: read back
    assert again["logs"] == whole["logs"]


def test_resume_takes_only_the_plan_it_started_with(tmp_path):
    first = reproduce._stamp_plan(tmp_path, "paper", PLAN, resume=False)
    assert reproduce._stamp_plan(tmp_path, "paper", PLAN, resume=True) == first * 2
    assert json.loads((tmp_path / "plan.json").read_text())["commits"] == first * 2
    with pytest.raises(ConfigError, match="differs in: seeds"):
        reproduce._stamp_plan(tmp_path, "paper", dataclasses.replace(PLAN, seeds=3),
                              resume=True)
    with pytest.raises(ConfigError, match="another preset"):
        reproduce._stamp_plan(tmp_path, "paper_heavy", PLAN, resume=True)
