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
        # curves: one value per episode window for every seed's band
        for mode in ("fl", "dl"):
            band = results["curves"][mode][name]["queue"]
            assert len(band["mean"]) >= 1 and all(q >= 0 for q in band["mean"])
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
