"""What `ros2 bag info` prints about a recording, and what fed_wms's own topics say in it:
per warehouse the slots, tasks arrived and completed, and those waiting and in service at
the end (with no task lost, arrived = completed + waiting + in service); for the
federation the rounds announced, the global models and the updates per sender.

Pure: no rclpy. A bag is a directory with metadata.yaml (what our recorder writes, as
`ros2 bag record` does) or one .mcap file. Messages are decoded from the bag's own schemas
(mcap-ros2-support), so a bag from another build of wms_msgs reads too. The counts are what
was recorded: a recording of an open graph may hold junk from any peer, and info checks no
signatures (the nodes do).
"""

from __future__ import annotations

import os
import time
from collections import Counter
from pathlib import Path
from typing import Any

import yaml

from wms_tools.recording.mcap_ros2 import (
    BAG_METADATA_FILE,
    BAG_METADATA_KEY,
    RecordingError,
    open_recording,
)

REPORT_TYPE = "wms_msgs/msg/WarehouseReport"
WEIGHTS_TYPE = "wms_msgs/msg/ModelWeights"
ROUND_TYPE = "wms_msgs/msg/FedRound"
LOCAL_WEIGHTS, GLOBAL_WEIGHTS, ROUNDS = "/fed/local_weights", "/fed/global_weights", "/fed/round"


def bag_file(path: str | os.PathLike) -> Path:
    """The .mcap of a bag: a file as it is; a directory by its metadata.yaml, else its one
    .mcap. RecordingError (one line) if there is none or more than one."""
    path = Path(path)
    if not path.is_dir():
        if not path.exists():
            raise RecordingError(f"{path}: no such file or directory")
        return path
    meta = path / BAG_METADATA_FILE
    if meta.exists():
        try:
            info = (yaml.safe_load(meta.read_text()) or {})[BAG_METADATA_KEY]
            (name,) = info["relative_file_paths"]
        except (yaml.YAMLError, KeyError, TypeError, ValueError) as e:
            raise RecordingError(f"{meta}: not a one-file rosbag2 metadata.yaml ({e})") from None
        return path / name
    files = sorted(path.glob("*.mcap"))
    if len(files) != 1:
        raise RecordingError(f"{path}: no metadata.yaml and {len(files)} .mcap files")
    return files[0]


def bag_info(path: str | os.PathLike) -> dict[str, Any]:
    """The summary (ros2 bag info's fields) and fed_wms's activity of a bag."""
    file = bag_file(path)
    rec = open_recording(file)
    meta = rec.metadata or {}
    topics = [{"name": t.name, "type": t.type, "count": t.message_count,
               "serialization_format": "cdr",
               # a writer's history is not discovered over DDS: rmw reports it unknown
               "qos": [f"{q.reliability}, {q.durability}" + (
                   "" if q.history == "unknown" else f", {q.history} {q.depth}")
                   for q in t.offered_qos_profiles]}
              for t in sorted(rec.topics, key=lambda t: t.name)]
    return {"files": [file.name], "bag_size_bytes": file.stat().st_size,
            "storage_id": meta.get("storage_identifier", "mcap"),
            "ros_distro": meta.get("ros_distro", ""),
            "start_ns": rec.start_ns, "end_ns": rec.end_ns,
            "duration_ns": rec.end_ns - rec.start_ns, "messages": rec.message_count,
            "topics": topics, "fed_wms": _activity(file, rec)}


def decoded(file: Path, topics: list[str]):
    """(topic, log time in ns, decoded message) of `topics`, in log-time order."""
    from mcap.reader import make_reader
    from mcap_ros2.decoder import DecoderFactory

    with open(file, "rb") as stream:
        reader = make_reader(stream, decoder_factories=[DecoderFactory()])
        for _s, channel, message, msg in reader.iter_decoded_messages(topics=topics,
                                                                      log_time_order=True):
            yield channel.topic, message.log_time, msg


def _activity(file: Path, rec) -> dict[str, Any]:
    reports = [t.name for t in rec.topics if t.type == REPORT_TYPE]
    fed = [t.name for t in rec.topics if t.name in (LOCAL_WEIGHTS, GLOBAL_WEIGHTS, ROUNDS)]
    warehouses: dict[str, dict[str, Any]] = {}
    rounds: set[int] = set()
    versions: set[int] = set()
    updates: Counter = Counter()
    for topic, _t, msg in decoded(file, reports + fed):
        if topic in reports:
            w = warehouses.setdefault(topic.rsplit("/", 1)[0] or "/", {
                "reports": 0, "first_slot": msg.slot, "last_slot": msg.slot,
                "arrived": 0, "completed": 0, "waiting_at_end": 0, "in_service_at_end": 0,
                "rejected_assignments": 0, "missed_slots": 0})
            w["reports"] += 1
            w["first_slot"] = min(w["first_slot"], msg.slot)
            w["last_slot"] = max(w["last_slot"], msg.slot)
            w["arrived"] += len(msg.arrivals)
            w["completed"] += len(msg.completions)
            w["waiting_at_end"] = msg.queue_storage + msg.queue_retrieval
            w["in_service_at_end"] = sum(r.task_id != 0 for r in msg.robots)
            # the sim's own running counters: the last report holds the totals
            w["rejected_assignments"] = msg.rejected_assignments
            w["missed_slots"] = msg.missed_slots
        elif topic == ROUNDS:
            rounds.add(msg.round)
        elif topic == GLOBAL_WEIGHTS:
            versions.add(msg.round)
        else:
            updates[msg.sender] += 1
    federation = None
    if fed:
        federation = {"rounds_announced": len(rounds),
                      "last_round": max(rounds) if rounds else None,
                      "global_models": len(versions),
                      "versions": [min(versions), max(versions)] if versions else None,
                      "updates_by_sender": dict(sorted(updates.items()))}
    return {"warehouses": dict(sorted(warehouses.items())), "federation": federation}


def _stamp(ns: int) -> str:
    """As ros2 bag info: `Dec 19 2026 23:45:12.123456789 (1797722712.123456789)`, in UTC."""
    sec, frac = divmod(ns, 10**9)
    return (f"{time.strftime('%b %d %Y %H:%M:%S', time.gmtime(sec))}.{frac:09d} UTC "
            f"({sec}.{frac:09d})")


def _size(n: int) -> str:
    if n < 1024:
        return f"{n} B"
    size = n / 1024
    for unit in ("KiB", "MiB"):
        if size < 1024:
            return f"{size:.1f} {unit}"
        size /= 1024
    return f"{size:.1f} GiB"


def format_info(info: dict[str, Any]) -> str:
    """The text of `./wms info`: ros2 bag info's layout, then fed_wms's part."""
    label = "{:<19}".format
    lines = [f"{label('Files:')}{', '.join(info['files'])}",
             f"{label('Bag size:')}{_size(info['bag_size_bytes'])}",
             f"{label('Storage id:')}{info['storage_id']}",
             f"{label('ROS Distro:')}{info['ros_distro']}",
             f"{label('Duration:')}{info['duration_ns'] / 1e9:.9f}s",
             f"{label('Start:')}{_stamp(info['start_ns'])}",
             f"{label('End:')}{_stamp(info['end_ns'])}",
             f"{label('Messages:')}{info['messages']}"]
    first = "Topic information:"
    for t in info["topics"]:
        lines.append(f"{label(first)}Topic: {t['name']} | Type: {t['type']} | Count: "
                     f"{t['count']} | Serialization Format: {t['serialization_format']}")
        lines += [f"{label('')}  QoS: {q}" for q in t["qos"]]
        first = ""
    activity = info["fed_wms"]
    for ns, w in activity["warehouses"].items():
        lines.append(f"{label('Warehouse:' if ns == next(iter(activity['warehouses'])) else '')}"
                     f"{ns}: slots {w['first_slot']}-{w['last_slot']} ({w['reports']} reports)"
                     f", tasks arrived {w['arrived']}, completed {w['completed']}, at the end "
                     f"waiting {w['waiting_at_end']} and in service {w['in_service_at_end']}; "
                     f"assignments refused "
                     f"{w['rejected_assignments']}, missed slots {w['missed_slots']}")
    fed = activity["federation"]
    if fed is not None:
        versions = "none" if fed["versions"] is None else "{}-{}".format(*fed["versions"])
        senders = ", ".join(f"{k} {n}" for k, n in fed["updates_by_sender"].items()) or "none"
        lines.append(f"{label('Federation:')}rounds announced {fed['rounds_announced']} (last "
                     f"{fed['last_round']}), global models {fed['global_models']} (versions "
                     f"{versions}); updates: {senders} (as recorded: signatures not checked)")
    return "\n".join(lines)
