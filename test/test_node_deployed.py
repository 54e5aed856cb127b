"""The committed heavy-load model in the WMS node's act mode: its decisions over ROS equal
the in-process evaluation's, slot for slot, for one episode (the deployed policy, the same
in both: wms_scheduler.acting)."""

from __future__ import annotations

import numpy as np
import pytest
from graph_util import ROOT, graph_env, node_command, probe_node, spin_until, start, stop

from ros_adapters import qos
from sim_warehouse.config import load_preset
from wms_scheduler.policy_spec import resolve
from wms_scheduler.runner import run_policy

pytestmark = pytest.mark.ros

MODEL = ROOT / "docs" / "results" / "model" / "paper_heavy.npz"
HEAVY = str(ROOT / "config" / "paper_heavy.yaml")


def test_the_committed_model_decides_over_ros_as_in_process(tmp_path):
    from wms_msgs.msg import AssignmentArray, QueueState, WarehouseReport

    cfg = load_preset("paper_heavy")[0]
    slots = cfg.episode_slots
    (policy,), _ = resolve(str(MODEL), [cfg])          # deployed, as the node acts
    _, records = run_policy([cfg], policy, slots, seed=cfg.seed, keep_records=True)
    env = graph_env()
    queue: dict[int, QueueState] = {}
    with probe_node(env) as (node, executor):
        node.create_subscription(QueueState, "/warehouse_1/queue",
                                 lambda m: queue.setdefault(m.slot, m), qos.SLOT_TOPICS)
        # the nodes wait for a reader on each topic (wait_for_recorder): no slot is missed
        node.create_subscription(WarehouseReport, "/warehouse_1/report", lambda m: None,
                                 qos.SLOT_TOPICS)
        node.create_subscription(AssignmentArray, "/warehouse_1/assignments", lambda m: None,
                                 qos.SLOT_TOPICS)
        wms = start(node_command("wms_scheduler", params_file=HEAVY, policy="ppo", mode="act",
                                 checkpoint=str(MODEL), wait_for_recorder=True), env,
                    tmp_path / "wms.log")
        sim = start(node_command("sim_warehouse", params_file=HEAVY, max_slots=slots,
                                 wait_for_recorder=True, lockstep_timeout_s=30.0), env,
                    tmp_path / "sim.log")
        try:
            assert spin_until(executor, lambda: len(queue) >= slots, timeout=240), (
                (tmp_path / "wms.log").read_text()[-3000:])
            assert sim.wait(30) == 0
        finally:
            stop(sim, wms)
    ros = np.array([[queue[t].queue_storage, queue[t].queue_retrieval,
                     queue[t].dispatched_storage, queue[t].dispatched_retrieval]
                    for t in range(slots)])
    inproc = np.array([[*r.queue_after[0], *r.dispatched[0]] for r in records])
    assert ros[:, 2:].sum() > 100                       # it schedules
    np.testing.assert_array_equal(ros, inproc)
