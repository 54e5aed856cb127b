"""Untrusted input on the lockstep topics (issue 10, findings 1 and 7, and their fuzzing).

Any peer on the domain can publish on `report` and `assignments`. A malformed message is
refused at conversion (ros_adapters.convert.BadMessage, one line naming the field), logged
once, counted, and the node goes on; the sim keeps the first decision of a slot and refuses
any other; the WMS refuses a report the sim cannot have sent; both count the publishers of
the lockstep topics. Pure tests first, then the nodes over ROS.
"""

from __future__ import annotations

import copy
import math
import re

import pytest
from graph_util import graph_env, node_command, probe_node, spin_until, start, stop
from hypothesis import HealthCheck, Phase, given, settings
from hypothesis import strategies as st

from ros_adapters import convert, qos
from sim_warehouse.config import load_preset
from sim_warehouse.world import MAX_REASONS, MAX_WAITING, Assignment, SimWorld
from wms_scheduler.policies import make_policy
from wms_scheduler.reward import RewardConfig
from wms_scheduler.scheduler import Scheduler

CFG = load_preset("paper")[0]
CAP = 64   # the pure tests' bound on waiting tasks, so an oversized list stays cheap


def _scheduler() -> Scheduler:
    return Scheduler(CFG, make_policy("nearest", CFG.layout, 0), RewardConfig())


def _busy_world(slots: int = 40) -> tuple[SimWorld, Scheduler]:
    """A world some slots in, decided by the WMS's core: robots busy, tasks waiting."""
    world, scheduler = SimWorld(CFG), _scheduler()
    for _ in range(slots):
        decision, _ = scheduler.decide(world.report())
        world.apply(decision.slot, decision.assignments)
    return world, scheduler


def _base_messages():
    """A world, its genuine report with every list filled, and a genuine decision for it."""
    world, scheduler = _busy_world()
    while True:
        r = world.report()
        decision, _ = _scheduler().decide(r)
        if (len(r.arrivals.task_id) and len(r.completions.task_id) and r.rejection_reasons
                and decision.assignments):
            break
        decision, _ = scheduler.decide(r)
        # one refused assignment a slot, so the next report carries a reason
        world.apply(decision.slot, decision.assignments + [Assignment(99, 1, 1)])
    assert 0 < len(r.waiting.task_id) < CAP
    return (world, convert.report_to_msg(r, CFG.name),
            convert.assignments_to_msg(r.slot, CFG.warehouse_id, r.now_s, decision.assignments))


# Hypothesis: every field at the extremes of its type, NaN/Inf, empty and oversized lists --
FLOATS = st.sampled_from([math.nan, math.inf, -math.inf, -0.0, -1.0, 1e-45, 3.4028234e38,
                          -3.4028234e38]) | st.floats(width=32)
STRINGS = st.sampled_from(["", "x" * 10_000, "\x00\u00e9\U0001f600"]) | st.text(max_size=20)


def _integers(ros_type: str):
    """Values of an integer field: the edges of its type, and anything between."""
    bits = int(ros_type.removeprefix("u").removeprefix("int"))
    lo, hi = (0, 2**bits - 1) if ros_type.startswith("u") else (-2**(bits - 1), 2**(bits - 1) - 1)
    edges = [v for v in (lo, lo + 1, -1, 0, 1, hi // 2, hi // 2 + 1, hi - 1, hi) if lo <= v <= hi]
    return st.sampled_from(edges) | st.integers(lo, hi)


def _oversized(field: str, cap: int) -> int:
    return {"waiting": cap, "arrivals": cap, "rejection_reasons": MAX_REASONS}.get(
        field, CFG.n_robots) + 1   # robots, completions, assignments: one a robot


def _mutate(draw, msg, cap: int) -> None:
    """Set one field somewhere in msg (recursively) to an extreme value."""
    fields = type(msg).get_fields_and_field_types()
    name = draw(st.sampled_from(sorted(fields)))
    kind = fields[name]
    value = getattr(msg, name)
    if kind.startswith("sequence<"):
        how = draw(st.sampled_from(["empty", "oversized", "one"] if len(value) else ["empty"]))
        if how == "empty":
            setattr(msg, name, [])
        elif how == "oversized":
            n = _oversized(name, cap)
            setattr(msg, name, [copy.copy(value[i % len(value)]) for i in range(n)])
        else:
            i = draw(st.integers(0, len(value) - 1))
            if "/" in kind:
                _mutate(draw, value[i], cap)
            else:
                value[i] = draw(STRINGS)
    elif "/" in kind:
        _mutate(draw, value, cap)
    elif kind == "string":
        setattr(msg, name, draw(STRINGS))
    elif kind in ("float", "double"):
        setattr(msg, name, draw(FLOATS))
    else:
        setattr(msg, name, draw(_integers(kind)))


@st.composite
def mutated(draw, base, cap: int = CAP):
    msg = copy.deepcopy(base)
    for _ in range(draw(st.integers(1, 3))):
        _mutate(draw, msg, cap)
    return msg


BASE_WORLD, BASE_REPORT, BASE_DECISION = _base_messages()


@given(mutated(BASE_REPORT))
@settings(max_examples=300, deadline=None)
def test_a_report_converts_to_a_decidable_report_or_the_one_refusal(msg):
    try:
        report = convert.msg_to_report(msg, CFG, max_waiting=CAP)
    except convert.BadMessage as e:
        assert "\n" not in str(e) and str(e).startswith(e.code.split(".")[0])
        return
    # what passed the converter the WMS's core takes without an exception
    _scheduler().decide(report)


@given(mutated(BASE_DECISION))
@settings(max_examples=200, deadline=None)
def test_an_assignment_array_converts_to_a_decision_or_the_one_refusal(msg):
    world = copy.deepcopy(BASE_WORLD)
    try:
        assignments = convert.msg_to_assignments(msg, CFG)
    except convert.BadMessage as e:
        assert "\n" not in str(e)
        return
    world.apply(msg.slot, assignments)   # the world refuses what does not hold, no exception


@pytest.mark.parametrize("field, value, code", [
    # the three reports that crashed the WMS (issue 10, finding 1)
    ("kind", 7, "waiting.kind"),
    ("task_id", 2**64 - 1, "waiting.task_id"),
    ("block_row", 65535, "waiting.block_row"),
])
def test_the_reports_that_crashed_the_wms_are_refused_naming_the_field(field, value, code):
    msg = copy.deepcopy(BASE_REPORT)
    setattr(msg.waiting[0], field, value)
    with pytest.raises(convert.BadMessage) as refused:
        convert.msg_to_report(msg, CFG)
    assert refused.value.code == code and f"waiting[0].{field}: {value}: " in str(refused.value)


def test_out_of_range_values_are_refused():
    def refused(change) -> str:
        msg = copy.deepcopy(BASE_REPORT)
        change(msg)
        with pytest.raises(convert.BadMessage) as e:
            convert.msg_to_report(msg, CFG)
        return e.value.code

    assert refused(lambda m: setattr(m.robots[2], "speed_mps", math.nan)) == "robots.speed_mps"
    assert refused(lambda m: setattr(m.robots[2], "remaining_s", math.inf)) == "robots.remaining_s"
    assert refused(lambda m: setattr(m.completions[0], "wait_s", -1.0)) == "completions.wait_s"
    assert refused(lambda m: setattr(m.completions[0], "robot_id", 10)) == "completions.robot_id"
    assert refused(lambda m: setattr(m, "robots", m.robots[:-1])) == "robots"
    assert refused(lambda m: setattr(m, "waiting", m.waiting * (MAX_WAITING + 1))) == "waiting"
    assert refused(lambda m: setattr(m.header.stamp, "nanosec", 10**9)) == "header.stamp.nanosec"
    assert refused(lambda m: setattr(m, "warehouse_id", 2)) == "warehouse_id"
    msg = copy.deepcopy(BASE_DECISION)
    msg.assignments = msg.assignments[:1] * (CFG.n_robots + 1)
    with pytest.raises(convert.BadMessage, match=r"^assignments: 11: too many entries"):
        convert.msg_to_assignments(msg, CFG)


def test_the_sim_keeps_the_first_decision_of_a_slot_and_refuses_every_other():
    """Realtime mode collects a slot's decisions until its end: a second one used to
    replace the first silently."""
    world, scheduler = copy.deepcopy(BASE_WORLD), _scheduler()   # a slot with work to give
    decision, _ = scheduler.decide(world.report())
    slot, rejected, refused = world.slot, world.rejected_total, world.refused_decisions
    assert decision.assignments
    assert world.offer(slot, decision.assignments) == []
    second = world.offer(slot, [])              # an impostor's all-idle decision
    early = world.offer(slot + 1, decision.assignments)
    assert [r.code for r in second + early] == ["second_decision", "wrong_slot"]
    assert world.finish() == []                 # the first decision ran
    report = world.report()
    assert report.refused_decisions - refused == 2
    assert report.rejected_total - rejected == len(decision.assignments)   # the early one's
    busy = dict(zip(report.robots.task_id.tolist(), report.robots.busy.tolist()))
    done = set(report.completions.task_id.tolist())
    assert all(busy.get(a.task_id) or a.task_id in done for a in decision.assignments)


def test_the_wms_refuses_reports_the_sim_cannot_have_sent():
    world, scheduler = copy.deepcopy(BASE_WORLD), _scheduler()   # a slot with work to give
    genuine = world.report()
    decision, _ = scheduler.decide(genuine)
    assert decision.assignments
    # a different report for the slot just decided is not a duplicate of it
    refused, notes = scheduler.decide(genuine._replace(rejection_reasons=["forged"]))
    assert refused is None and notes[0][0] == "conflict"
    assert scheduler.decide(genuine)[0] == decision       # an equal one is a duplicate
    # the slot's report again, as a spoof of the next slot: it contradicts our decision
    spoof = genuine._replace(slot=genuine.slot + 1)
    refused, notes = scheduler.decide(spoof)
    assert refused is None and notes[0][0] == "contradiction"
    # far ahead: out of sequence, the sim's counters do not account for the skipped slots
    refused, notes = scheduler.decide(genuine._replace(slot=genuine.slot + 10**6))
    assert refused is None and notes[0][0] == "out_of_sequence"
    # the genuine next report is decided as if nothing had come between
    world.apply(decision.slot, decision.assignments)
    nxt, notes = scheduler.decide(world.report())
    assert nxt is not None and nxt.slot == genuine.slot + 1 and notes == []
    assert world.apply(nxt.slot, nxt.assignments) == []


def test_the_wms_follows_the_sim_over_a_real_gap():
    world, scheduler = _busy_world()
    for _ in range(3):     # the WMS saw none of these: the sim ran them idle, missed
        world.skip()
    decision, notes = scheduler.decide(world.report())
    assert decision is not None and notes[0][0] == "gap"
    # a jump no missed slot explains is held back once; the report continuing it is adopted
    world.apply(decision.slot, decision.assignments)
    jumped = world.report()._replace(slot=decision.slot + 6)
    assert scheduler.decide(jumped)[0] is None
    world.skip()
    then, notes = scheduler.decide(world.report()._replace(slot=jumped.slot + 1))
    assert then is not None and then.slot == jumped.slot + 1 and notes[0][0] == "gap"


# Over ROS ---------------------------------------------------------------------------
def _debug(cmd: list[str], node: str) -> list[str]:
    """The command with the node's own logger at debug level: OnceLogger logs the first of
    each kind as a warning and every later one at debug, so the log counts them all."""
    return cmd + ["--log-level", f"warehouse_1.{node}:=debug"]


PROBE = "probe"   # header.frame_id of what the probe injects (no node reads frame_id)


class Graph:
    """Sim + WMS (heuristic, lockstep) on their own domain; the probe reads what they
    publish (not what it injects itself) and injects through publishers made on demand."""

    def __init__(self, tmp_path, node, executor, env, **sim_params):
        from wms_msgs.msg import AssignmentArray, WarehouseReport

        self.node, self.executor, self.tmp_path = node, executor, tmp_path
        self.reports: dict[int, object] = {}
        self.decisions: dict[int, object] = {}

        def keep(into: dict):
            def first_of_slot(m) -> None:
                if m.header.frame_id != PROBE:
                    into.setdefault(m.slot, m)
            return first_of_slot

        node.create_subscription(WarehouseReport, "/warehouse_1/report", keep(self.reports),
                                 qos.SLOT_TOPICS)
        node.create_subscription(AssignmentArray, "/warehouse_1/assignments",
                                 keep(self.decisions), qos.SLOT_TOPICS)
        self.wms = start(_debug(node_command("wms_scheduler", policy="nearest"),
                                "wms_scheduler"), env, tmp_path / "wms.log")
        self.sim = start(_debug(node_command("sim_warehouse", **sim_params), "sim_warehouse"),
                         env, tmp_path / "sim.log")

    def last(self):
        return self.reports[max(self.reports)]

    def run_until(self, slot: int, timeout: float = 60) -> None:
        """Until the probe has seen the report of `slot` and a decision: a heuristic WMS
        starts in under a second, so the first slots may pass before the probe's reader of
        the decisions has matched (the reports' did)."""
        assert spin_until(self.executor, lambda: self.reports and self.decisions
                          and max(self.reports) >= slot, timeout), self.log("sim")[-3000:]

    def publisher(self, msg_type, topic: str):
        """A second publisher on a lockstep topic; publish(msg) marks msg as the probe's."""
        pub = self.node.create_publisher(msg_type, topic, qos.SLOT_TOPICS)
        # matched with the node that reads the topic and with our own reader
        assert spin_until(self.executor, lambda: pub.get_subscription_count() >= 2, 20)

        def publish(msg) -> None:
            msg.header.frame_id = PROBE
            pub.publish(msg)

        return publish

    def alive(self) -> bool:
        return self.wms.poll() is None and self.sim.poll() is None

    def log(self, which: str) -> str:
        return (self.tmp_path / f"{which}.log").read_text()


@pytest.mark.ros
@pytest.mark.slow
def test_reports_that_crashed_the_wms_are_refused_and_the_slots_go_on(tmp_path):
    from wms_msgs.msg import TaskArrival, WarehouseReport

    env = graph_env()
    with probe_node(env) as (node, executor):
        g = Graph(tmp_path, node, executor, env, lockstep_timeout_s=5.0)
        try:
            g.run_until(20)
            inject = g.publisher(WarehouseReport, "/warehouse_1/report")
            bad = []
            for field, value in (("kind", 7), ("task_id", 2**64 - 1), ("block_row", 65535)):
                msg = copy.deepcopy(g.last())
                msg.slot += 10**6    # never a duplicate of the last decided slot
                task = TaskArrival(task_id=10**9, kind=1, block_row=1, block_col=1)
                setattr(task, field, value)
                msg.waiting.append(task)
                bad += [msg, msg]    # twice each: logged once, counted twice
            for msg in bad:
                inject(msg)
            sent_at = max(g.reports)
            g.run_until(sent_at + 200)
            assert g.alive()
        finally:
            stop(g.sim, g.wms)
    assert g.last().missed_slots == 0
    log = g.log("wms")
    for text in ("].kind: 7: ", "].task_id: 18446744073709551615: ", "].block_row: 65535: "):
        warned = [line for line in log.splitlines() if "[WARN]" in line and text in line]
        counted = [line for line in log.splitlines() if text in line]
        assert len(warned) == 1 and len(counted) == 2, log[-3000:]
        assert "malformed report refused: waiting[" in warned[0]


@pytest.mark.ros
@pytest.mark.slow
def test_an_injected_decision_and_a_spoofed_report_are_detected_and_counted(tmp_path):
    from wms_msgs.msg import AssignmentArray, WarehouseReport

    env = graph_env()
    with probe_node(env) as (node, executor):
        g = Graph(tmp_path, node, executor, env, lockstep_timeout_s=5.0)
        try:
            g.run_until(20)
            inject_decision = g.publisher(AssignmentArray, "/warehouse_1/assignments")
            inject_report = g.publisher(WarehouseReport, "/warehouse_1/report")
            # a second decision for a slot the WMS decided: every robot idle
            inject_decision(AssignmentArray(slot=max(g.decisions), warehouse_id=1))
            # a report for a slot far ahead, a copy of the last one
            spoof = copy.deepcopy(g.last())
            spoof.slot += 10**6
            inject_report(spoof)
            g.run_until(max(g.reports) + 200)
            assert g.alive()
        finally:
            stop(g.sim, g.wms)
    assert spoof.slot not in g.decisions           # the WMS did not answer the spoof
    # every genuine decision ran: the WMS's mirror agreed with every report that followed
    wms_log = g.log("wms")
    assert "resync" not in wms_log and "contradicts" not in wms_log
    assert wms_log.count(f"report for slot {spoof.slot} refused: out of sequence") == 1
    last = g.last()
    assert last.missed_slots == 0 and last.rejected_assignments == 0
    assert last.refused_decisions >= 1             # the injected decision, refused whole
    assert last.extra_publisher_slots > 0          # both topics had two publishers
    assert "2 publishers on /warehouse_1/report" in wms_log
    sim_log = g.log("sim")
    warned = [line for line in sim_log.splitlines() if "[WARN]" in line]
    assert sum("2 publishers on /warehouse_1/assignments" in line for line in warned) == 1
    assert sum("2 publishers on /warehouse_1/report" in line for line in warned) == 1


def _generated(strategy, n: int) -> list:
    """n examples as hypothesis generates them (the first is the simplest, the rest vary),
    so one graph takes them all."""
    out: list = []

    @given(strategy)
    @settings(max_examples=n, phases=[Phase.generate], database=None, deadline=None,
              suppress_health_check=list(HealthCheck))
    def collect(msg) -> None:
        out.append(msg)

    collect()
    return out


@pytest.mark.ros
@pytest.mark.slow
def test_fuzzed_lockstep_messages_stop_no_node_and_every_bad_one_is_counted(tmp_path):
    from wms_msgs.msg import AssignmentArray, WarehouseReport

    reports = _generated(mutated(BASE_REPORT, MAX_WAITING), 80)
    decisions = _generated(mutated(BASE_DECISION), 80)

    def malformed(convert_one, msgs) -> int:
        bad = 0
        for m in msgs:
            try:
                convert_one(m, CFG)
            except convert.BadMessage:
                bad += 1
        return bad

    bad_reports = malformed(convert.msg_to_report, reports)
    bad_decisions = malformed(convert.msg_to_assignments, decisions)
    # the fuzz does reach the checks (about half of each are malformed)
    assert bad_reports > 20 and bad_decisions > 20, (bad_reports, bad_decisions)
    env = graph_env()
    with probe_node(env) as (node, executor):
        g = Graph(tmp_path, node, executor, env, lockstep_timeout_s=0.5)
        try:
            g.run_until(20)
            inject_report = g.publisher(WarehouseReport, "/warehouse_1/report")
            inject_decision = g.publisher(AssignmentArray, "/warehouse_1/assignments")
            for r, d in zip(reports, decisions):
                inject_report(r)
                inject_decision(d)
                executor.spin_once(timeout_sec=0.005)
            g.run_until(max(g.reports) + 100)
            assert g.alive()
        finally:
            stop(g.sim, g.wms)
    wms_counted = len(re.findall(r"malformed report refused: ", g.log("wms")))
    sim_counted = len(re.findall(r"malformed AssignmentArray refused: ", g.log("sim")))
    assert (wms_counted, sim_counted) == (bad_reports, bad_decisions)
    assert g.last().refused_decisions >= bad_decisions
