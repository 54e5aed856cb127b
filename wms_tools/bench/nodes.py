"""What every node kind costs as the launcher runs it: resident memory and start-up time.

Used by ``./wms bench``'s ros section. :func:`run_measured` supervises a graph
(wms_tools.launch.graph.Supervisor) and samples, every 0.1 s while it runs (the
supervisor's tick), each node process's ``VmRSS`` and ``VmHWM`` from ``/proc/<pid>/status``;
a node's peak is the largest ``VmHWM`` read (its high-water mark up to the last sample
before it exited). Start-up: from just before the supervisor spawns the graph to the
node's first log line, which the WMS and the fed_server write at the end of their
constructors (imports, rclpy, parameters, policy or model loaded), with the graph's other
nodes starting beside it on the same cores (the sim's first line waits for its WMS: no
start-up figure for it). :data:`LIMITS` are the targets of issue 17 ("lean nodes").
"""

from __future__ import annotations

import re
import time
from pathlib import Path

from wms_tools.launch import graph, keys

MB = 1e6
LIMITS = {"wms_scheduler (heuristic)": 100 * MB, "fed_server": 150 * MB,
          "wms_scheduler (learn)": 400 * MB}
"""the largest peak RSS wanted per node kind, in bytes; the sim (about 74 MB) is the
yardstick of the heuristic WMS"""
STARTUP_LIMITS = {"wms_scheduler (heuristic)": 1.0}
"""the longest start-up wanted per node kind, in seconds"""
NO_STARTUP = ("sim_warehouse",)
"""kinds whose first log line is no start-up mark: the sim first logs its start, once its
WMS has subscribed"""
_FIRST_LOG = re.compile(r"^\[\w+\] \[(?P<t>\d+(?:\.\d+)?)\] ", re.MULTILINE)


def _status_bytes(pid: int) -> dict[str, int]:
    """VmRSS and VmHWM of a live process in bytes; {} once it is gone."""
    try:
        text = Path(f"/proc/{pid}/status").read_text()
    except OSError:
        return {}
    out = {}
    for line in text.splitlines():
        key, _, value = line.partition(":")
        if key in ("VmRSS", "VmHWM"):
            out[key] = int(value.split()[0]) * 1024   # kB
    return out


class RssSampler:
    """The peak (VmHWM) and last VmRSS of every process of a supervisor, sampled."""

    def __init__(self, sup: graph.Supervisor):
        self.sup = sup
        self.peak: dict[str, int] = {}
        self.last: dict[str, int] = {}
        self.samples: dict[str, int] = {}

    def tick(self) -> None:
        for label, proc in self.sup.procs.items():
            s = _status_bytes(proc.pid) if proc.poll() is None else {}
            if "VmHWM" in s:
                self.peak[label] = max(self.peak.get(label, 0), s["VmHWM"])
                self.last[label] = s["VmRSS"]
                self.samples[label] = self.samples.get(label, 0) + 1


def node_kind(node: graph.NodeSpec) -> str:
    """sim_warehouse, fed_server, recorder, or wms_scheduler (heuristic) / (learn) / (act)."""
    if node.executable != "wms_scheduler":
        return node.executable
    if node.parameters.get("policy", "fcfs_fastest") != "ppo":
        return "wms_scheduler (heuristic)"
    return f"wms_scheduler ({node.parameters.get('mode', 'act')})"


def run_measured(nodes: list[graph.NodeSpec], logs: Path, env: dict) -> tuple[int, dict, float]:
    """Run the graph under a supervisor: (its exit code, {node label: figures}, the wall
    time from spawning to the end). Figures: kind, peak_rss_bytes, last_rss_bytes,
    rss_samples, startup_s (None where a node logged nothing)."""
    sup = graph.Supervisor(nodes, logs, env=env, grace_s=0.2)
    sampler = RssSampler(sup)
    sup.on_tick = sampler.tick
    t0 = time.time()
    start = time.perf_counter()
    rc = sup.run()
    total = time.perf_counter() - start
    figures = {}
    for node in nodes:
        label = graph.label(node)
        text = (logs / f"{label}.log").read_text(errors="replace")
        m = _FIRST_LOG.search(text)
        figures[label] = {"kind": node_kind(node), "pid_samples": sampler.samples.get(label, 0),
                          "peak_rss_bytes": sampler.peak.get(label),
                          "last_rss_bytes": sampler.last.get(label),
                          "startup_s": float(m.group("t")) - t0
                          if m and node_kind(node) not in NO_STARTUP else None}
    return rc, figures, total


def by_kind(figures: dict) -> dict:
    """Per node kind: the largest peak RSS and start-up over its nodes, the limits and
    whether they are met."""
    out: dict[str, dict] = {}
    for f in figures.values():
        k = out.setdefault(f["kind"], {"nodes": 0, "peak_rss_bytes": None, "startup_s": None})
        k["nodes"] += 1
        for key in ("peak_rss_bytes", "startup_s"):
            if f[key] is not None:
                k[key] = f[key] if k[key] is None else max(k[key], f[key])
    for kind, k in out.items():
        if kind in LIMITS:
            k["peak_rss_limit_bytes"] = LIMITS[kind]
            k["peak_rss_met"] = k["peak_rss_bytes"] is not None \
                and k["peak_rss_bytes"] <= LIMITS[kind]
        if kind in STARTUP_LIMITS:
            k["startup_limit_s"] = STARTUP_LIMITS[kind]
            k["startup_met"] = k["startup_s"] is not None \
                and k["startup_s"] <= STARTUP_LIMITS[kind]
    return out


def learning_graph(slots: int, out: Path) -> list[graph.NodeSpec]:
    """The paper preset's warehouse 1 in --mode fl from scratch, signed as the demo runs
    it: its sim, its learning WMS and a fed_server of that one warehouse (so every round
    completes)."""
    keys_dir = out / "keys"
    keys.create(keys_dir, ["fed_server", "warehouse_1"], force=True)
    learn = graph.LearnOptions(out=out, seed=0, keys_dir=keys_dir)
    nodes = [n for n in graph.graph_from_preset("paper", slots=slots, record=None, mode="fl",
                                                learn=learn)
             if n.namespace in ("/warehouse_1", "/")]
    for n in nodes:
        if n.executable == "fed_server":
            n.parameters.update({"warehouses": [1], "fed.m_bar": 1})
    return nodes


NOTES = {
    "peak_rss_bytes": "the largest VmHWM of /proc/<pid>/status read while the node ran "
                      "(sampled every 0.1 s by the supervisor): the node's high-water mark "
                      "up to its last sample",
    "startup_s": "from just before the graph is spawned to the node's first log line, the "
                 "end of its constructor; its graph's other nodes start beside it",
    "graphs": "heuristic: the ros section's lockstep run (sim + WMS fcfs_fastest); learn: "
              "warehouse 1 of the paper preset in --mode fl from scratch (sim, WMS policy:=ppo "
              "mode:=learn fed.enabled, signed; fed_server of that warehouse), rollouts of "
              "256 slots",
    "limits": "issue 17: heuristic WMS <= 100 MB and starts in < 1 s, fed_server <= 150 MB, "
              "learning WMS <= 400 MB",
}
