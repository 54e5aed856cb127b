"""Checkpoint files (issue 10, item 5 and fed_server's part of item 6): loading never
unpickles (a crafted file runs nothing), an empty or truncated file is a one-line error,
a failed write leaves the old checkpoint, and a restored engine goes on exactly."""

from __future__ import annotations

import dataclasses
import os

import numpy as np
import pytest
import torch

from fed_server.rounds import FedConfig, FedServerCore
from fed_server.weights import Architecture
from sim_warehouse.config import load_preset
from sim_warehouse.engine import BatchEngine
from wms_scheduler.policy_factory import POLICY_PARAMS, make_wms_policy
from wms_scheduler.policy_spec import load_agent_for, resolve
from wms_scheduler.ppo import PPOConfig
from wms_scheduler.trainer import WarehouseLearner

torch.set_num_threads(1)
CFG = load_preset("paper")[0]
SMALL = PPOConfig(rollout_steps=8, update_epochs=1)
ARCH = Architecture("test:obs=3", (("w", (2, 3)),))
ACT = {**POLICY_PARAMS, "policy": "ppo", "mode": "act"}
LEARN = {**POLICY_PARAMS, "policy": "ppo", "mode": "learn"}


def _fed_core(value: float = 0.0) -> FedServerCore:
    return FedServerCore((1, 2), ARCH, FedConfig(m_bar=1),
                         initial_weights={"w": np.full((2, 3), value, np.float32)})


def _one_line(call) -> str:
    with pytest.raises(ValueError) as err:
        call()
    assert "\n" not in str(err.value)
    return str(err.value)


def _loaders(path):
    """Every reader of a checkpoint path: the WMS's start-up (act, learn resuming), the
    trainer's resume, the evaluation, fed_server's resume."""
    return [lambda: make_wms_policy({**ACT, "checkpoint": str(path)}, CFG),
            lambda: make_wms_policy({**LEARN, "checkpoint": str(path)}, CFG),
            lambda: load_agent_for(path, CFG),
            lambda: WarehouseLearner.load(path),
            lambda: resolve(str(path), [CFG]),
            lambda: _fed_core().load(path)]


def test_a_crafted_pickle_is_refused_unread_by_every_loader(crafted_pickles):
    files, marker = crafted_pickles
    for path in files:
        for load in _loaders(path):
            why = _one_line(load)
            assert str(path) in why and "unreadable" in why, why
            assert not marker.exists(), f"{why}: the pickle ran"


def test_empty_and_truncated_checkpoints_are_one_line_errors(tmp_path):
    wms, fed = tmp_path / "w1.pt", tmp_path / "fed.npz"
    WarehouseLearner.create(CFG, 1, 0, SMALL).save(wms)
    _fed_core().save(fed)
    for good in (wms, fed):
        data = good.read_bytes()
        empty, cut = tmp_path / f"empty_{good.name}", tmp_path / f"cut_{good.name}"
        empty.write_bytes(b"")   # a crash between creating the file and writing it
        cut.write_bytes(data[:len(data) // 2])
        for path, why in ((empty, "empty file"), (cut, "unreadable")):
            for load in _loaders(path):
                message = _one_line(load)
                assert why in message and str(path) in message, message


@pytest.mark.parametrize("kind", ["wms", "fed_server"])
def test_a_failed_write_leaves_the_old_checkpoint_and_no_temporary_file(tmp_path, monkeypatch,
                                                                        kind):
    path = tmp_path / "ckpt"
    if kind == "wms":
        learner = WarehouseLearner.create(CFG, 1, 0, SMALL)
        learner.save(path)
        learner.rollout_and_update()
        save, updates = learner.save, lambda: WarehouseLearner.load(path).agent.updates
    else:
        _fed_core(0.0).save(path)
        save = _fed_core(1.0).save

        def updates():
            core = _fed_core()
            core.load(path)
            return int(core.global_weights.arrays()["w"][0, 0])
    real_fsync, real_replace = os.fsync, os.replace
    calls = []

    def failing_fsync(fd):   # as a full disk fails at the flush to it
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(os, "fsync", failing_fsync)
    with pytest.raises(OSError, match="No space left"):
        save(path)
    assert updates() == 0 and os.listdir(tmp_path) == ["ckpt"]
    # a write that works is on the disk before it replaces the old file
    monkeypatch.setattr(os, "fsync", lambda fd: calls.append("fsync") or real_fsync(fd))
    monkeypatch.setattr(os, "replace", lambda *a: calls.append("replace") or real_replace(*a))
    save(path)
    assert updates() == 1 and os.listdir(tmp_path) == ["ckpt"]
    assert calls[:2] == ["fsync", "replace"]


def test_a_restored_engine_goes_on_exactly():
    # heavy arrivals while mostly idle: the queues outgrow their first capacity (64);
    # exponential service times draw from the engine's generator too
    cfg = dataclasses.replace(CFG, rate_storage_per_min=40.0, rate_retrieval_per_min=40.0,
                              service_model="exponential")
    rng = np.random.default_rng(0)
    actions = rng.choice(3, (60, 2, cfg.n_robots), p=[0.8, 0.1, 0.1]).astype(np.int8)
    engine = BatchEngine([cfg] * 2, seed=4)
    for a in actions[:30]:
        engine.step(a)
    assert engine.queues.capacity > 64
    restored = BatchEngine([cfg] * 2, seed=99)
    restored.load_state_dict(engine.state_dict())
    for a in actions[30:]:
        ours, theirs = engine.step(a), restored.step(a)
        for x, y in zip(ours.events, theirs.events):
            np.testing.assert_array_equal(x, y)
    np.testing.assert_array_equal(engine.queues.length, restored.queues.length)
    with pytest.raises(ValueError, match=r"engine state: next_task_id of shape \(2,\)"):
        BatchEngine([cfg] * 3).load_state_dict(engine.state_dict())
