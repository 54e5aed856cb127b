"""The whole paper graph, briefly: `./wms launch`, recorded, read back by mcap-ros2-support."""

from __future__ import annotations

import json
import subprocess
from collections import Counter

import numpy as np
import pytest
import yaml
from graph_util import ROOT, graph_env
from mcap.reader import make_reader
from mcap_ros2.reader import read_ros2_messages

from sim_warehouse.config import load_preset

SLOTS = 120


@pytest.mark.ros
def test_launch_paper_records_every_topic(tmp_path):
    env = graph_env()
    p = subprocess.run([str(ROOT / "wms"), "launch", "paper", "--slots", str(SLOTS), "--out",
                        str(tmp_path)], env=env, capture_output=True, text=True, timeout=180)
    assert p.returncode == 0, p.stderr
    recording = tmp_path / "recording.mcap"
    counts = Counter()
    slots = {}
    arrived: Counter = Counter()
    for m in read_ros2_messages(str(recording)):
        counts[m.channel.topic] += 1
        if m.channel.topic.endswith("/report"):
            slots.setdefault(m.channel.topic, []).append(m.ros_msg.slot)
            arrived[m.channel.topic] += len(m.ros_msg.arrivals)
        assert m.schema.name.startswith("wms_msgs/msg/") or m.channel.topic.startswith("/")
    for w in (1, 2, 3):
        for topic in ("report", "assignments", "queue"):
            assert counts[f"/warehouse_{w}/{topic}"] == SLOTS, (topic, counts)
        assert sorted(slots[f"/warehouse_{w}/report"]) == list(range(SLOTS))
    with open(recording, "rb") as f:
        reader = make_reader(f)
        assert reader.get_header().profile == "ros2"
        schemas = {s.name for s in reader.get_summary().schemas.values()}
    assert {"wms_msgs/msg/WarehouseReport", "wms_msgs/msg/AssignmentArray",
            "wms_msgs/msg/QueueState"} <= schemas
    logs = {f.name for f in (tmp_path / "logs").iterdir()}
    assert "warehouse_2_sim_warehouse.log" in logs and "recorder.log" in logs
    # the run directory is a rosbag2 bag, and ./wms info accounts for every task in it
    info = subprocess.run([str(ROOT / "wms"), "info", str(tmp_path), "--json"], env=env,
                          capture_output=True, text=True, timeout=120)
    assert info.returncode == 0, info.stderr
    summary = json.loads(info.stdout)
    assert summary["messages"] == sum(counts.values())
    assert {t["name"]: t["count"] for t in summary["topics"]} == dict(counts)
    for w in (1, 2, 3):
        activity = summary["fed_wms"]["warehouses"][f"/warehouse_{w}"]
        assert (activity["reports"], activity["first_slot"], activity["last_slot"]) == (
            SLOTS, 0, SLOTS - 1)
        assert activity["arrived"] == arrived[f"/warehouse_{w}/report"] > 0
        assert activity["arrived"] == (activity["completed"] + activity["waiting_at_end"]
                                       + activity["in_service_at_end"])
    # what-if: the recorded arrivals through the recorded policy give the recorded run
    # exactly; through another, the same tasks
    what_if = subprocess.run([str(ROOT / "wms"), "evaluate", "--trace", str(tmp_path),
                              "--policy", "fcfs_fastest", "--against", "random", "--json"],
                             env=env, capture_output=True, text=True, timeout=120)
    assert what_if.returncode == 0, what_if.stderr
    replays = json.loads(what_if.stdout)["warehouses"]
    assert [w["warehouse"] for w in replays] == ["warehouse_1", "warehouse_2", "warehouse_3"]
    for w in replays:
        assert w["slots"] == SLOTS - 1
        for key, diff in w["policy_minus_recorded"].items():
            assert abs(diff) < 1e-9, (w["warehouse"], key, diff)
        assert w["against"]["arrived"] == w["recorded"]["arrived"] > 0
    assert any(abs(w["against_minus_recorded"]["time_avg_queue"]) > 1e-6 for w in replays)
    # a twin from the recording: the preset's truth within the estimates' intervals
    twin = tmp_path / "twin.yaml"
    cal = subprocess.run([str(ROOT / "wms"), "calibrate", str(tmp_path), "-o", str(twin),
                          "--policy", "fcfs_fastest", "--json"], env=env,
                         capture_output=True, text=True, timeout=300)
    assert cal.returncode == 0, cal.stderr
    truth = {c.name: c for c in load_preset("paper")}
    for w, cfg in zip(json.loads(cal.stdout)["warehouses"], load_preset(twin)):
        real = truth[w["warehouse"]]
        for kind, rate in (("storage", real.rate_storage_per_min),
                           ("retrieval", real.rate_retrieval_per_min)):
            lo, hi = w["rates"][kind]["ci95"]
            assert lo <= rate <= hi, (w["warehouse"], kind, rate, lo, hi)
        assert cfg.fleet == real.fleet
        np.testing.assert_allclose(cfg.speeds_mps, real.speeds_mps, rtol=1e-4)
        np.testing.assert_allclose(cfg.pick_place_s, real.pick_place_s, atol=1e-3)
        for key in ("time_avg_queue", "mean_wait_s"):
            assert w["validation"][key]["recorded_within_range"], (w["warehouse"], key)


@pytest.mark.ros
def test_launch_exits_nonzero_when_a_node_dies(tmp_path):
    graph = tmp_path / "graph.yaml"
    graph.write_text(yaml.safe_dump({"nodes": [
        {"name": "wms_scheduler", "executable": "wms_scheduler", "namespace": "/warehouse_1",
         "params_file": str(ROOT / "config" / "paper.yaml")},
        # a bad value: this node exits 2 at start-up, so the graph must stop with exit 1
        {"name": "sim_warehouse", "executable": "sim_warehouse", "namespace": "/warehouse_1",
         "parameters": {"slot_s": -5.0}},
    ]}))
    p = subprocess.run([str(ROOT / "wms"), "launch", str(graph), "--out", str(tmp_path)],
                       env=graph_env(), capture_output=True, text=True, timeout=60)
    assert p.returncode == 1
    assert "sim_warehouse died (exit code 2)" in p.stderr
    assert "slot_s: -5.0" in (tmp_path / "logs" / "warehouse_1_sim_warehouse.log").read_text()


@pytest.mark.slow
def test_bad_preset_is_a_one_line_error():
    p = subprocess.run([str(ROOT / "wms"), "launch", "no_such_preset"], env=graph_env(),
                       capture_output=True, text=True, timeout=60)
    assert p.returncode == 2
    assert p.stderr.strip().count("\n") == 0 and "no_such_preset" in p.stderr
