"""Exit codes as the launcher documents them: bad input is exit 2 with one line naming the
file and the problem (never a traceback), a run that completes its slots is exit 0, every
time (issue 10, items 6 and 8)."""

from __future__ import annotations

import subprocess

import pytest
import yaml
from graph_util import ROOT, graph_env

MALFORMED = "/**:\n  ros__parameters: {slot_s: [5.0,\n"
NOT_UTF8 = "/**:\n  ros__parameters: {slot_s: 5.0}  # caf\xe9\n".encode("latin-1")


def wms(*args: str, timeout: float = 120) -> subprocess.CompletedProcess:
    return subprocess.run([str(ROOT / "wms"), *args], env=graph_env(), capture_output=True,
                          text=True, timeout=timeout)


def assert_one_line_exit_2(p: subprocess.CompletedProcess, *names: str) -> None:
    assert p.returncode == 2, p.stderr
    assert len(p.stderr.splitlines()) == 1, p.stderr
    assert all(name in p.stderr for name in names), p.stderr


def _bad_file(tmp_path, content) -> str:
    f = tmp_path / "bad.yaml"
    if isinstance(content, bytes):
        f.write_bytes(content)
    else:
        f.write_text(content)
    return str(f)


@pytest.mark.slow
@pytest.mark.parametrize("content", [MALFORMED, NOT_UTF8], ids=["malformed", "not_utf8"])
@pytest.mark.parametrize("command", ["analyze", "launch"])
def test_a_bad_preset_file_is_exit_2_with_one_line(tmp_path, command, content):
    preset = _bad_file(tmp_path, content)
    args = ["--preset", preset] if command == "analyze" else [preset, "--out", str(tmp_path)]
    assert_one_line_exit_2(wms(command, *args), preset)


@pytest.mark.ros
@pytest.mark.slow
def test_a_node_with_a_malformed_params_file_is_exit_2_with_one_line(tmp_path):
    params = _bad_file(tmp_path, MALFORMED)
    p = wms("run", "fed_wms", "sim_warehouse", "--ros-args", "--params-file", params)
    assert_one_line_exit_2(p, params, "sim_warehouse")


@pytest.mark.ros
@pytest.mark.slow
@pytest.mark.parametrize("key, value", [("max_speed_mps", -1.5), ("reward.kind", "bogus")])
def test_launch_refuses_a_bad_preset_value_before_any_node_starts(tmp_path, key, value):
    """A value that one node would refuse (the sim and WMS its warehouse's, the WMS its
    reward) stops the launch before any node starts: no node log is written."""
    doc = yaml.safe_load((ROOT / "config" / "paper.yaml").read_text())
    section, name = "/warehouse_2/**", key.split(".")
    params = doc[section]["ros__parameters"]
    for part in name[:-1]:
        params = params.setdefault(part, {})
    params[name[-1]] = value
    preset = tmp_path / "bad_value.yaml"
    preset.write_text(yaml.safe_dump(doc))
    p = wms("launch", str(preset), "--slots", "5", "--no-record", "--out", str(tmp_path / "run"))
    assert_one_line_exit_2(p, str(preset), key, repr(value), "warehouse_2")
    assert not (tmp_path / "run" / "logs").exists()


@pytest.mark.ros
def test_run_node_exits_0_when_rclpys_signal_thread_shuts_down_first(monkeypatch):
    """On Ctrl-C rclpy's signal handler shuts the context down from a thread of its own.
    When that lands between try_shutdown's ok() check and its rcl_shutdown (once in seven
    FL launches), rcl raised "rcl_shutdown already called" out of run_node: exit 1 after a
    clean run. Here the other thread's shutdown lands there every time."""
    import rclpy
    from rclpy.signals import uninstall_signal_handlers

    from ros_adapters.node_main import run_node

    env = graph_env()
    for var in ("ROS_DOMAIN_ID", "ROS_AUTOMATIC_DISCOVERY_RANGE"):
        monkeypatch.setenv(var, env[var])

    class ShutDownAfterTheCheck:
        """The context's rcl handle; the first ok() that finds it up shuts it down before
        answering, as the signal thread would right after the check."""

        def __init__(self, handle):
            self.handle, self.raced = handle, False

        def __enter__(self):
            return self.handle.__enter__()

        def __exit__(self, *exc):
            return self.handle.__exit__(*exc)

        def __getattr__(self, name):
            return getattr(self.handle, name)

        def ok(self):
            up = self.handle.ok()
            if up and not self.raced:
                self.raced = True
                self.handle.shutdown()
            return up

    def body():
        context = rclpy.get_default_context()
        context._Context__context = ShutDownAfterTheCheck(context.handle)
        raise KeyboardInterrupt   # the supervisor's SIGINT once the slots are done

    try:
        assert run_node("wms_scheduler", body, args=[]) == 0
        assert not rclpy.ok()
    finally:
        uninstall_signal_handlers()


def _two_small_warehouses(tmp_path):
    """config/small.yaml with a second warehouse: the smallest graph that federates."""
    doc = yaml.safe_load((ROOT / "config" / "small.yaml").read_text())
    own = doc["/warehouse_1/**"]["ros__parameters"]
    doc["/warehouse_2/**"] = {"ros__parameters": {**own, "warehouse_id": 2, "seed": 2}}
    preset = tmp_path / "two_small.yaml"
    preset.write_text(yaml.safe_dump(doc))
    return preset


@pytest.mark.ros
@pytest.mark.slow
def test_a_federated_launch_that_completes_its_slots_exits_0_every_time(tmp_path):
    """Three short FL launches (two warehouses, a PPO update each, a FedAvg round): every
    one exits 0 and aggregated its round. One in seven of the paper's exited 1 when a WMS's
    shutdown raced rclpy's signal thread; the race itself is tested deterministically
    above, and a WMS's stop at the barrier in test_fl_graph, so three launches suffice."""
    preset = _two_small_warehouses(tmp_path)
    failed = {}
    for run in range(3):
        out = tmp_path / f"run_{run}"
        p = wms("launch", str(preset), "--mode", "fl", "--slots", "8", "--rollout-steps", "4",
                "--no-record", "--out", str(out), timeout=180)
        logs = {f.name: f.read_text() for f in (out / "logs").glob("*.log")}
        if p.returncode != 0 or "global version 1" not in logs["fed_server.log"]:
            failed[run] = (p.returncode, p.stderr, {k: v[-800:] for k, v in logs.items()})
    assert not failed, failed


@pytest.mark.ros
@pytest.mark.parametrize("sig", [2, 15], ids=["SIGINT", "SIGTERM"])
def test_a_wms_waiting_for_its_readers_exits_0_at_once_on_a_stop_signal(tmp_path, sig):
    """rclpy's handlers only shut the context down (no KeyboardInterrupt in Python), so a
    WMS waiting for the recorder it was told to wait for (startup_timeout_s, 60 s) once
    outlasted Ctrl-C, and a test that stopped it left it running."""
    import time

    from graph_util import node_command, start, stop

    env = graph_env()
    wms = start(node_command("wms_scheduler", policy="nearest", wait_for_recorder=True),
                env, tmp_path / "wms.log")
    sim = start(node_command("sim_warehouse", max_slots=5), env, tmp_path / "sim.log")
    log = tmp_path / "wms.log"
    try:
        end = time.monotonic() + 60
        while "waiting for the readers" not in log.read_text():
            assert time.monotonic() < end and wms.poll() is None, log.read_text()[-2000:]
            time.sleep(0.1)
        wms.send_signal(sig)
        try:
            rc = wms.wait(10)
        except subprocess.TimeoutExpired:
            rc = None
        assert rc == 0, (rc, log.read_text()[-2000:])
    finally:
        stop(sim, wms)
