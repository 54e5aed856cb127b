"""The MCAP recording of a federated run is an audit trail: read back with
mcap-ros2-support's decoder, every local update and global model is authentic, and each
global model is exactly the aggregate of the recorded updates of its round."""

from __future__ import annotations

import subprocess

import numpy as np
import pytest
from graph_util import graph_env
from mcap_ros2.reader import read_ros2_messages

from fed_server.aggregation import aggregate
from fed_server.signing import load_allow_list, load_public_key
from fed_server.validation import check_authentic
from fed_server.weights import ModelWeights, TensorSpec
from wms_tools.launch import workspace

ROUNDS = 2
SLOTS = 256 * ROUNDS + 10   # updates (and rounds) at slots 256 and 512

# ./wms launch of a federated graph, recorded
pytestmark = pytest.mark.ros


def _weights(msg) -> ModelWeights:
    """A decoded (dynamic) ModelWeights message as the core's type."""
    return ModelWeights(sender=msg.sender, round=msg.round, sample_count=msg.sample_count,
                        architecture_id=msg.architecture_id,
                        tensors=tuple(TensorSpec(t.name, tuple(t.shape)) for t in msg.tensors),
                        data=np.asarray(msg.data, np.float32), digest=msg.digest,
                        key_id=msg.key_id, signature=bytes(msg.signature))


def test_the_recording_of_a_federated_run_is_an_audit_trail(tmp_path):
    out = tmp_path / "run"
    run = subprocess.run([str(workspace.ROOT / "wms"), "launch", "paper", "--mode", "fl",
                          "--slots", str(SLOTS), "--out", str(out)], env=graph_env(),
                         capture_output=True, text=True, timeout=300)
    assert run.returncode == 0, run.stderr[-3000:]
    local, glob = {}, []
    for m in read_ros2_messages(str(out / "recording.mcap"),
                                topics=["/fed/local_weights", "/fed/global_weights"]):
        w = _weights(m.ros_msg)
        if m.channel.topic == "/fed/global_weights":
            glob.append(w)
        else:
            local.setdefault(w.round, {})[w.sender] = w
    assert [g.round for g in glob] == list(range(ROUNDS + 1))   # v0, then one per round
    allowed = load_allow_list(out / "keys" / "allowed_keys")
    server = load_public_key(out / "keys" / "fed_server.pub")
    for g in glob:
        assert check_authentic(g, {server.key_id: server}) is None
    for n in range(ROUNDS):
        updates = [local[n][s] for s in sorted(local[n])]
        assert [u.sender for u in updates] == ["warehouse_1", "warehouse_2", "warehouse_3"]
        for u in updates:
            assert check_authentic(u, allowed) is None, u.sender
            assert u.sample_count == 256
        expected = aggregate([(u.arrays(), u.sample_count) for u in updates], "mean")
        got = glob[n + 1].arrays()
        for name, value in expected.items():
            np.testing.assert_array_equal(got[name], value, err_msg=f"round {n}: {name}")
    # ./wms report and info read the same story from the bag alone
    from wms_tools.recording import bag_report

    series = bag_report.series(out)
    fed = series["federation"]
    assert [v for _t, v in fed["globals"]] == [g.round for g in glob]
    assert sorted((r, s) for _t, s, r in fed["updates"]) == sorted(
        (n, s) for n, by in local.items() for s in by)
    assert bag_report.stragglers(fed) == {}   # every selected warehouse answered in time
    assert set(series["warehouses"]) == {"/warehouse_1", "/warehouse_2", "/warehouse_3"}
    report = subprocess.run([str(workspace.ROOT / "wms"), "report", str(out), "-o",
                             str(tmp_path / "plots")], capture_output=True, text=True,
                            timeout=120)
    assert report.returncode == 0, report.stderr
    assert sorted(p.name for p in (tmp_path / "plots").iterdir()) == [
        "queue.png", "rounds.png", "utilisation.png", "waiting.png"]
