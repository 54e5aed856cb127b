"""./wms bench: the JSON it prints, and the correctness of its peer models (no timings asserted)."""

from __future__ import annotations

import json
import math
import subprocess

import numpy as np
import pytest

from sim_warehouse import layout as travel
from sim_warehouse.config import load_preset
from wms_scheduler.queues import RETRIEVAL, STORAGE
from wms_tools import workspace

ROOT = workspace.ROOT
SIMULATORS = ("engine", "simpy", "ciw")
MODELS = ("route", "exponential")


@pytest.fixture(scope="module")
def quick(tmp_path_factory) -> dict:
    out = tmp_path_factory.mktemp("bench") / "bench.json"
    run = subprocess.run([str(ROOT / "wms"), "bench", "--quick", "--out", str(out)], cwd=ROOT,
                         capture_output=True, text=True, timeout=300)
    assert run.returncode == 0, run.stderr[-3000:]
    printed = json.loads(run.stdout)
    assert json.loads(out.read_text()) == printed
    return printed


def _positive(x, what: str) -> None:
    assert isinstance(x, (int, float)) and not isinstance(x, bool), (what, x)
    assert math.isfinite(x) and x > 0, (what, x)


def test_machine_facts(quick):
    assert quick["quick"] is True and quick["sections"] == ["engine", "ros", "peers"]
    m = quick["machine"]
    _positive(m["cpu_count"], "cpu_count")
    assert m["python"].count(".") == 2 and m["numpy"]
    assert m["packages"]["ciw"] == "3.2.7" and m["packages"]["simpy"] == "4.1.2"


def test_engine_section(quick):
    e = quick["engine"]
    assert e["params"]["policy"] == "fcfs_fastest" and e["params"]["preset"] == "paper"
    runs = {r["n"]: r for r in e["runs"]}
    assert set(runs) == {1, 1024}
    for n, r in runs.items():
        for key in ("slots", "wall_s", "slots_per_s", "env_slots_per_s", "us_per_slot",
                    "peak_traced_bytes"):
            _positive(r[key], f"engine N={n} {key}")
        assert r["env_slots_per_s"] == pytest.approx(n * r["slots_per_s"])
        assert r["maxrss_delta_bytes"] >= 0 and "tracemalloc" in r["peak_traced_method"]


def test_ros_section(quick):
    r = quick["ros"]
    assert r["params"]["nodes"] == ["sim_warehouse", "wms_scheduler"]
    assert r["params"]["recorder"] is False and r["params"]["lockstep"] is True
    assert r["slots"] == r["params"]["slots"]
    for key in ("run_s", "slots_per_s", "us_per_slot", "total_wall_s"):
        _positive(r[key], f"ros {key}")
    assert r["total_wall_s"] > r["run_s"]
    assert r["missed"] == 0 and r["refused"] == 0


@pytest.mark.parametrize("model", MODELS)
def test_peers_section(quick, model):
    p = quick["peers"][model]
    params = p["params"]
    assert params["model"] == model and params["warehouse"] == "warehouse_1"
    assert params["engine_slot_s"] <= 0.5 and params["replications"] >= 2
    sims = p["simulators"]
    assert set(sims) == set(SIMULATORS)
    for name, s in sims.items():
        for key in ("wall_s", "tasks", "tasks_per_s", "lq", "lq_ci95_half", "mean_wait_s",
                    "little_lq"):
            _positive(s[key], f"{model} {name} {key}")
        lo, hi = s["lq_ci95"]
        assert lo < s["lq"] < hi
        # the same number of tasks, up to Poisson noise (sd ~ sqrt(expected) ~ 140)
        assert abs(s["tasks"] - params["expected_tasks"]) < 6 * math.sqrt(params["expected_tasks"])
    for name in ("simpy", "ciw"):
        _positive(sims[name]["time_ratio_vs_engine"], f"{name} ratio")
    _positive(sims["engine"]["post_decision_queue"], "post_decision_queue")
    _positive(sims["engine"]["serial_estimate_s"], "serial_estimate_s")
    assert set(p["agree"]) == {"engine~simpy", "engine~ciw", "simpy~ciw"}


@pytest.mark.parametrize("model", MODELS)
def test_the_three_simulators_agree(quick, model):
    """The same model in three simulators: their mean queues agree within their 95% CIs.

    Both comparisons model the same system in all three (Ciw and SimPy keep robot
    positions, so the route model is exact in each); the engine differs only by its
    0.5 s slot. A disagreement means a peer or the engine models something else.
    """
    p = quick["peers"][model]
    assert p["agree"] == {"engine~simpy": True, "engine~ciw": True, "simpy~ciw": True}, \
        {k: (v["lq"], v["lq_ci95_half"]) for k, v in p["simulators"].items()}
    assert p["all_agree"] is True
    if model == "exponential":
        # from empty, over short horizons: below the steady state, not far below
        ctmc = p["ctmc_steady_state_lq"]
        _positive(ctmc, "ctmc")
        for s in p["simulators"].values():
            assert s["lq_ci95"][0] < ctmc


def test_peer_route_table_is_layout_route_m():
    """The peers' service time of a task is layout.route_m over the robot's speed, and the
    robot ends where route_m says."""
    from wms_tools.bench_peers import _Model

    cfg = load_preset("paper_heavy")[0]
    m = _Model(cfg, "route")
    lay = cfg.layout
    rng = np.random.default_rng(1)
    for _ in range(300):
        kind = int(rng.choice([STORAGE, RETRIEVAL]))
        at_station = rng.random() < 0.3
        pi, pj = (0, 0) if at_station else (int(rng.integers(1, lay.P + 1)),
                                              int(rng.integers(1, lay.Q + 1)))
        ii, ij = int(rng.integers(1, lay.P + 1)), int(rng.integers(1, lay.Q + 1))
        pos = 0 if at_station else 1 + (pi - 1) * lay.Q + (pj - 1)
        item = 1 + (ii - 1) * lay.Q + (ij - 1)
        want, end_i, end_j = travel.route_m(lay, kind, pi, pj, ii, ij)
        robot = int(rng.integers(cfg.n_robots))
        got, end = m.service(_Draw((item - 0.5) / m.n_blocks), robot, pos, kind)
        assert got == pytest.approx(float(want) / cfg.speeds_mps[robot] + cfg.pick_place_s[robot])
        assert end == (0 if int(end_i) == 0 else 1 + (int(end_i) - 1) * lay.Q + int(end_j) - 1)


class _Draw:
    """A stand-in random source whose random() is fixed (the item's place)."""

    def __init__(self, u: float):
        self.u = u

    def random(self) -> float:
        return self.u


def test_bad_usage_exits_2():
    run = subprocess.run([str(ROOT / "wms"), "bench", "--replications", "1"], cwd=ROOT,
                         capture_output=True, text=True, timeout=60)
    assert run.returncode == 2 and "--replications" in run.stderr
