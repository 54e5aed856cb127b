"""./wms test [pytest args]: ruff check, the import contract (lint-imports), then pytest; the
exit code is the worst of them."""

from __future__ import annotations

import argparse
import subprocess
import sys

from wms_tools.cli import COMMANDS
from wms_tools.launch import workspace

DEFAULT_PYTEST_ARGS = ["-q", "test"]


def main(argv: list[str]) -> int:
    if argv[:1] in (["-h"], ["--help"]):
        parser = argparse.ArgumentParser(
            prog="wms test",
            description=COMMANDS["test"],
            epilog="Arguments go to pytest unchanged, e.g. ./wms test -x -k workspace. "
            "Runs in the runtime environment, so tests can import rclpy and wms_msgs.",
        )
        default = " ".join(DEFAULT_PYTEST_ARGS)
        parser.add_argument("pytest_args", nargs="*", help=f"default: {default}")
        parser.parse_args(argv)
    root = str(workspace.ROOT)
    print("$ ruff check .", flush=True)
    ruff = subprocess.run([sys.executable, "-m", "ruff", "check", "."], cwd=root).returncode
    # The layer contract (.importlinter): each layer imports only the layers below it.
    print("$ lint-imports", flush=True)
    layers = subprocess.run([str(workspace.VENV / "bin" / "lint-imports"), "--no-cache",
                             "--no-logo"],
                            cwd=root).returncode
    pytest_args = argv or DEFAULT_PYTEST_ARGS
    print(f"$ pytest {' '.join(pytest_args)}", flush=True)
    pytest = subprocess.run([sys.executable, "-m", "pytest", *pytest_args], cwd=root).returncode
    if ruff:
        print(f"wms test: ruff check failed (exit {ruff})", file=sys.stderr)
    if layers:
        print(f"wms test: the import contract is broken (exit {layers}): see lint-imports above",
              file=sys.stderr)
    # A process killed by signal N reports -N: count it as the shell does (128 + N).
    return max(rc if rc >= 0 else 128 - rc for rc in (ruff, layers, pytest))
