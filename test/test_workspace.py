"""The launcher and the workspace: ./wms, setup, ros2-run-style lookup, runtime environment."""

from __future__ import annotations

import io
import json
import os
import subprocess
import sys
import textwrap
from contextlib import redirect_stderr
from pathlib import Path

import pytest

from wms_tools.cli import COMMANDS
from wms_tools.launch import workspace

ROOT = workspace.ROOT
WMS = str(ROOT / "wms")


def _bare_env() -> dict[str, str]:
    """The caller's environment without anything the launcher adds, as a user's shell has it."""
    env = dict(os.environ)
    for var in (
        workspace.LAUNCHER_GUARD,
        "VIRTUAL_ENV",
        "AMENT_PREFIX_PATH",
        "LD_LIBRARY_PATH",
        "PYTHONPATH",
        "ROS_AUTOMATIC_DISCOVERY_RANGE",
        "RMW_IMPLEMENTATION",
        "FASTRTPS_DEFAULT_PROFILES_FILE",
        "RMW_FASTRTPS_USE_QOS_FROM_XML",
    ):
        env.pop(var, None)
    venv_bin = str(workspace.VENV / "bin")
    env["PATH"] = os.pathsep.join(p for p in env.get("PATH", "").split(os.pathsep) if p != venv_bin)
    return env


def wms(*args: str, env: dict[str, str] | None = None) -> subprocess.CompletedProcess:
    return subprocess.run(
        [WMS, *args], cwd=ROOT, env=env, capture_output=True, text=True, timeout=120
    )


@pytest.mark.slow
def test_help_lists_every_subcommand():
    out = wms("--help", env=_bare_env())
    assert out.returncode == 0, out.stderr
    for name in COMMANDS:
        assert f"\n  {name} " in out.stdout, name
    # every listed command has its module, and every module is listed
    cli = workspace.ROOT / "wms_tools" / "cli"
    modules = {f.stem for f in cli.glob("*.py")} - {"__init__", "common"}
    assert set(COMMANDS) == modules
    assert {"setup", "test", "demo", "run", "launch", "analyze", "bench"} <= modules


@pytest.mark.parametrize("argv", [[], ["no_such_command"], ["--no-such-option"]])
@pytest.mark.slow
def test_bad_usage_exits_2(argv):
    out = wms(*argv, env=_bare_env())
    assert out.returncode == 2
    assert out.stdout == ""


@pytest.mark.parametrize("command", sorted(COMMANDS))
@pytest.mark.slow
def test_subcommand_help(command):
    """Every command answers --help with its argparse usage."""
    out = wms(command, "--help")
    assert out.returncode == 0, out.stderr
    assert out.stdout.startswith(f"usage: wms {command}"), out.stdout


@pytest.mark.slow
def test_run_missing_executable_one_line_listing_the_others():
    out = wms("run", "fed_wms", "no_such_exe", env=_bare_env())
    assert out.returncode == 2
    lines = out.stderr.strip().splitlines()
    assert len(lines) == 1, out.stderr
    assert "no_such_exe" in lines[0]
    for name in workspace.console_scripts():
        assert name in lines[0]


@pytest.mark.slow
def test_run_missing_package():
    out = wms("run", "no_such_package", "x")
    assert out.returncode == 2
    assert "no_such_package" in out.stderr and len(out.stderr.strip().splitlines()) == 1


def test_every_console_script_has_a_shim_that_run_finds():
    scripts = workspace.console_scripts()
    assert {"sim_warehouse", "wms_scheduler", "recorder", "replay"} <= set(scripts)
    env = workspace.runtime_env(_bare_env())
    for name in scripts:
        exe = workspace.find_executable("fed_wms", name, env)
        assert exe == workspace.INSTALL / "lib" / "fed_wms" / name
        assert os.access(exe, os.X_OK)
        assert exe.read_text().startswith(f"#!{workspace.VENV_PYTHON}\n")
    marker = workspace.INSTALL / "share/ament_index/resource_index/packages/fed_wms"
    assert marker.is_file()
    assert (workspace.INSTALL / "share/fed_wms/package.xml").read_text() == (
        ROOT / "package.xml"
    ).read_text()


def test_shim_calls_the_function_and_returns_its_exit_code(tmp_path):
    (tmp_path / "shimmod.py").write_text(
        "import sys\ndef main():\n    print('called', sys.argv[1:])\n    return 3\n"
    )
    shim = tmp_path / "exe"
    workspace.write_shim(shim, "shimmod", "main", python=Path(sys.executable))
    env = dict(os.environ, PYTHONPATH=str(tmp_path))
    out = subprocess.run([shim, "a", "--b"], env=env, capture_output=True, text=True, timeout=60)
    assert out.returncode == 3
    assert out.stdout == "called ['a', '--b']\n"


@pytest.mark.slow
def test_run_passes_arguments_through_unchanged_in_the_runtime_env(tmp_path):
    """A fake package in an extra prefix: ./wms run finds it there and execs it with the
    arguments exactly as given and ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST."""
    (tmp_path / "share/ament_index/resource_index/packages").mkdir(parents=True)
    (tmp_path / "share/ament_index/resource_index/packages/fake_pkg").write_text("")
    (tmp_path / "lib/fake_pkg").mkdir(parents=True)
    exe = tmp_path / "lib/fake_pkg/echo_args"
    exe.write_text(
        textwrap.dedent(
            """\
            #!/bin/sh
            exec python -c 'import json, os, sys; print(json.dumps({"argv": sys.argv[1:],
                "range": os.environ.get("ROS_AUTOMATIC_DISCOVERY_RANGE"),
                "rmw": os.environ.get("RMW_IMPLEMENTATION")}))' "$@"
            """
        )
    )
    exe.chmod(0o755)
    args = [
        "--ros-args", "-r", "__ns:=/warehouse_1", "--params-file", "config/paper.yaml",
        "-p", "policy:=random", "--", "--help", "with space",
    ]  # fmt: skip
    env = _bare_env()
    env["AMENT_PREFIX_PATH"] = str(tmp_path)
    env["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "SUBNET"  # the launcher must override it
    out = wms("run", "fake_pkg", "echo_args", *args, env=env)
    assert out.returncode == 0, out.stderr
    got = json.loads(out.stdout)
    assert got == {"argv": args, "range": "LOCALHOST", "rmw": "rmw_fastrtps_cpp"}


def test_second_ensure_setup_has_nothing_to_do():
    workspace.ensure_setup()  # whatever changed since the launcher set up (e.g. config/)
    err = io.StringIO()
    with redirect_stderr(err):
        assert workspace.ensure_setup() == []
    assert err.getvalue() == ""


def test_the_bench_group_is_a_stamped_step_of_the_setup():
    """./wms test sets the group up before the tests run: asked for again, nothing runs."""
    assert workspace.group_ready("bench"), "the suite runs after ./wms setup --with bench"
    err = io.StringIO()
    with redirect_stderr(err):
        assert workspace.ensure_setup(groups=("bench",)) == []
    assert err.getvalue() == ""
    with pytest.raises(workspace.SetupError, match="no set-up group nope"):
        workspace.ensure_setup(groups=("nope",))


def test_the_groups_stamp_covers_its_requirements_and_the_constraints(tmp_path, monkeypatch):
    """requirements.txt constrains the group's install, so a change of either redoes it."""
    monkeypatch.setattr(workspace, "ROOT", tmp_path)
    monkeypatch.setitem(workspace.GROUPS, "bench", tmp_path / "requirements-bench.txt")
    (tmp_path / "requirements.txt").write_text("numpy==2.0.0\n")
    (tmp_path / "requirements-bench.txt").write_text("simpy==4.1.2\n")
    first = workspace._group_inputs("bench")
    assert workspace._group_inputs("bench") == first
    (tmp_path / "requirements.txt").write_text("numpy==2.0.1\n")
    second = workspace._group_inputs("bench")
    (tmp_path / "requirements-bench.txt").write_text("simpy==4.1.3\n")
    assert len({first, second, workspace._group_inputs("bench")}) == 3


def test_runtime_env_localhost_and_prefixes():
    env = workspace.runtime_env({"PATH": "/usr/bin", "ROS_AUTOMATIC_DISCOVERY_RANGE": "SUBNET"})
    assert env["ROS_AUTOMATIC_DISCOVERY_RANGE"] == "LOCALHOST"
    assert env["RMW_IMPLEMENTATION"] == "rmw_fastrtps_cpp"
    # the Fast DDS profiles that refuse oversized ModelWeights (test_fed_flood.py)
    assert env["FASTRTPS_DEFAULT_PROFILES_FILE"] == str(workspace.DDS_PROFILES)
    assert workspace.DDS_PROFILES.is_file() and env["RMW_FASTRTPS_USE_QOS_FROM_XML"] == "1"
    assert env["AMENT_PREFIX_PATH"] == f"{workspace.INSTALL}:{workspace.VENV}"
    assert env["LD_LIBRARY_PATH"] == str(workspace.INSTALL / "lib")
    assert env["PYTHONPATH"] == f"{ROOT}:{workspace.SITE_PACKAGES}"
    assert env["PATH"] == f"{workspace.VENV / 'bin'}:/usr/bin"
    assert workspace.runtime_env(env) == env  # idempotent: nested ./wms calls add nothing


def test_wms_msgs_importable_under_runtime_env():
    code = (
        "import wms_msgs.msg as m; r = m.WarehouseReport(); "
        "print(sorted(set(r.get_fields_and_field_types()) & {'slot', 'robots'}))"
    )
    out = subprocess.run(
        [str(workspace.VENV_PYTHON), "-c", code],
        env=workspace.runtime_env(_bare_env()),
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == "['robots', 'slot']"


def test_workspace_module_is_stdlib_only():
    """The launcher imports it with the system python before the venv exists."""
    base = getattr(sys, "_base_executable", sys.executable)
    code = (f"import sys; sys.path.insert(0, {str(ROOT)!r}); "
            "import wms_tools.launch.workspace, wms_tools.cli")
    out = subprocess.run([base, "-I", "-S", "-c", code], capture_output=True, text=True, timeout=60)
    assert out.returncode == 0, out.stderr


def test_package_xml_is_valid():
    from catkin_pkg.package import parse_package

    pkg = parse_package(str(ROOT / "package.xml"))  # validates, the maintainer email included
    assert pkg.name == "fed_wms"
    assert pkg.get_build_type() == "ament_python"
    assert {d.name for d in pkg.exec_depends} >= {"rclpy", "wms_msgs", "std_msgs"}
