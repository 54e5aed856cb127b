"""./wms demo: the paper graph over ROS for a fixed simulated time, recorded, summarised.

--mode fl (default): three sim_warehouse + three learning wms_scheduler nodes and the
fed_server run lockstep with a recorder: every 256 slots each WMS updates its PPO agent
and the server averages them (FedAvg, keys made for the run). Afterwards, per warehouse:
the mean queue during the ROS run (from the recording, read back with
mcap-ros2-support), then, evaluated on the same held-out seeds (./wms evaluate's code):
the federated agents, DL agents trained in-process for as many updates with the same
seed (both sampling their actions, as in training), and the heuristics fcfs_fastest and
nearest; with the eq 7 bound beside them. A
few minutes of training teach PPO little: ./wms train trains for longer.

--mode heuristic: the WMS nodes run --policy; the run's mean queue (with a batch-means
95% CI) is printed next to the eq 7 bound, the exact heterogeneous M/M/K value, the eq 1
approximation and the same run in-process (same seed: it must match the ROS run exactly).
"""

from __future__ import annotations

import argparse
import json
import sys
from collections import defaultdict
from pathlib import Path

import numpy as np
import torch
from mcap_ros2.reader import read_ros2_messages
from rich.console import Console
from rich.table import Table

from sim_warehouse.config import ConfigError, load_preset
from sim_warehouse.stats import batch_means_ci
from sim_warehouse.theory import warehouse_analysis
from wms_scheduler.evaluation import evaluate, resolve_policies
from wms_scheduler.policies import HEURISTICS, make_policy
from wms_scheduler.ppo import PPOConfig
from wms_scheduler.runner import run_policy
from wms_scheduler.trainer import WarehouseLearner
from wms_tools.cli import COMMANDS
from wms_tools.cli.common import new_run_dir, run_command
from wms_tools.launch import graph
from wms_tools.launch.keys import create as create_keys


def parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="wms demo", description=COMMANDS["demo"],
                                formatter_class=argparse.RawDescriptionHelpFormatter,
                                epilog=__doc__)
    p.add_argument("--preset", default="paper", help="preset (default paper)")
    p.add_argument("--slots", type=int, default=2880,
                   help="slots to simulate (default 2880 = 4 simulated hours of 5 s slots)")
    p.add_argument("--mode", choices=["fl", "heuristic"], default="fl",
                   help="fl: federated PPO learning over ROS (default); heuristic: --policy")
    p.add_argument("--policy", default="fcfs_fastest", choices=HEURISTICS,
                   help="--mode heuristic: the WMS policy")
    p.add_argument("--episodes", type=int, default=20,
                   help="--mode fl: evaluation episodes per policy and warehouse")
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


def _run_graph(nodes, out: Path) -> int:
    """Run the graph to its end; its exit code, with where the logs are when it failed."""
    code = graph.Supervisor(nodes, out / "logs").run()
    if code != 0:
        print(f"wms demo: the graph failed (exit {code}); logs in {out / 'logs'}",
              file=sys.stderr)
    return code


def _run(args: argparse.Namespace) -> int:
    console = Console(stderr=False)
    configs = load_preset(args.preset)
    if args.slots < 1:
        raise ConfigError(f"--slots: {args.slots}: must be >= 1")
    out = args.out or new_run_dir()
    if args.mode == "fl":
        return federated_demo(args, configs, out, console)
    recording = out / "recording.mcap"
    nodes = graph.graph_from_preset(args.preset, slots=args.slots, policy=args.policy,
                                    record=recording)
    console.print(f"wms demo: {len(configs)} warehouses x (sim_warehouse + wms_scheduler) + "
                  f"recorder, policy {args.policy}, {args.slots} slots; files in {out}")
    code = _run_graph(nodes, out)
    if code != 0:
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


def main(argv: list[str]) -> int:
    return run_command("wms demo", parser(), _run, argv)


ROLLOUT = 256


def federated_demo(args, configs, out: Path, console: Console) -> int:
    recording = out / "recording.mcap"
    keys = out / "keys"
    create_keys(keys, ["fed_server", *(c.name for c in configs)], force=False)
    learn = graph.LearnOptions(out, seed=0, rollout_steps=ROLLOUT, keys_dir=keys)
    nodes = graph.graph_from_preset(args.preset, slots=args.slots, record=recording,
                                    mode="fl", learn=learn)
    updates = args.slots // ROLLOUT
    console.print(f"wms demo: {len(configs)} warehouses x (sim_warehouse + learning "
                  f"wms_scheduler) + fed_server + recorder, {args.slots} slots = {updates} "
                  f"PPO updates and FedAvg rounds per warehouse; files in {out}")
    code = _run_graph(nodes, out)
    if code != 0:
        return code
    series = queue_series(recording)
    rounds = sum(1 for m in read_ros2_messages(str(recording), topics=["/fed/global_weights"]))
    console.print(f"FL over ROS: {rounds - 1} global models after the initial one; "
                  f"training DL in-process for {updates} updates, then evaluating...")
    torch.set_num_threads(1)
    for cfg in configs:   # DL: the same seed and updates, no averaging
        learner = WarehouseLearner.create(cfg, 1, 0, PPOConfig(rollout_steps=ROLLOUT))
        for _ in range(updates):
            learner.rollout_and_update()
        learner.save(out / "dl" / cfg.name / "checkpoint.pt")
    policies = {"FL (ROS)": str(out), "DL": str(out / "dl"), "fcfs_fastest": "fcfs_fastest",
                "nearest": "nearest"}
    results = {}
    for policy_name, spec in policies.items():
        # the agents sample, as they did in training: each robot's most probable action
        # alone makes a young per-robot policy idle its robots all at once
        pols, _ = resolve_policies(spec, configs, sample=True)
        results[policy_name] = evaluate(configs, pols, episodes=args.episodes)
    rows = []
    for i, cfg in enumerate(configs):
        queue = series.get(cfg.warehouse_id, {}).get("queue", np.zeros(0))
        row = {"warehouse": cfg.name, "slots_recorded": int(queue.size),
               "training_mean_queue": float(queue.mean()) if queue.size else None,
               "eq7_bound": warehouse_analysis(cfg)["eq7_lq"]}
        for policy_name, evals in results.items():
            e = evals[i].estimates["mean_queue"]
            row[policy_name] = {"mean_queue": e.mean, "ci95": e.half_width}
        rows.append(row)
    t = Table(title=f"Mean tasks waiting after each decision, {args.episodes} evaluation "
                    f"episodes of {configs[0].episode_slots} slots (95% CI)")
    for col in ("warehouse", "FL run", *policies, "eq 7"):
        t.add_column(col, justify="right")
    for r in rows:
        t.add_row(r["warehouse"], "-" if r["training_mean_queue"] is None
                  else f"{r['training_mean_queue']:.3f}",
                  *(f"{r[k]['mean_queue']:.3f} ± {r[k]['ci95']:.3f}" for k in policies),
                  f"{r['eq7_bound']:.3f}")
    console.print(t)
    console.print(f"FL and DL after {updates} updates of {ROLLOUT} slots each: a short run. "
                  "Longer training: ./wms train --mode fl|dl, then ./wms evaluate.")
    (out / "summary.json").write_text(json.dumps({"mode": "fl", "slots": args.slots,
                                                  "updates": updates, "rounds": rounds - 1,
                                                  "warehouses": rows}, indent=2) + "\n")
    console.print(f"recording: {recording}\nsummary:   {out / 'summary.json'}\n"
                  f"node logs: {out / 'logs'}/")
    for r in rows:
        if r["slots_recorded"] != args.slots:
            print(f"wms demo: {r['warehouse']}: the recording holds {r['slots_recorded']} of "
                  f"{args.slots} slots", file=sys.stderr)
    return 0
