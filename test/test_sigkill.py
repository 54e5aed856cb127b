"""SIGKILL of a node mid-run, then a restart: what the README ("When a node dies") says.

- A WMS killed and started again (mode act, or learn: from its checkpoint) takes up the
  slots where the sim is; the sim ran the slots without it idle, and its books stay
  exact: every task that arrived is waiting, in service or completed, once.
- A sim killed and started again begins a new warehouse at slot 0 (it keeps no state);
  the WMS that kept running schedules it as it would a fresh one.
fed_server and the recorder: test_fed_node.py (it resumes at the same round from its
checkpoint, going on with the warehouses that answered by the deadline) and
test_recording.py (./wms recover).
"""

from __future__ import annotations

import numpy as np
import pytest
from graph_util import graph_env, node_command, probe_node, spin_until, start, stop

from ros_adapters import qos
from sim_warehouse.config import load_preset
from wms_scheduler.policies import make_policy
from wms_scheduler.ppo import PPOConfig
from wms_scheduler.runner import run_policy
from wms_scheduler.trainer import WarehouseLearner

CFG = load_preset("paper")[0]
ROLLOUT = 16

pytestmark = [pytest.mark.ros, pytest.mark.slow]


def assert_books_exact(reports: list) -> None:
    """The sim's accounting over one run of reports (every slot from 0): at each slot every
    task that has arrived is waiting, in service or completed, and in one place only."""
    assert [r.slot for r in reports] == list(range(len(reports))), "a report is missing"
    arrived: set[int] = set()
    completed: set[int] = set()
    for r in reports:
        new = [a.task_id for a in r.arrivals]
        assert len(set(new)) == len(new) and not arrived & set(new), f"slot {r.slot}"
        arrived |= set(new)
        done = [c.task_id for c in r.completions]
        assert len(set(done)) == len(done) and not completed & set(done), (
            f"slot {r.slot}: completed again")
        completed |= set(done)
        where = [t.task_id for t in r.waiting]
        where += [b.task_id for b in r.robots if b.state == b.STATE_BUSY]
        places = where + sorted(completed)
        assert len(places) == len(set(places)), f"slot {r.slot}: a task in two places"
        assert set(places) == arrived, f"slot {r.slot}: lost {arrived - set(places)}"
    assert completed  # the run did serve tasks


class Probe:
    """The run as the sim and the WMS publish it: reports and queue states in arrival order
    (the probe also reads assignments, so the nodes wait for it as for a recorder)."""

    def __init__(self, node):
        from wms_msgs.msg import AssignmentArray, QueueState, WarehouseReport

        self.reports: list = []
        self.queue: list = []
        node.create_subscription(WarehouseReport, "/warehouse_1/report", self.reports.append,
                                 qos.SLOT_TOPICS)
        node.create_subscription(QueueState, "/warehouse_1/queue", self.queue.append,
                                 qos.SLOT_TOPICS)
        node.create_subscription(AssignmentArray, "/warehouse_1/assignments", lambda m: None,
                                 qos.SLOT_TOPICS)


def runs(msgs: list) -> list[list]:
    """Messages split where the slot goes back: one list per run of the sim."""
    out: list[list] = []
    for m in msgs:
        if not out or m.slot < out[-1][-1].slot:
            out.append([])
        out[-1].append(m)
    return out


def kill(proc) -> None:
    proc.kill()
    assert proc.wait(10) == -9


@pytest.mark.parametrize("mode", ["act", "learn"])
def test_a_sigkilled_wms_restarts_and_the_sim_serves_every_task_once(tmp_path, mode):
    slots = 240
    ckpt = tmp_path / "w1.ckpt"
    if mode == "act":
        WarehouseLearner.create(CFG, 1, 0, PPOConfig(rollout_steps=ROLLOUT)).save(ckpt)
    wms_cmd = node_command("wms_scheduler", policy="ppo", mode=mode, checkpoint=str(ckpt),
                           wait_for_recorder=True, ppo__rollout_steps=ROLLOUT,
                           ppo__update_epochs=1)
    env = graph_env()
    with probe_node(env) as (node, executor):
        probe = Probe(node)
        wms = start(wms_cmd, env, tmp_path / "wms.log")
        # while no WMS answers, a slot runs idle after 1 s. No max_slots: at its end the
        # sim would wait for the dead WMS's reader to acknowledge (until its DDS lease ends)
        sim = start(node_command("sim_warehouse", wait_for_recorder=True,
                                 lockstep_timeout_s=1.0), env, tmp_path / "sim.log")
        try:
            # learn: the checkpoint of update 2 is written before slot 32's queue state
            assert spin_until(executor, lambda: len(probe.queue) > 2 * ROLLOUT + 8,
                              timeout=60), (tmp_path / "wms.log").read_text()[-3000:]
            kill(wms)
            killed_after = probe.queue[-1].slot
            wms = start(wms_cmd, env, tmp_path / "again.log")
            assert spin_until(executor, lambda: probe.queue[-1].slot >= slots, timeout=90), (
                (tmp_path / "again.log").read_text()[-3000:])
        finally:
            stop(sim, wms)
    assert_books_exact(probe.reports)
    # the restarted WMS took the slots up: the sim missed few of the slots since the kill
    last, at_kill = probe.reports[-1], probe.reports[killed_after]
    assert last.missed_slots - at_kill.missed_slots < (last.slot - killed_after) / 4
    log = (tmp_path / "again.log").read_text()
    if mode == "learn":
        resumed = int(log.split("resuming from", 1)[1].split(" after ", 1)[1].split()[0])
        assert resumed >= 2, log[-2000:]
        assert f"update {resumed + 1}:" in log, log[-2000:]  # learning went on from there


def test_a_sigkilled_sim_restarts_at_slot_0_and_the_wms_schedules_it_afresh(tmp_path):
    policy, slots = "nearest", 150
    sim_cmd = node_command("sim_warehouse", max_slots=slots, wait_for_recorder=True,
                           lockstep_timeout_s=5.0)
    env = graph_env()
    with probe_node(env) as (node, executor):
        probe = Probe(node)
        wms = start(node_command("wms_scheduler", policy=policy, wait_for_recorder=True), env,
                    tmp_path / "wms.log")
        sim = start(sim_cmd, env, tmp_path / "sim.log")
        try:
            assert spin_until(executor, lambda: len(probe.queue) > 40, timeout=60), (
                (tmp_path / "sim.log").read_text()[-3000:])
            kill(sim)
            sim = start(sim_cmd, env, tmp_path / "again.log")
            assert spin_until(executor, lambda: len(runs(probe.queue)) == 2
                              and probe.queue[-1].slot == slots - 1, timeout=60), (
                (tmp_path / "again.log").read_text()[-3000:])
            assert sim.wait(30) == 0
        finally:
            stop(sim, wms)
    first, second = runs(probe.reports)
    assert_books_exact(first)
    assert_books_exact(second)  # from slot 0: a new warehouse
    assert second[-1].missed_slots == 0 and second[-1].rejected_assignments == 0
    # the WMS that kept running schedules the new run as a fresh graph does (test_nodes)
    queue = runs(probe.queue)[1]
    _, records = run_policy([CFG], make_policy(policy, CFG.layout, CFG.seed), slots,
                            seed=CFG.seed, keep_records=True)
    ros = [(q.queue_storage, q.queue_retrieval, q.dispatched_storage, q.dispatched_retrieval,
            q.reward, q.episode, q.mean_queue) for q in queue]
    sums = np.cumsum([r.queue_after[0].sum() for r in records])
    ref = [(*map(int, r.queue_after[0]), *map(int, r.dispatched[0]), float(r.reward[0]), 0,
            sums[t] / (t + 1)) for t, r in enumerate(records)]
    assert [q.slot for q in queue] == list(range(slots))
    np.testing.assert_allclose(np.array(ros, float), np.array(ref, float), rtol=0, atol=1e-9)
