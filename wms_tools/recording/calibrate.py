"""A digital twin from a recording (`./wms calibrate BAG -o preset.yaml`).

From a bag alone, for each warehouse: the arrival rate of each kind (Poisson: the count
over the recorded time, with its exact 95% interval) and per simulated hour, with a test
of whether the hours share one rate (the simulator draws a constant rate); the fleet in
fleet order; and each robot type's speed and pick-and-place time, fitted by least squares
to service time = route / speed + pick-and-place over the type's completed tasks, where
each route is the one the engine computes from where the robot stood and the task's
block (so the fit needs the preset's layout: a recording holds no geometry). The twin is
the preset with those values; `validate` runs it with the recorded policy and sets its
time-average queue and wait beside the recording's.
"""

from __future__ import annotations

import os
from typing import Any

import numpy as np
from scipy import stats

from sim_warehouse import layout as travel
from sim_warehouse.config import ROBOT_TYPES, RobotType, WarehouseConfig
from sim_warehouse.stats import mean_ci
from wms_tools.recording.recorded_run import RecordedRun, recorded_runs

CONFIDENCE = 0.95


def poisson_rate_ci(count: int, exposure: float) -> tuple[float, float, float]:
    """Rate and its exact (Garwood) 95% interval for `count` events in `exposure`."""
    a = 1 - CONFIDENCE
    lo = stats.chi2.ppf(a / 2, 2 * count) / 2 if count else 0.0
    hi = stats.chi2.ppf(1 - a / 2, 2 * count + 2) / 2
    return count / exposure, lo / exposure, hi / exposure


def fit_service(run: RecordedRun, cfg: WarehouseConfig) -> dict[str, dict[str, Any]]:
    """Per robot type: speed [m/s] and pick-and-place [s] fitted to its completed tasks."""
    s = run.services
    kind = s["kind"].astype(np.int64)
    route, _i, _j = travel.route_m(cfg.layout, kind, s["start_row"], s["start_col"],
                                   s["item_row"], s["item_col"])
    robot = s["robot"].astype(np.int64)
    out = {}
    for type_id in sorted(set(run.robot_types.tolist())):
        on = run.robot_types[robot] == type_id
        name = ROBOT_TYPES[type_id]
        if on.sum() < 3 or np.ptp(route[on]) == 0:
            out[name] = {"tasks": int(on.sum()), "speed_mps": None, "pick_place_s": None}
            continue
        x, y = route[on], s["service_s"][on]
        fit = stats.linregress(x, y)
        resid = y - (fit.intercept + fit.slope * x)
        # to 6 significant digits: the fit is exact to about 1e-6 s for the route model
        out[name] = {"tasks": int(on.sum()), "speed_mps": float(f"{1.0 / fit.slope:.6g}"),
                     "pick_place_s": float(f"{max(0.0, fit.intercept):.6g}") if
                     fit.intercept > 1e-4 else 0.0,
                     "max_residual_s": float(np.abs(resid).max())}
    return out


def hourly_rates(run: RecordedRun) -> dict[str, Any]:
    """Arrivals per minute of each kind per simulated hour, and the p-value of a chi-square
    test that every whole hour has the same rate (small: the rate changes over the day)."""
    tr = run.trace
    at_s = tr.slot * run.slot_s + tr.offset_s
    hours = int(run.summary.slots * run.slot_s // 3600)
    out: dict[str, Any] = {"hours": hours}
    for kind, name in ((1, "storage"), (2, "retrieval")):
        counts = np.bincount((at_s[tr.kind == kind] // 3600).astype(np.int64),
                             minlength=hours)[:hours]
        out[name] = (counts / 60.0).tolist()
        out[f"{name}_same_rate_p"] = (float(stats.chisquare(counts).pvalue)
                                      if hours >= 2 and counts.sum() else None)
    return out


def calibrate(path: str | os.PathLike, base: list[WarehouseConfig]) -> list[dict[str, Any]]:
    """Per recorded warehouse: the estimates and the calibrated config (base's layout,
    slot, episode and seed; the recording's fleet, rates, speeds and pick-and-place)."""
    by_id = {c.warehouse_id: c for c in base}
    out = []
    for ns, run in recorded_runs(path).items():
        cfg = by_id.get(run.warehouse_id)
        if cfg is None:
            raise ValueError(f"{ns}: warehouse {run.warehouse_id} is not in the base preset "
                             f"(warehouses {sorted(by_id)})")
        minutes = run.summary.slots * run.slot_s / 60
        rates = {}
        for kind, name in ((1, "storage"), (2, "retrieval")):
            rate, lo, hi = poisson_rate_ci(int((run.trace.kind == kind).sum()), minutes)
            rates[name] = {"per_min": float(rate), "ci95": [float(lo), float(hi)]}
        service = fit_service(run, cfg)
        fleet = tuple(ROBOT_TYPES[t] for t in run.robot_types)
        speeds = {n: v["speed_mps"] for n, v in service.items() if v["speed_mps"]}
        top = max(speeds.values(), default=cfg.max_speed_mps)
        types = dict(cfg.robot_types)
        for name, v in service.items():
            if v["speed_mps"]:
                types[name] = RobotType(name, v["speed_mps"] / top, v["pick_place_s"])
        twin = cfg.replace(fleet=fleet, robot_types=types, max_speed_mps=top,
                           rate_storage_per_min=rates["storage"]["per_min"],
                           rate_retrieval_per_min=rates["retrieval"]["per_min"],
                           slot_s=run.slot_s)
        out.append({"warehouse": cfg.name, "namespace": ns, "slots": run.summary.slots,
                    "rates": rates, "hourly": hourly_rates(run), "fleet": list(fleet),
                    "service": service, "config": twin, "run": run})
    return out


def validate(entry: dict[str, Any], policy, replications: int = 30,
             seed: int = 10_000) -> dict[str, Any]:
    """The twin run `replications` times for the recorded length with `policy`: its mean
    time-average queue and wait with 95% CIs, the recording's beside them, and whether
    each recorded value lies within the twin's 95% range of single runs."""
    from wms_scheduler.runner import run_policy

    run, twin = entry["run"], entry["config"]
    summary, _ = run_policy([twin] * replications, policy, run.summary.slots, seed)
    out = {}
    for key in ("time_avg_queue", "mean_wait_s"):
        values = getattr(summary, key)
        mean, half = mean_ci(values)
        lo, hi = np.percentile(values, [2.5, 97.5])
        recorded = float(getattr(run.summary, key)[0])
        out[key] = {"recorded": recorded, "twin_mean": mean, "twin_ci95_half": half,
                    "twin_range95": [float(lo), float(hi)],
                    "recorded_within_range": bool(lo <= recorded <= hi)}
    out["replications"] = replications
    return out


def preset_document(entries: list[dict[str, Any]], source: str) -> str:
    """The calibrated preset as a ROS 2 parameter file (one section per warehouse, as
    config/*.yaml), with where each value came from in comments."""
    import yaml

    lines = [f"# Calibrated by ./wms calibrate from {source}: arrival rates (Poisson, over",
             "# the recorded time), fleet, and each robot type's speed and pick-and-place",
             "# time fitted to its completed tasks; layout, slot and episode from the base.",
             "# A ROS 2 parameter file: load_preset() and --params-file both read it."]
    doc = {}
    for e in entries:
        params = e["config"].to_params()
        nested: dict = {}
        for key, value in params.items():
            node = nested
            *path, leaf = key.split(".")
            for part in path:
                node = node.setdefault(part, {})
            node[leaf] = value.item() if hasattr(value, "item") else value
        doc[f"/{e['warehouse']}/**"] = {"ros__parameters": nested}
    return "\n".join(lines) + "\n" + yaml.safe_dump(doc, sort_keys=False)
