"""What the commands share: the prologue of every main() (parse, run, one-line error, exit
2), JSON or table output, the run directory, and the --rates option."""

from __future__ import annotations

import argparse
import json
import sys
from collections.abc import Callable
from datetime import UTC, datetime
from pathlib import Path

from sim_warehouse.config import ConfigError
from wms_tools.launch import workspace

EXIT_USAGE = 2


Body = Callable[[argparse.Namespace], "int | None"]


def run_command(prog: str, parser: argparse.ArgumentParser, body: Body, argv: list[str] | None,
                errors: tuple[type[Exception], ...] = (ConfigError,)) -> int:
    """parser.parse_args(argv), then body(args) -> exit code (None: 0).

    --help exits 0 and a usage error 2 (argparse has printed why); an exception of `errors`
    from body is bad input: its one line goes to stderr as "prog: reason", exit 2.
    """
    try:
        args = parser.parse_args(argv)
    except SystemExit as exc:
        return exc.code if isinstance(exc.code, int) else EXIT_USAGE
    try:
        rc = body(args)
    except errors as exc:
        print(f"{prog}: {exc}", file=sys.stderr)
        return EXIT_USAGE
    return 0 if rc is None else int(rc)


def print_result(result: dict, as_json: bool, print_table: Callable[[dict], None]) -> None:
    """--json: the result as one JSON object (NaN refused: it is no JSON); else the table."""
    if as_json:
        print(json.dumps(result, indent=2, allow_nan=False))
    else:
        print_table(result)


def new_run_dir(root: Path = workspace.ROOT / "runs") -> Path:
    """A new directory runs/<UTC time stamp>[-n] for one run's files."""
    stamp = datetime.now(UTC).strftime("%Y%m%d-%H%M%S")
    path = root / stamp
    n = 1
    while path.exists():
        n += 1
        path = root / f"{stamp}-{n}"
    path.mkdir(parents=True)
    return path


def parse_rates(text: str) -> tuple[float, float]:
    """--rates "LI,LO" -> (lambda_I, lambda_O) in tasks/min; ConfigError if it is not that."""
    parts = text.split(",")
    try:
        if len(parts) != 2:
            raise ValueError
        li, lo = (float(x) for x in parts)
    except ValueError:
        raise ConfigError(f"--rates: {text!r}: expected two numbers LI,LO (tasks/min)") from None
    return li, lo
