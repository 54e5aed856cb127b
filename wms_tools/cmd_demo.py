"""./wms demo: the paper graph over ROS for a fixed simulated time, recorded, summarised.

Three sim_warehouse + three wms_scheduler nodes (fcfs_fastest) run lockstep with a
recorder; afterwards the recording is read back with mcap-ros2-support and, per
warehouse, the run's mean queue (with a batch-means 95% CI) is printed next to the
eq 7 bound, the exact heterogeneous M/M/K value and the eq 1 approximation, and next to
the same run in-process (same seed: it must match the ROS run exactly).
"""

from __future__ import annotations

import argparse
import json
import sys
from collections import defaultdict
from pathlib import Path

import numpy as np
from mcap_ros2.reader import read_ros2_messages
from rich.console import Console
from rich.table import Table

from sim_warehouse.config import ConfigError, load_preset
from sim_warehouse.theory import warehouse_analysis
from wms_scheduler.policies import HEURISTICS, make_policy
from wms_scheduler.runner import run_policy
from wms_tools import graph, workspace
from wms_tools.cmd_launch import new_run_dir
from wms_tools.stats import batch_means_ci


def parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="wms demo", description=workspace.COMMANDS["demo"],
                                formatter_class=argparse.RawDescriptionHelpFormatter,
                                epilog=__doc__)
    p.add_argument("--preset", default="paper", help="preset (default paper)")
    p.add_argument("--slots", type=int, default=2880,
                   help="slots to simulate (default 2880 = 4 simulated hours of 5 s slots)")
    p.add_argument("--policy", default="fcfs_fastest", choices=HEURISTICS)
    p.add_argument("--out", type=Path, help="run directory (default runs/<UTC time>)")
    return p


def queue_series(recording: Path) -> dict[int, dict[str, np.ndarray]]:
    """Per warehouse id, the slot-by-slot QueueState fields and report counters."""
    rows: dict[int, dict[str, list]] = defaultdict(lambda: defaultdict(list))
    for m in read_ros2_messages(str(recording)):
        msg = m.ros_msg
        if m.channel.topic.endswith("/queue"):
            r = rows[msg.warehouse_id]
            r["slot"].append(msg.slot)
            r["queue"].append(msg.queue_storage + msg.queue_retrieval)
            r["reward"].append(msg.reward)
            r["dispatched"].append(msg.dispatched_storage + msg.dispatched_retrieval)
        elif m.channel.topic.endswith("/report"):
            r = rows[msg.warehouse_id]
            r["completed"].append(len(msg.completions))
            r["rejected"].append(msg.rejected_assignments)
            r["missed"].append(msg.missed_slots)
    return {w: {k: np.asarray(v) for k, v in r.items()} for w, r in sorted(rows.items())}


def summarise(preset: str, policy: str, slots: int, recording: Path) -> list[dict]:
    configs = load_preset(preset)
    series = queue_series(recording)
    out = []
    for cfg in configs:
        s = series.get(cfg.warehouse_id, {})
        queue = s.get("queue", np.zeros(0))
        mean, half = batch_means_ci(queue) if queue.size else (float("nan"), float("nan"))
        inproc, _ = run_policy([cfg], make_policy(policy, cfg.layout, cfg.seed), slots,
                               seed=cfg.seed)
        theory = warehouse_analysis(cfg)
        out.append({
            "warehouse": cfg.name, "slots_recorded": int(queue.size),
            "mean_queue": mean, "mean_queue_ci95": half,
            "mean_queue_inprocess": float(inproc.mean_queue[0]),
            "tasks_completed": int(s.get("completed", np.zeros(0)).sum()),
            "assignments_refused": int(s["rejected"][-1]) if "rejected" in s else 0,
            "slots_missed": int(s["missed"][-1]) if "missed" in s else 0,
            "rho": theory["rho"], "eq7_bound": theory["eq7_lq"], "ctmc_exact": theory["ctmc_lq"],
            "eq1_approx": theory["eq1_lq"],
        })
    return out


def print_table(rows: list[dict], slots: int, slot_s: float, console: Console) -> None:
    t = Table(title=f"Mean tasks waiting after each decision, {slots} slots "
                    f"({slots * slot_s / 3600:.1f} simulated hours)")
    for col in ("warehouse", "rho", "ROS run (95% CI)", "in-process, same seed",
                "eq 7 bound", "exact M/M/K (CTMC)", "eq 1 approx.", "tasks done", "refused",
                "missed"):
        t.add_column(col, justify="right")

    def f(x):
        return "-" if x is None else f"{x:.3f}"

    for r in rows:
        t.add_row(r["warehouse"], f"{r['rho']:.3f}",
                  f"{r['mean_queue']:.3f} ± {r['mean_queue_ci95']:.3f}",
                  f(r["mean_queue_inprocess"]), f(r["eq7_bound"]), f(r["ctmc_exact"]),
                  f(r["eq1_approx"]), str(r["tasks_completed"]), str(r["assignments_refused"]),
                  str(r["slots_missed"]))
    console.print(t)
    console.print("The bounds are for continuous-time exponential service; the engine has real "
                  "routes (SCV ~0.17) and 5 s slots (a robot waits for the next slot).")


def main(argv: list[str]) -> int:
    args = parser().parse_args(argv)
    console = Console(stderr=False)
    try:
        configs = load_preset(args.preset)
        if args.slots < 1:
            raise ConfigError(f"--slots: {args.slots}: must be >= 1")
    except ConfigError as e:
        print(f"wms demo: {e}", file=sys.stderr)
        return 2
    out = args.out or new_run_dir()
    recording = out / "recording.mcap"
    nodes = graph.graph_from_preset(args.preset, slots=args.slots, policy=args.policy,
                                    record=recording)
    console.print(f"wms demo: {len(configs)} warehouses x (sim_warehouse + wms_scheduler) + "
                  f"recorder, policy {args.policy}, {args.slots} slots; files in {out}")
    code = graph.Supervisor(nodes, out / "logs").run()
    if code != 0:
        print(f"wms demo: the graph failed (exit {code}); logs in {out / 'logs'}",
              file=sys.stderr)
        return code
    rows = summarise(args.preset, args.policy, args.slots, recording)
    print_table(rows, args.slots, configs[0].slot_s, console)
    for r in rows:
        if r["slots_recorded"] != args.slots:
            print(f"wms demo: {r['warehouse']}: the recording holds {r['slots_recorded']} of "
                  f"{args.slots} slots", file=sys.stderr)
    (out / "summary.json").write_text(json.dumps(rows, indent=2) + "\n")
    console.print(f"recording: {recording}\nsummary:   {out / 'summary.json'}\n"
                  f"node logs: {out / 'logs'}/")
    return 0
