"""Plots of a recording alone (`./wms report BAG`): what a run did, read from its bag.

- queue.png: the waiting queue (storage + retrieval) over simulated time, per warehouse;
- utilisation.png: the share of slots each robot type was busy, per warehouse;
- waiting.png: the distribution of waiting times (dispatch minus arrival) per warehouse;
- rounds.png (a federated run): the round timeline in wall time since the first message:
  each announcement, each update as it came in (by sender), each global model out, the
  selected warehouses that sent nothing before the round's global (stragglers), and the
  server's refusals as counted in /fed/status.

Pure: no rclpy; messages decode from the bag's own schemas (bag_info.decoded).
"""

from __future__ import annotations

import json
import os
from collections import defaultdict
from pathlib import Path
from typing import Any

import numpy as np

from wms_tools.recording.bag_info import (
    GLOBAL_WEIGHTS,
    LOCAL_WEIGHTS,
    REPORT_TYPE,
    ROUNDS,
    bag_file,
    decoded,
)
from wms_tools.recording.mcap_ros2 import open_recording

SERVER_STATUS = "/fed/status"
ROBOT_TYPES = {0: "AGV", 1: "AMR", 2: "cobot"}   # RobotStatus.TYPE_*


def series(path: str | os.PathLike) -> dict[str, Any]:
    """The time series behind the plots, from one pass over the bag."""
    file = bag_file(path)
    rec = open_recording(file)
    reports = {t.name for t in rec.topics if t.type == REPORT_TYPE}
    fed_topics = {LOCAL_WEIGHTS, GLOBAL_WEIGHTS, ROUNDS, SERVER_STATUS}
    warehouses: dict[str, dict[str, Any]] = {}
    fed: dict[str, list] = {"announced": [], "updates": [], "globals": [], "refusals": []}
    for topic, log_ns, msg in decoded(file, sorted(reports | fed_topics)):
        t = (log_ns - rec.start_ns) / 1e9
        if topic in reports:
            w = warehouses.setdefault(topic.rsplit("/", 1)[0] or "/", {
                "sim_s": [], "queue": [], "busy": defaultdict(list), "waits": []})
            w["sim_s"].append(msg.header.stamp.sec + msg.header.stamp.nanosec / 1e9)
            w["queue"].append(msg.queue_storage + msg.queue_retrieval)
            by_type: dict[int, list[int]] = defaultdict(list)
            for r in msg.robots:
                by_type[r.robot_type].append(r.task_id != 0)
            for kind, states in by_type.items():
                w["busy"][ROBOT_TYPES.get(kind, str(kind))].append(float(np.mean(states)))
            w["waits"] += [c.wait_s for c in msg.completions]
        elif topic == ROUNDS:
            fed["announced"].append((t, msg.round, list(msg.selected)))
        elif topic == LOCAL_WEIGHTS:
            fed["updates"].append((t, msg.sender, msg.round))
        elif topic == GLOBAL_WEIGHTS:
            fed["globals"].append((t, msg.round))
        else:
            try:
                status = json.loads(msg.data)
                fed["refusals"].append((t, sum(status.get("rejected", {}).values())))
            except (ValueError, AttributeError, TypeError):
                pass   # not the server's JSON: what a recording of an open domain may hold
    return {"warehouses": dict(sorted(warehouses.items())),
            "federation": fed if any(fed.values()) else None}


def stragglers(fed: dict[str, list]) -> dict[int, list[int]]:
    """Round -> the selected warehouses that sent no update for it before its global model
    (version round + 1) went out."""
    out: dict[int, list[int]] = {}
    global_at = {version - 1: t for t, version in fed["globals"]}
    for _t, n, selected in fed["announced"]:
        if n not in global_at:
            continue   # still open when the recording ended
        sent = {int(s.rsplit("_", 1)[-1]) for t, s, r in fed["updates"]
                if r == n and t <= global_at[n] and s.rsplit("_", 1)[-1].isdigit()}
        late = sorted(set(selected) - sent)
        if late:
            out[n] = late
    return out


def write_report(path: str | os.PathLike, out: Path) -> list[Path]:
    """The PNGs of a bag into `out`; returns their paths."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    data = series(path)
    out.mkdir(parents=True, exist_ok=True)
    warehouses = data["warehouses"]
    written = []

    rows = max(1, len(warehouses))
    fig, axes = plt.subplots(rows, 1, figsize=(9, 1.2 + 1.6 * rows), sharex=True,
                             squeeze=False)
    for ax, (name, w) in zip(axes[:, 0], warehouses.items()):
        minutes, queue = np.asarray(w["sim_s"]) / 60, np.asarray(w["queue"], float)
        ax.step(minutes, queue, where="post", lw=0.5, alpha=0.5, label="each slot")
        k = max(1, min(len(queue), 60))   # a moving mean over 60 slots
        ax.plot(minutes[k - 1:], np.convolve(queue, np.ones(k) / k, "valid"), lw=1.5,
                label=f"mean of {k} slots")
        ax.set(ylabel="waiting")
        ax.set_title(name, fontsize=9, loc="left")
    axes[0, 0].legend(fontsize=7, loc="upper right")
    axes[-1, 0].set(xlabel="simulated time [min]")
    fig.suptitle("Queue length (storage + retrieval tasks waiting) over time")
    written.append(_save(fig, out / "queue.png"))

    fig, ax = plt.subplots(figsize=(9, 4))
    types = sorted({k for w in warehouses.values() for k in w["busy"]})
    width = 0.8 / max(1, len(types))
    for i, kind in enumerate(types):
        shares = [float(np.mean(w["busy"][kind])) if w["busy"].get(kind) else 0.0
                  for w in warehouses.values()]
        ax.bar(np.arange(len(warehouses)) + i * width, shares, width, label=kind)
    ax.set_xticks(np.arange(len(warehouses)) + width * (len(types) - 1) / 2,
                  list(warehouses))
    ax.set(ylabel="share of slots busy", ylim=(0, 1), title="Robot utilisation by type")
    ax.legend()
    written.append(_save(fig, out / "utilisation.png"))

    fig, ax = plt.subplots(figsize=(9, 4))
    waits = [w["waits"] for w in warehouses.values()]
    top = max((max(x) for x in waits if x), default=1.0)
    bins = np.linspace(0, max(top, 1e-6), 40)
    for name, x in zip(warehouses, waits):
        if x:
            ax.hist(x, bins=bins, histtype="step", label=f"{name} (n={len(x)}, mean "
                    f"{np.mean(x):.1f} s)")
    ax.set(xlabel="waiting time [s]", ylabel="tasks", yscale="log",
           title="Waiting time of completed tasks")
    ax.legend()
    written.append(_save(fig, out / "waiting.png"))

    fed = data["federation"]
    if fed is not None:
        written.append(_rounds_plot(plt, fed, out / "rounds.png"))
    return written


def _rounds_plot(plt, fed: dict[str, list], path: Path) -> Path:
    fig, (ax, low) = plt.subplots(2, 1, figsize=(9, 6), sharex=True,
                                  gridspec_kw={"height_ratios": [3, 1]})
    if fed["announced"]:
        t, n, _sel = zip(*fed["announced"])
        ax.scatter(t, n, marker="|", s=200, c="k", label="round announced")
    senders = sorted({s for _t, s, _r in fed["updates"]})
    for i, sender in enumerate(senders):
        pts = [(t, r) for t, s, r in fed["updates"] if s == sender]
        ax.scatter(*zip(*pts), s=12, label=f"update from {sender}",
                   marker="o", alpha=0.8, zorder=3 + i)
    if fed["globals"]:
        t, v = zip(*fed["globals"])
        ax.scatter(t, np.asarray(v) - 1, marker="x", c="tab:red", s=30,
                   label="global model out (version - 1)")
    late = stragglers(fed)
    global_at = {version - 1: t for t, version in fed["globals"]}
    for n, missing in late.items():
        ax.annotate(f"straggler {','.join(map(str, missing))}", (global_at[n], n),
                    fontsize=7, color="tab:red", xytext=(4, -8), textcoords="offset points")
    ax.set(ylabel="round", title=f"Federation rounds ({len(late)} with stragglers)")
    ax.legend(fontsize=7, loc="upper left")
    if fed["refusals"]:
        t, n = zip(*fed["refusals"])
        low.step(t, n, where="post", c="tab:purple")
    low.set(xlabel="wall time since the first message [s]",
            ylabel="refused at\nthe server")
    return _save(fig, path)


def _save(fig, path: Path) -> Path:
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    import matplotlib.pyplot as plt

    plt.close(fig)
    return path
