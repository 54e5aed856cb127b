"""./wms setup: bring the workspace up to date and say what is where."""

from __future__ import annotations

import argparse
import platform

from wms_tools.cli import COMMANDS
from wms_tools.launch import workspace


def main(argv: list[str]) -> int:
    parser = argparse.ArgumentParser(prog="wms setup", description=COMMANDS["setup"])
    parser.add_argument(
        "-v", "--verbose", action="store_true", help="show the output of pip and cmake"
    )
    args = parser.parse_args(argv)
    # The launcher has already run the setup before starting this process (it needs the
    # venv to get here); running it again costs nothing and covers being called directly.
    try:
        workspace.ensure_setup(verbose=args.verbose)
    except workspace.SetupError as err:
        print(f"wms setup: {err}")
        return 1
    ws = workspace
    scripts = ", ".join(ws.console_scripts()) or "none"
    msgs = (ws.SITE_PACKAGES / "wms_msgs").relative_to(ws.ROOT)
    print(f"workspace   {ws.ROOT}")
    print(f"venv        {ws.VENV.name}/ (python {platform.python_version()})")
    print(f"wms_msgs    {msgs}/ (cmake build in {ws.MSG_BUILD.relative_to(ws.ROOT)}/)")
    print(f"fed_wms     {ws.INSTALL.name}/lib/{ws.PACKAGE}/: {scripts}")
    print("run one     ./wms run fed_wms <executable> [--ros-args ...]")
    return 0
