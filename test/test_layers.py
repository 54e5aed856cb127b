"""The import contract (.importlinter, run by ./wms test): it catches what it is meant to
catch, and no command escapes it."""

from __future__ import annotations

import configparser
import os
import shutil
import subprocess

import pytest

from wms_tools.launch import workspace

ROOT = workspace.ROOT
PACKAGES = ("sim_warehouse", "fed_server", "wms_scheduler", "ros_adapters", "wms_tools")
LINT_IMPORTS = workspace.VENV / "bin" / "lint-imports"


def _copy_tree(dest):
    for package in PACKAGES:
        shutil.copytree(ROOT / package, dest / package,
                        ignore=shutil.ignore_patterns("__pycache__"))
    shutil.copy(ROOT / ".importlinter", dest / ".importlinter")


def _lint_imports(tree) -> subprocess.CompletedProcess:
    # Without the repo on PYTHONPATH, so the packages are found in the copy (lint-imports
    # puts its working directory on sys.path), not in the repo.
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join(
        p for p in env.get("PYTHONPATH", "").split(os.pathsep)
        if p and os.path.realpath(p) != os.path.realpath(ROOT))
    return subprocess.run([str(LINT_IMPORTS), "--config", str(tree / ".importlinter"),
                           "--no-cache", "--no-logo"],
                          cwd=tree, env=env, capture_output=True, text=True, timeout=120)


def test_the_unchanged_copy_keeps_the_contract(tmp_path):
    """The positive control: the copy alone breaks nothing, so a failure below comes from
    the one import each case adds."""
    _copy_tree(tmp_path)
    run = _lint_imports(tmp_path)
    assert run.returncode == 0, run.stdout + run.stderr
    assert "BROKEN" not in run.stdout and "KEPT" in run.stdout, run.stdout


@pytest.mark.parametrize("module, line, contract, named", [
    # the world imports the WMS (what the restructuring removed)
    ("sim_warehouse/engine.py", "import wms_scheduler.reward", "Layers",
     "sim_warehouse.engine -> wms_scheduler.reward"),
    # a core imports rclpy
    ("wms_scheduler/reward.py", "import rclpy", "The cores import no ROS",
     "wms_scheduler.reward -> rclpy"),
    # the sim's adapters import the WMS (what moving QueueStats to the world removed)
    ("ros_adapters/convert.py", "import wms_scheduler.scheduler", "The sim node imports no WMS",
     "ros_adapters.convert -> wms_scheduler.scheduler"),
    # a command imports another command
    ("wms_tools/cli/analyze.py", "from wms_tools.cli import train", "Commands do not import",
     "wms_tools.cli.analyze -> wms_tools.cli.train"),
])
def test_an_added_import_breaks_the_contract_and_is_named(tmp_path, module, line, contract,
                                                           named):
    _copy_tree(tmp_path)
    with open(tmp_path / module, "a") as f:
        f.write(f"\n{line}  # noqa: E402, F401\n")
    run = _lint_imports(tmp_path)
    assert run.returncode == 1, run.stdout + run.stderr
    broken = run.stdout.split("Broken contracts", 1)[-1]
    assert contract in broken and named in broken, run.stdout


def test_every_command_is_in_the_independence_contract():
    """A new wms_tools/cli/<name>.py must be listed, or it could import another command."""
    cfg = configparser.ConfigParser()
    cfg.read(ROOT / ".importlinter")
    contract = cfg["importlinter:contract:commands-independent"]
    assert contract["type"] == "independence"
    listed = {m.strip() for m in contract["modules"].splitlines() if m.strip()}
    commands = {f"wms_tools.cli.{f.stem}" for f in (ROOT / "wms_tools" / "cli").glob("*.py")
                if f.stem not in ("__init__", "common")}
    assert len(commands) >= 14  # the glob found the commands
    assert listed == commands
