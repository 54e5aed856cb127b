"""./wms bench: speed and memory, side by side with peers, JSON out (DESIGN section 5).

Sections (``--only`` picks some; all by default):

engine  The in-process runner (``wms_scheduler.runner.run_policy``: engine step, view,
        action mask, fcfs_fastest, reward, statistics) on config/paper.yaml warehouse 1,
        from empty warehouses, at N = 1 and N = 1024 warehouses in one batch: slots/s
        (batch steps per second) and env-slots/s (N x slots/s). Memory: the tracemalloc
        peak (bytes allocated by Python and numpy, which reports its buffers to
        tracemalloc) of a separate, untimed run, since tracing slows the run down;
        beside it the change of the process's peak RSS (getrusage ru_maxrss), which only
        moves when the run goes above the process's earlier high-water mark.
ros     Lockstep over ROS: one sim_warehouse and one wms_scheduler (paper warehouse 1, no
        recorder) started as processes by the launcher's Supervisor on the bench's own
        ROS_DOMAIN_ID, for a fixed number of slots. slots/s is measured between the
        timestamps of the sim's log lines "starting at slot 0" (logged once the WMS is
        subscribed) and "done after N slots", so process start-up, discovery and
        shutdown are not in it; the total wall time of the graph is given beside it.
        Memory and start-up of every node kind ("node_kinds", "nodes"): peak RSS
        (VmHWM sampled every 0.1 s) and the time to each node's first log line, of the
        sim and the heuristic WMS in that run, of a learning WMS and the fed_server in a
        short --mode fl run of warehouse 1, beside the limits (heuristic WMS 100 MB and
        1 s, fed_server 150 MB, learning WMS 400 MB). See wms_tools/bench/nodes.py.
peers   One warehouse (config/paper_heavy.yaml warehouse 1, rho ~ 0.875) as an M/G/K
        queue simulated by our engine, SimPy and Ciw, for the same number of tasks; see
        wms_tools/bench/peers.py for how each models it and how the queue is measured.
        Two comparisons: service from position-dependent routes ("route", the engine's
        model) and exponential service ("exponential", with the exact CTMC value).
ppo     PPO training on config/paper.yaml warehouse 1: our PPO (on the batched engine, and
        on the Gymnasium env) beside stable-baselines3's PPO and sb3-contrib's MaskablePPO
        on the same Gymnasium env, same network and hyperparameters, each trainer in its
        own process: env-steps/s, the time split (env / rest of rollout / updates), peak
        RSS, and the trained policies' mean queue on the same evaluation seeds; the
        verdict on the 3x target against MaskablePPO; "ours_fast" is the "fast" profile's
        update on the same rollouts (does it learn as Table I's?). Its "throughput" part:
        env-steps/s at N = 8 and 1024 copies for the Table I and the per-robot network,
        split into engine / observation / forward and sampling / update, beside
        MaskablePPO at the same N, the update's GFLOP/s against the machine's matmul
        GFLOP/s, and the targets (30,000 env-steps/s, engine 1M slots/s, RSS < 1.5 GB).
        See wms_tools/bench/ppo.py and wms_tools/bench/throughput.py.
fed     Federated rounds over ROS: the real fed_server process (signed) and emulated WMSs
        in the bench process, for the paper's 3 warehouses (M-bar 3) and for 30 (M-bar
        10): round latency from the last update sent to every client holding the checked
        global (median, p90), bytes per round (serialized updates and global), the
        server's CPU and wall time per round. See wms_tools/bench/fed.py.

Timings depend on the machine and its load: the JSON carries the machine's facts and
every measurement's parameters, and nothing here asserts a time.
"""

from __future__ import annotations

import argparse
import importlib.metadata
import json
import math
import os
import platform
import re
import resource
import shutil
import subprocess
import sys
import tempfile
import time
import tracemalloc
from dataclasses import dataclass
from datetime import UTC, datetime
from pathlib import Path

from wms_tools.cli import COMMANDS
from wms_tools.launch import workspace

SECTIONS = ("engine", "ros", "peers", "ppo", "fed")
REQUIREMENTS = workspace.ROOT / "requirements-bench.txt"

@dataclass(frozen=True)
class Sizes:
    """How large each section's runs are: FULL by default, QUICK with --quick."""

    engine_slots: dict[int, int]   # warehouses in the batch (N) -> timed slots
    engine_memory_slots: int       # slots of the untimed tracemalloc run
    ros_slots: int
    peer_tasks: int                # tasks per simulator and model
    peer_replications: int
    n1_slots: int                  # peers: engine slots at N = 1, for serial_estimate_s
    # ppo: env steps = updates x 256 x envs (40960 full, 1024 quick)
    ppo_envs: int
    ppo_updates: int
    ppo_eval_warehouses: int
    ppo_eval_slots: int
    fed_rounds: int                # measured rounds per network


FULL = Sizes(engine_slots={1: 20000, 1024: 1000}, engine_memory_slots=200, ros_slots=5000,
             peer_tasks=200_000, peer_replications=128, n1_slots=3000, ppo_envs=8,
             ppo_updates=20, ppo_eval_warehouses=32, ppo_eval_slots=720, fed_rounds=10)
QUICK = Sizes(engine_slots={1: 1000, 1024: 100}, engine_memory_slots=50, ros_slots=500,
              peer_tasks=20_000, peer_replications=128, n1_slots=300, ppo_envs=4,
              ppo_updates=1, ppo_eval_warehouses=8, ppo_eval_slots=360, fed_rounds=3)


def sizes(quick: bool) -> Sizes:
    return QUICK if quick else FULL


# Requirements ------------------------------------------------------------------------
def _pins(path: Path = REQUIREMENTS) -> dict[str, str]:
    pins = {}
    for line in path.read_text().splitlines():
        line = line.split("#", 1)[0].strip()
        if "==" in line:
            name, version = (s.strip() for s in line.split("==", 1))
            pins[name] = version
    return pins


def _unmet(pins: dict[str, str]) -> list[str]:
    out = []
    for name, version in pins.items():
        try:
            have = importlib.metadata.version(name)
        except importlib.metadata.PackageNotFoundError:
            have = None
        if have != version:
            out.append(f"{name}=={version}" + (f" (have {have})" if have else ""))
    return out


def ensure_requirements() -> None:
    """The set-up group "bench" (requirements-bench.txt, stamped like the rest of the
    set-up; wms_tools/launch/workspace.py), then a check that every pin is met."""
    try:
        # -c requirements.txt inside: the project's pins (torch 2.13.0, a local CPU build)
        # constrain the resolver, so a peer can never pull in another torch or numpy
        if workspace.ensure_setup(groups=("bench",)):
            importlib.invalidate_caches()  # installed into this running venv just now
    except workspace.SetupError as e:
        raise RuntimeError(str(e)) from e
    # The stamp says what was installed; this says it is still there (a manual uninstall).
    unmet = _unmet(_pins())
    if unmet:
        raise RuntimeError(f"requirements-bench.txt: unmet: {', '.join(unmet)} (stamped as "
                           "installed: delete .venv/.wms-stamp-bench and run ./wms bench again)")


# Machine -----------------------------------------------------------------------------
def machine() -> dict:
    import numpy as np

    cpu_model = None
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu_model = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    versions = {}
    for name in ("numpy", "scipy", "simpy", "ciw", "ros-jazzy-rclpy", "torch", "gymnasium",
                 "stable-baselines3", "sb3-contrib"):
        try:
            versions[name] = importlib.metadata.version(name)
        except importlib.metadata.PackageNotFoundError:
            versions[name] = None
    try:
        commit = subprocess.run(["git", "rev-parse", "HEAD"], cwd=workspace.ROOT, text=True,
                                capture_output=True, timeout=10).stdout.strip() or None
    except (OSError, subprocess.SubprocessError):
        commit = None
    return {
        "time_utc": datetime.now(UTC).isoformat(timespec="seconds"),
        "hostname": platform.node(),
        "platform": platform.platform(),
        "cpu_count": os.cpu_count(),
        "cpu_affinity": len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else None,
        "cpu_model": cpu_model,
        "memory_total_bytes": _mem_total(),
        "load_average_1m": os.getloadavg()[0] if hasattr(os, "getloadavg") else None,
        "python": platform.python_version(),
        "python_implementation": platform.python_implementation(),
        "numpy": np.__version__,
        "packages": versions,
        "git_commit": commit,
    }


def _mem_total() -> int | None:
    try:
        for line in Path("/proc/meminfo").read_text().splitlines():
            if line.startswith("MemTotal:"):
                return int(line.split()[1]) * 1024
    except (OSError, ValueError):
        pass
    return None


# Engine ------------------------------------------------------------------------------
def _maxrss_bytes() -> int:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024  # KiB on Linux


def runner_speed_and_memory(quick: bool, seed: int) -> dict:
    """The engine section: slots/s of the in-process runner at N = 1 and 1024, its memory."""
    from sim_warehouse.config import load_preset
    from wms_scheduler.policies import fcfs_fastest
    from wms_scheduler.runner import run_policy

    cfg = load_preset("paper")[0]
    size = sizes(quick)
    out = {"params": {"preset": "paper", "warehouse": cfg.name, "policy": "fcfs_fastest",
                      "slot_s": cfg.slot_s, "seed": seed,
                      "what": "wms_scheduler.runner.run_policy from empty warehouses: engine "
                              "step + view + action mask + policy + reward + statistics"},
           "runs": []}
    for n, slots in size.engine_slots.items():
        configs = [cfg] * n
        run_policy(configs, fcfs_fastest, 5, seed=seed)  # imports, caches
        rss0 = _maxrss_bytes()
        start = time.perf_counter()
        summary, _ = run_policy(configs, fcfs_fastest, slots, seed=seed)
        wall = time.perf_counter() - start
        rss1 = _maxrss_bytes()
        mem_slots = min(slots, size.engine_memory_slots)
        tracemalloc.start()
        run_policy(configs, fcfs_fastest, mem_slots, seed=seed)
        _, peak = tracemalloc.get_traced_memory()
        tracemalloc.stop()
        out["runs"].append({
            "n": n, "slots": slots, "wall_s": wall,
            "slots_per_s": slots / wall,
            "env_slots_per_s": n * slots / wall,
            "us_per_slot": wall / slots * 1e6,
            "mean_queue": float(summary.mean_queue.mean()),
            "peak_traced_bytes": peak,
            "peak_traced_method": f"tracemalloc peak of a separate untimed run of {mem_slots} "
                                  "slots (Python objects and numpy buffers)",
            "maxrss_delta_bytes": rss1 - rss0,
            "maxrss_method": "getrusage(RUSAGE_SELF).ru_maxrss after minus before the timed "
                             "run (0 when the run stays below the process's earlier peak)",
        })
    return out


# ROS ---------------------------------------------------------------------------------
_LOG_LINE = re.compile(r"^\[(?P<level>\w+)\] \[(?P<t>\d+(?:\.\d+)?)\] \[[^\]]*\]: (?P<msg>.*)$")


def parse_sim_log(text: str) -> dict:
    """Timestamps of 'starting at slot 0' and 'done after N slots' in a sim_warehouse log."""
    start = done = None
    info = {}
    for line in text.splitlines():
        m = _LOG_LINE.match(line.strip())
        if not m:
            continue
        msg = m.group("msg")
        if "starting at slot 0" in msg:
            start = float(m.group("t"))
        d = re.search(r"done after (\d+) slots; (\d+) assignments refused, (\d+) slots missed",
                      msg)
        if d:
            done = float(m.group("t"))
            info = {"slots_done": int(d.group(1)), "refused": int(d.group(2)),
                    "missed": int(d.group(3))}
    if start is None or done is None:
        raise RuntimeError("sim_warehouse log has no 'starting at slot 0' / 'done after' line")
    return {"start_t": start, "done_t": done, **info}


def default_domain_id() -> int:
    """30..89 by process id: tests use 100..229 (test/graph_util.py)."""
    return 30 + os.getpid() % 60


def lockstep_speed_over_ros(quick: bool, domain_id: int, slots: int | None = None) -> dict:
    """The ros section: lockstep slots/s of one sim_warehouse and one wms_scheduler process,
    and every node kind's peak RSS and start-up (wms_tools.bench.nodes): the heuristic
    WMS and the sim from that run, the learning WMS and the fed_server from a short
    federated run of one warehouse."""
    from wms_tools.bench import nodes as node_bench
    from wms_tools.launch import graph

    slots = slots or sizes(quick).ros_slots
    nodes = [n for n in graph.graph_from_preset("paper", slots=slots, record=None)
             if n.namespace == "/warehouse_1"]
    env = workspace.runtime_env()
    env["ROS_DOMAIN_ID"] = str(domain_id)
    env["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "LOCALHOST"
    logs = Path(tempfile.mkdtemp(prefix="wms-bench-ros-"))
    try:
        rc, figures, total = node_bench.run_measured(nodes, logs / "heuristic", env)
        sim_log = (logs / "heuristic" / f"{graph.label(nodes[0])}.log").read_text(
            errors="replace")
        if rc != 0:
            raise RuntimeError(f"ROS graph ended with exit {rc}; logs: {_tails(logs)}")
        t = parse_sim_log(sim_log)
        learn_slots = 2 * 256 + 1 if quick else 4 * 256 + 1   # 2 or 4 updates and rounds
        learning = node_bench.learning_graph(learn_slots, logs / "run")
        rc, learn_figures, _ = node_bench.run_measured(learning, logs / "learn", env)
        if rc != 0:
            raise RuntimeError(f"federated ROS graph ended with exit {rc}; logs: "
                               f"{_tails(logs)}")
        figures |= {f"learn/{k}": v for k, v in learn_figures.items()}
    finally:
        shutil.rmtree(logs, ignore_errors=True)
    run_s = t["done_t"] - t["start_t"]
    return {
        "params": {"preset": "paper", "warehouse": "warehouse_1", "slots": slots,
                   "nodes": [n.executable for n in nodes], "recorder": False,
                   "lockstep": True, "ros_domain_id": domain_id,
                   "rmw": env.get("RMW_IMPLEMENTATION"),
                   "timing": "between the ROS log timestamps of the sim's 'starting at slot 0' "
                             "and 'done after N slots' lines (start-up and shutdown excluded)",
                   "learn_slots": learn_slots},
        "slots": t["slots_done"],
        "run_s": run_s,
        "slots_per_s": t["slots_done"] / run_s,
        "us_per_slot": run_s / t["slots_done"] * 1e6,
        "refused": t["refused"],
        "missed": t["missed"],
        "total_wall_s": total,
        "startup_and_shutdown_s": total - run_s,
        "node_kinds": node_bench.by_kind(figures),
        "nodes": figures,
        "nodes_notes": node_bench.NOTES,
    }


def _tails(logs: Path) -> str:
    return json.dumps({p.name: p.read_text(errors="replace")[-2000:]
                       for p in logs.rglob("*.log")})


# Peers -------------------------------------------------------------------------------
def engine_vs_simpy_and_ciw(quick: bool, seed: int, tasks: int | None,
                            replications: int | None) -> dict:
    """The peers section: one M/G/K warehouse in our engine, SimPy and Ciw: wall times, mean
    queues with 95% CIs, and whether they agree."""
    from sim_warehouse.config import load_preset
    from wms_tools.bench import peers as peer_bench

    size = sizes(quick)
    tasks = tasks or size.peer_tasks
    reps = replications or size.peer_replications
    cfg = load_preset("paper_heavy")[0]
    out = {"notes": {
        "model": "paper_heavy warehouse 1: M/G/K, non-idling FCFS, oldest task to the fastest "
                 "free robot; Ciw and SimPy model positions and routes exactly (see "
                 "wms_tools/bench/peers.py)",
        "engine_slot": f"the engine runs with slot_s = {peer_bench.PEER_SLOT_S} s, not 5 s: "
                       "slotting adds up to a slot of waiting per task and of busy time per "
                       "service",
        "lq": "time-average number of tasks waiting (arrived, not yet in service) over "
              "[warmup, horizon] of each replication, from each task's (arrival, service "
              "start) interval; CI: Student t over independent replications; little_lq = "
              "arrival rate x mean wait of tasks arriving in the window; post_decision_queue "
              "(engine only) = the runner's mean_queue, the queue right after each decision",
        "engine_batch": "the engine runs all replications as one batch of N warehouses; "
                        "serial_estimate_s is its time at N = 1, one replication after "
                        "another (measured N = 1 slots/s), as SimPy and Ciw run",
        "agree": "pairwise: the 95% CIs overlap (|a - b| <= half_a + half_b)",
        "time_ratio_vs_engine": "peer wall time / engine wall time (batched)",
    }}
    for model in peer_bench.MODELS:
        setup = peer_bench.setup_for_tasks(cfg, model, tasks, reps, seed=seed)
        print(f"wms bench: peers, {model} model, {tasks} tasks in {reps} replications",
              file=sys.stderr, flush=True)
        out[model] = peer_bench.compare(setup, n1_slots=size.n1_slots)
    return out


# PPO ---------------------------------------------------------------------------------
def ppo_training_vs_sb3(quick: bool, seed: int, updates: int | None, envs: int | None) -> dict:
    """The ppo section: our PPO beside stable-baselines3 and MaskablePPO: env-steps/s, peak
    RSS, and the trained policies' mean queue."""
    from wms_tools.bench import ppo as ppo_bench

    size = sizes(quick)
    spec = ppo_bench.RunSpec(trainer="", envs=envs or size.ppo_envs,
                             updates=updates or size.ppo_updates, seed=seed,
                             eval_warehouses=size.ppo_eval_warehouses,
                             eval_slots=size.ppo_eval_slots)
    from wms_tools.bench import throughput

    def log(msg: str) -> None:
        print(f"wms bench: {msg}", file=sys.stderr, flush=True)

    out = ppo_bench.compare(spec, log=log)
    out["throughput"] = throughput.compare(quick, seed, log=log)
    return out


# Federation --------------------------------------------------------------------------
def federated_round_costs(quick: bool, seed: int, domain_id: int, rounds: int | None,
                          networks: tuple[tuple[int, int], ...] | None) -> dict:
    """The fed section: round latency, bytes per round and the server's CPU per round, over
    ROS."""
    from wms_tools.bench import fed as fed_bench

    return fed_bench.compare(rounds or sizes(quick).fed_rounds, domain_id, seed,
                             log=lambda msg: print(f"wms bench: {msg}", file=sys.stderr,
                                                   flush=True),
                             networks=networks or fed_bench.NETWORKS)


def _networks(text: str) -> tuple[tuple[int, int], ...]:
    """'3:3,30:10' -> ((3, 3), (30, 10)); ValueError naming the bad part."""
    out = []
    for part in text.split(","):
        try:
            m, m_bar = (int(x) for x in part.split(":"))
        except ValueError:
            raise ValueError(f"{part!r}: expected WAREHOUSES:M_BAR") from None
        if not 1 <= m_bar <= m <= 65535:
            raise ValueError(f"{part!r}: need 1 <= M_BAR <= WAREHOUSES <= 65535")
        out.append((m, m_bar))
    return tuple(out)


# Command -----------------------------------------------------------------------------
def parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="wms bench", description=COMMANDS["bench"],
        formatter_class=argparse.RawDescriptionHelpFormatter,
        epilog="Sections: engine (runner slots/s at N = 1 and 1024, memory), ros (lockstep\n"
               "slots/s of one sim + one WMS), peers (the same M/G/K warehouse in our engine,\n"
               "SimPy and Ciw: wall times, mean queues with 95% CIs, agreement), ppo (our PPO\n"
               "vs stable-baselines3 and MaskablePPO: env-steps/s, peak RSS, learned mean\n"
               "queue), fed (federated rounds over ROS: latency, bytes, server CPU per\n"
               "round). JSON on\n"
               "stdout; progress on stderr. Installs requirements-bench.txt on first use.")
    p.add_argument("--quick", action="store_true", help="small sizes (about 30 s)")
    p.add_argument("--only", action="append", choices=SECTIONS,
                   help="run only this section (repeatable)")
    p.add_argument("--out", type=Path, help="also write the JSON to this file")
    p.add_argument("--seed", type=int, default=0, help="seed of every run (default 0)")
    p.add_argument("--tasks", type=int, help="peers: tasks per simulator and model "
                   "(default 200000, quick 20000)")
    p.add_argument("--replications", type=int, help="peers: independent replications "
                   "(default 128)")
    p.add_argument("--ros-slots", type=int, help="ros: lockstep slots (default 5000, quick 500)")
    p.add_argument("--ppo-updates", type=int, help="ppo: PPO updates per trainer, of 256 "
                   "steps x envs each (default 20, quick 1)")
    p.add_argument("--ppo-envs", type=int, help="ppo: parallel environments of every trainer "
                   "(default 8, quick 4)")
    p.add_argument("--fed-rounds", type=int, help="fed: measured rounds per network, after "
                   "one warm-up round (default 10, quick 3)")
    p.add_argument("--fed-networks", metavar="M:MBAR,...", help="fed: the networks, as "
                   "warehouses:M-bar pairs (default 3:3,30:30)")
    p.add_argument("--domain-id", type=int, help="ros, fed: ROS_DOMAIN_ID of the bench's "
                   "graph (default 30 + pid %% 60); fed's networks take it and the next ones")
    return p


def _check(args) -> str | None:
    for name in ("tasks", "replications", "ros_slots", "ppo_updates", "ppo_envs",
                 "fed_rounds"):
        v = getattr(args, name)
        if v is not None and v < 1:
            return f"--{name.replace('_', '-')}: {v}: must be >= 1"
    if args.replications is not None and args.replications < 2:
        return f"--replications: {args.replications}: needs >= 2 for a CI"
    if args.domain_id is not None and not 0 <= args.domain_id <= 232:
        return f"--domain-id: {args.domain_id}: must be in 0..232"
    if args.fed_networks is not None:
        try:
            _networks(args.fed_networks)
        except ValueError as e:
            return f"--fed-networks: {e}"
    return None


def _finite(obj):
    """JSON has no inf or NaN: None in their place."""
    if isinstance(obj, float) and not math.isfinite(obj):
        return None
    if isinstance(obj, dict):
        return {k: _finite(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_finite(v) for v in obj]
    return obj


def main(argv: list[str]) -> int:
    args = parser().parse_args(argv)
    bad = _check(args)
    if bad:
        print(f"wms bench: {bad}", file=sys.stderr)
        return 2
    sections = list(dict.fromkeys(args.only or SECTIONS))
    try:
        if "peers" in sections or "ppo" in sections:
            ensure_requirements()
        result = {"bench": "fed_wms", "schema": 1, "quick": args.quick, "sections": sections,
                  "argv": argv, "machine": machine()}
        start = time.perf_counter()
        if "engine" in sections:
            print("wms bench: engine", file=sys.stderr, flush=True)
            result["engine"] = runner_speed_and_memory(args.quick, args.seed)
        if "ros" in sections:
            domain = args.domain_id if args.domain_id is not None else default_domain_id()
            print(f"wms bench: ros (ROS_DOMAIN_ID={domain})", file=sys.stderr, flush=True)
            result["ros"] = lockstep_speed_over_ros(args.quick, domain, args.ros_slots)
        if "peers" in sections:
            result["peers"] = engine_vs_simpy_and_ciw(args.quick, args.seed, args.tasks,
                                                      args.replications)
        if "ppo" in sections:
            result["ppo"] = ppo_training_vs_sb3(args.quick, args.seed, args.ppo_updates,
                                                args.ppo_envs)
        if "fed" in sections:
            domain = args.domain_id if args.domain_id is not None else default_domain_id()
            print("wms bench: fed", file=sys.stderr, flush=True)
            nets = _networks(args.fed_networks) if args.fed_networks else None
            result["fed"] = federated_round_costs(args.quick, args.seed, domain,
                                                  args.fed_rounds, nets)
        result["bench_wall_s"] = time.perf_counter() - start
    except (RuntimeError, OSError, subprocess.SubprocessError) as e:
        print(f"wms bench: {e}", file=sys.stderr)
        return 1
    text = json.dumps(_finite(result), indent=2)
    if args.out:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(text + "\n")
    print(text)
    return 0
