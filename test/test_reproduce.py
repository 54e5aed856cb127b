"""./wms reproduce --quick: every figure and result file, RESULTS.md = results.json,
finite and plausible numbers."""

from __future__ import annotations

import json
import math
import subprocess

import pytest

from wms_tools.experiments import report
from wms_tools.launch import workspace

# one ./wms reproduce --quick (minutes) feeds every test
pytestmark = pytest.mark.slow

FIGURES = ("fig4_reward.png", "fig5_queue.png", "fig6_bounds.png", "fig7_fl_grid.png",
           "fig8_dl_grid.png")


@pytest.fixture(scope="module")
def quick(tmp_path_factory):
    out = tmp_path_factory.mktemp("reproduce")
    run = subprocess.run([str(workspace.ROOT / "wms"), "reproduce", "--quick", "--out",
                          str(out)], capture_output=True, text=True, timeout=600)
    assert run.returncode == 0, run.stderr[-3000:]
    return out, json.loads((out / "results.json").read_text())


def test_every_figure_and_both_result_files_exist(quick):
    out, results = quick
    for name in FIGURES:
        assert (out / name).stat().st_size > 20_000, name
        assert name in results["figures"] and results["figures"][name].startswith("Fig")
    assert (out / "RESULTS.md").read_text() == report.markdown(results)


def test_the_numbers_are_finite_and_plausible(quick):
    _, results = quick
    names = results["warehouses"]
    assert names == ["warehouse_1", "warehouse_2", "warehouse_3"]
    ev = results["evaluation"]
    for name in names:
        for policy in ("fl", "dl", "fcfs_fastest", "nearest"):
            assert math.isfinite(ev[policy][name]["mean"]) and ev[policy][name]["mean"] >= 0
        assert len(ev["fl"][name]["seeds"]) == results["plan"]["seeds"]
        for policy in ("fl", "fl_greedy", "dl", "dl_greedy", "fcfs_fastest", "nearest",
                       "rollout"):
            e = ev[policy][name]
            # the time average counts the tasks that arrive during a slot too
            assert e["time_avg_queue"]["mean"] >= e["mean"] - 1e-9
            assert e["mean_wait_s"]["mean"] >= 0
        # curves: every episode of the run, smoothed, with the episode each point ends at
        for mode in ("fl", "dl"):
            band = results["curves"][mode][name]["queue"]
            assert len(band["mean"]) == len(band["episode"]) >= 1
            assert all(q >= 0 for q in band["mean"])
            assert band["episode"][-1] <= results["training"]["main_episodes"]
        assert results["training"]["main_episodes"] >= results["plan"]["episodes"]
        # the paper's claims, paired over the seeds
        p = results["paired"][name]
        assert len(p["queue"]["fl"]) == len(p["queue"]["dl"]) == results["plan"]["seeds"]
        seeds = results["plan"]["seeds"]
        d = (sum(p["queue"]["fl"]) - sum(p["queue"]["dl"])) / seeds
        assert p["queue"]["fl_minus_dl"]["mean"] == pytest.approx(d)
        q = results["quality"][name]
        assert q["best_heuristic"] in ("fcfs_fastest", "nearest")
        best = q["best_heuristic_mean"]
        assert q["fl"]["minus_best"]["mean"] == pytest.approx(ev["fl"][name]["mean"] - best)
        grid = results["grid"]
        for mode in ("fl", "dl"):
            z = grid[mode][name]
            assert len(z) == len(z[0]) == 6
            # the lightest load waits less than the heaviest (rho > 1 there)
            assert z[0][0] < z[5][5] and grid["rho"][name][5][5] > 1
            assert z[0][0] < 0.5
    # every FL setting of the ablation was trained and evaluated
    assert {(r["omega"], r["m_bar"]) for r in results["ablation"]} >= {(1, 3), (1, 1)}
    mixed = results["per_robot"]["mixed_fleets"]
    assert sorted(mixed["fleets"].values()) == [6, 10, 14]
    for name in mixed["fleets"]:
        for policy in ("fl", "dl", "fcfs_fastest", "nearest"):
            assert math.isfinite(mixed["evaluation"][policy][name]["mean"])
    assert set(results["per_robot"]["paper_fl"]["fl"]) == set(names)
    o = results["optimum"]
    assert 0 < o["optimal"] <= min(q for q in o["heuristics"].values() if q is not None)
    assert math.isfinite(o["ppo"]["mean"]) and o["ppo"]["mean"] > 0
    assert len(results["verdict"]) == len(names) + 2 + len(mixed["fleets"])


def test_the_federated_model_is_exported_for_the_demo(quick):
    from sim_warehouse.config import load_preset
    from wms_scheduler.trainer import load_agent_for

    out, results = quick
    path = out / "model" / results["model"]["file"]
    assert path.name == "paper.npz" and results["model"]["mode"] == "fl"
    for cfg in load_preset("paper"):
        agent, observation = load_agent_for(path, cfg)   # fits every warehouse of the preset
        assert observation == "paper" and agent.config.network == "mlp"


def test_report_only_rewrites_the_outputs_from_results_json(quick, tmp_path):
    import shutil

    from wms_tools.cli import reproduce as cmd

    out, results = quick
    copy = tmp_path / "copy"
    shutil.copytree(out, copy, ignore=shutil.ignore_patterns("models", "model"))
    (copy / "RESULTS.md").unlink()
    assert cmd.main(["--report-only", "--out", str(copy)]) == 0
    again = json.loads((copy / "results.json").read_text())
    assert again["quality"] == results["quality"] and again["report_commit"]
    assert "--report-only" in (copy / "RESULTS.md").read_text()
    assert cmd.main(["--report-only"]) == 2                    # needs --out
    assert cmd.main(["--report-only", "--out", str(tmp_path / "none")]) == 2
