"""Lean nodes: a heuristic WMS and the fed_server load no torch, the sim no WMS code, in the
processes as the launcher starts them; the fed_server's version 0, read without an agent,
is the very arrays of the agent the model file holds. (Their memory and start-up times are
the bench's: wms_tools/bench/nodes.py, `./wms bench --only ros`.)"""

from __future__ import annotations

import signal
import subprocess
import time

import numpy as np
import pytest
from graph_util import PAPER, graph_env

from fed_server.node import DEFAULT_MODEL, make_core
from fed_server.weights import load_named_arrays
from wms_scheduler.agent_weights import agent_architecture, agent_weights, model_file_weights
from wms_scheduler.trainer import load_agent
from wms_tools.launch import graph, workspace

ROOT = workspace.ROOT
MODELS = (ROOT / "docs" / "results" / "model" / "paper.npz",
          ROOT / "docs" / "results" / "model" / "paper_heavy.npz")

# Loaded into every Python process of the node's environment (PYTHONPATH): at exit it
# writes the names of the loaded modules to <MODULES_DIR>/<pid>.
SITECUSTOMIZE = """
import atexit, os, sys

def _dump():
    with open(os.path.join(os.environ["FED_WMS_MODULES_DIR"], str(os.getpid())), "w") as f:
        f.write("\\n".join(sorted(sys.modules)))

atexit.register(_dump)
"""


def _top(modules: set[str]) -> set[str]:
    return {m.split(".")[0] for m in modules}


@pytest.mark.ros
def test_the_heuristic_wms_fed_server_and_sim_processes_load_no_torch(tmp_path):
    hook = tmp_path / "hook"
    hook.mkdir()
    (hook / "sitecustomize.py").write_text(SITECUSTOMIZE)
    dumps = tmp_path / "modules"
    dumps.mkdir()
    env = graph_env()
    env["PYTHONPATH"] = f"{hook}:{env['PYTHONPATH']}"
    env["FED_WMS_MODULES_DIR"] = str(dumps)
    nodes = {  # as the launcher starts them (graph.Supervisor: NodeSpec.command())
        "wms": graph.NodeSpec("wms_scheduler", "wms_scheduler", "/warehouse_1", PAPER,
                              {"policy": "nearest"}),
        "sim": graph.NodeSpec("sim_warehouse", "sim_warehouse", "/warehouse_1", PAPER,
                              {"max_slots": 20}),
        "fed_server": graph.NodeSpec("fed_server", "fed_server", "/", None, {}),
    }
    procs = {k: subprocess.Popen(n.command(), env=env, stdout=open(tmp_path / f"{k}.log", "wb"),
                                 stderr=subprocess.STDOUT) for k, n in nodes.items()}
    try:
        assert procs["sim"].wait(60) == 0, (tmp_path / "sim.log").read_text()[-2000:]
        log = (tmp_path / "fed_server.log").read_text()
        end = time.monotonic() + 30
        while "global version 0" not in log and time.monotonic() < end:
            time.sleep(0.1)
            log = (tmp_path / "fed_server.log").read_text()
        assert "global version 0" in log, log[-2000:]
    finally:
        for p in procs.values():
            if p.poll() is None:
                p.send_signal(signal.SIGINT)
        codes = {k: p.wait(20) for k, p in procs.items()}
    assert codes == {"wms": 0, "sim": 0, "fed_server": 0}, codes
    loaded = {k: set((dumps / str(p.pid)).read_text().split()) for k, p in procs.items()}
    assert "wms_scheduler.node" in loaded["wms"] and "sim_warehouse.node" in loaded["sim"]
    for k, modules in loaded.items():
        assert not _top(modules) & {"torch", "gymnasium", "sympy"}, k
    wms_agent = {"wms_scheduler.ppo", "wms_scheduler.trainer", "wms_scheduler.networks",
                 "wms_scheduler.federated", "wms_scheduler.env"}
    assert not loaded["wms"] & wms_agent
    assert not _top(loaded["sim"]) & {"wms_scheduler", "fed_server"}
    assert "wms_scheduler.ppo" not in loaded["fed_server"]


@pytest.mark.parametrize("path", MODELS, ids=lambda p: p.stem)
def test_a_model_files_weights_read_without_the_agent_are_the_agents(path):
    architecture, arrays = model_file_weights(path)
    agent, _ = load_agent(path)
    want = agent_weights(agent)
    assert architecture == agent_architecture(agent)
    assert list(arrays) == list(want)
    for name, a in want.items():
        assert arrays[name].dtype == np.float32
        np.testing.assert_array_equal(arrays[name], a, err_msg=name)


def test_the_servers_default_version_0_is_the_committed_model():
    core = make_core({})
    agent, _ = load_agent(DEFAULT_MODEL)
    assert core.architecture == agent_architecture(agent)
    got = core.global_weights.arrays()
    for name, a in agent_weights(agent).items():
        np.testing.assert_array_equal(got[name], a, err_msg=name)


def test_the_launchers_version_0_is_the_in_process_initial_model(tmp_path):
    import torch

    from sim_warehouse.kinds import N_ACTIONS
    from wms_scheduler.federated import initial_weights
    from wms_scheduler.observation import observation_size
    from wms_scheduler.ppo import PPO, PPOConfig

    path = graph.write_version_0({"n_robots": 2, "observation": "paper", "init_seed": 5},
                                 tmp_path / "v0.npz")
    architecture, arrays = load_named_arrays(path)
    # FederatedTrainer's version 0 for learners of 2 robots, init_seed 5, on one thread
    learner_agent = PPO(observation_size("paper", 2), [N_ACTIONS] * 2,
                        PPOConfig(rollout_steps=32, seed=9))
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        want = initial_weights(learner_agent, 5)
    finally:
        torch.set_num_threads(threads)
    assert architecture == agent_architecture(learner_agent)
    assert list(arrays) == list(want)
    for name, a in want.items():
        np.testing.assert_array_equal(arrays[name], a, err_msg=name)
    core = make_core({"initial_model": str(path)})
    assert core.architecture == architecture


def test_a_model_or_arrays_file_that_is_neither_is_one_line(tmp_path):
    from sim_warehouse.config import ConfigError

    bad = tmp_path / "x.npz"
    np.savez(bad, w=np.zeros(3))
    for value in (str(bad), "", str(tmp_path / "absent.npz")):
        with pytest.raises(ConfigError, match="^initial_model: ") as e:
            make_core({"initial_model": value})
        assert "\n" not in str(e.value)
