"""Federated learning over ROS: fed_server + learning WMS nodes give, round by round, the
global models of the in-process federated trainer with the same seeds."""

from __future__ import annotations

import time

import numpy as np
import pytest
import torch
from graph_util import graph_env, node_command, probe_node, spin_until, start, stop

from fed_server.rounds import FedConfig
from fed_server.signing import AllowList, SigningKey, save_allow_list, save_key
from ros_adapters import convert_fed, qos
from sim_warehouse.config import load_preset
from wms_scheduler.federated import FederatedTrainer
from wms_scheduler.ppo import PPOConfig
from wms_scheduler.trainer import WarehouseLearner
from wms_tools.launch.graph import write_version_0

WAREHOUSES = (1, 2)
ROLLOUT, ROUNDS = 32, 3
PPO_PARAMS = {"ppo__rollout_steps": ROLLOUT, "ppo__update_epochs": 2}

# every test starts a federated graph of nodes
pytestmark = pytest.mark.ros


def _keys(directory):
    keys = {name: SigningKey.generate(name) for name in
            ["fed_server", *(f"warehouse_{m}" for m in WAREHOUSES)]}
    for key in keys.values():
        save_key(key, directory)
    save_allow_list(AllowList([k.public for n, k in keys.items() if n != "fed_server"]),
                    directory / "allowed_keys")


def _in_process_globals() -> list[dict]:
    torch.set_num_threads(1)
    cfgs = [c for c in load_preset("paper") if c.warehouse_id in WAREHOUSES]
    learners = [WarehouseLearner.create(c, 1, 0, PPOConfig(rollout_steps=ROLLOUT,
                                                           update_epochs=2, seed=0))
                for c in cfgs]
    trainer = FederatedTrainer(learners, FedConfig(m_bar=1, local_epochs=1, seed=0),
                               init_seed=0)
    return [trainer.round().global_weights.arrays() for _ in range(ROUNDS)]


def test_ros_federation_gives_the_in_process_global_models(tmp_path):
    from wms_msgs.msg import ModelWeights

    keys = tmp_path / "keys"
    keys.mkdir(mode=0o700)
    _keys(keys)
    env = graph_env()
    globals_seen = {}
    procs = []
    with probe_node(env) as (node, executor):
        node.create_subscription(
            ModelWeights, "/fed/global_weights",
            lambda m: globals_seen.setdefault(m.round, convert_fed.msg_to_weights(m, 10**8)),
            qos.LATCHED)
        procs.append(start(node_command(
            "fed_server", namespace="/", params_file=None, warehouses=list(WAREHOUSES),
            fed__m_bar=1, fed__local_epochs=1, fed__seed=0, fed__deadline_s=60.0,
            initial_model=write_version_0({"n_robots": 10, "observation": "paper",
                                           "init_seed": 0}, tmp_path / "v0.npz"),
            rounds=ROUNDS + 1,
            keys_dir=str(keys), checkpoint=str(tmp_path / "server.pt")),
            env, tmp_path / "server.log"))
        for m in WAREHOUSES:
            ns = f"/warehouse_{m}"
            procs.append(start(node_command(
                "wms_scheduler", namespace=ns, policy="ppo", mode="learn", policy_seed=0,
                fed__enabled=True, fed__keys_dir=str(keys), **PPO_PARAMS), env,
                tmp_path / f"wms_{m}.log"))
            procs.append(start(node_command(
                "sim_warehouse", namespace=ns, max_slots=ROLLOUT * ROUNDS + 1,
                lockstep_timeout_s=60.0), env, tmp_path / f"sim_{m}.log"))
        try:
            ok = spin_until(executor, lambda: len(globals_seen) > ROUNDS, timeout=150)
            logs = {p.name: p.read_text()[-1500:] for p in tmp_path.glob("*.log")}
            assert ok, logs
        finally:
            stop(*procs)
    expected = _in_process_globals()
    for version in range(1, ROUNDS + 1):
        got = globals_seen[version].arrays()
        for name, value in expected[version - 1].items():
            np.testing.assert_array_equal(got[name], value, err_msg=f"v{version} {name}")
    assert globals_seen[0].key_id and globals_seen[ROUNDS].key_id   # signed by the server


def test_a_restarted_wms_resumes_from_its_checkpoint_and_the_latest_global_model(tmp_path):
    env = graph_env()
    server = start(node_command(
        "fed_server", namespace="/", params_file=None, warehouses=[1], fed__m_bar=1,
        fed__local_epochs=1, fed__deadline_s=60.0),   # version 0: the committed model
        env, tmp_path / "server.log")
    wms_cmd = node_command("wms_scheduler", policy="ppo", mode="learn", fed__enabled=True,
                           checkpoint=str(tmp_path / "w1.pt"), **PPO_PARAMS)
    try:
        for run, slots in (("first", 2 * ROLLOUT + 1), ("again", 3)):
            wms = start(wms_cmd, env, tmp_path / f"wms_{run}.log")
            sim = start(node_command("sim_warehouse", max_slots=slots, lockstep_timeout_s=60.0),
                        env, tmp_path / f"sim_{run}.log")
            try:
                assert sim.wait(90) == 0, (tmp_path / f"wms_{run}.log").read_text()[-2000:]
            finally:
                stop(sim, wms)
        first = (tmp_path / "wms_first.log").read_text()
        again = (tmp_path / "wms_again.log").read_text()
        assert "starts from global model version 0" in first
        assert "round 1: sent" in first
        # the restart: its own checkpoint (2 updates), then the newest global (version 2)
        assert "after 2 updates" in again and "starts from global model version 2" in again
    finally:
        stop(server)


@pytest.mark.parametrize("signal", [2, 15], ids=["SIGINT", "SIGTERM"])
def test_a_wms_waiting_at_the_barrier_exits_0_at_once_on_a_stop_signal(tmp_path, signal):
    """No server: the WMS waits for the global model it must start from (for
    fed.wait_timeout_s, 120 s). Ctrl-C or SIGTERM ends the wait and the process, exit code
    0."""
    import subprocess

    env = graph_env()
    wms = start(node_command("wms_scheduler", policy="ppo", mode="learn", fed__enabled=True,
                             **PPO_PARAMS), env, tmp_path / "wms.log")
    sim = start(node_command("sim_warehouse", max_slots=10, lockstep_timeout_s=60.0), env,
                tmp_path / "sim.log")
    try:
        log = tmp_path / "wms.log"
        end = time.monotonic() + 120   # start-up on a busy machine: torch, the agent
        while "waiting for the global model" not in log.read_text():
            assert time.monotonic() < end and wms.poll() is None, log.read_text()[-2000:]
            time.sleep(0.1)
        time.sleep(0.5)   # inside the barrier's wait
        wms.send_signal(signal)
        try:
            rc = wms.wait(10)
        except subprocess.TimeoutExpired:
            rc = None
        assert rc == 0, (rc, (tmp_path / "wms.log").read_text()[-2000:])
    finally:
        stop(sim, wms)
