"""./wms reproduce: the paper's section IV from data: FL vs DL, figures, results.

Trains FL (Alg. 2) and DL on a preset's warehouses for every seed, in-process with the
graph's code (wms_tools/experiments/reproduce.py says how), evaluates every policy on held-out seeds
and over the rate grid of Figs 7-8, and writes to --out (default runs/<UTC time>):

  results.json   every number behind the figures and the tables, with the plan, commit
                 and wall times; "figures" holds each figure's caption
  RESULTS.md     generated from results.json: a table per warehouse (FL, DL, heuristics,
                 bounds; mean +- 95% CI), the Omega / M-bar ablation, what the evidence says
  fig4_reward.png, fig5_queue.png, fig6_bounds.png, fig7_fl_grid.png, fig8_dl_grid.png
  models/        the trained checkpoints (./wms evaluate --policy models/<run>)

Training uses the "fast" profile (wms_scheduler.trainer.PROFILES: 256 copies of each
warehouse, 16 minibatches per epoch); the ablation and the per-robot runs train on a
part of the budget (Plan.ablation_episodes, Plan.per_robot_episodes). --quick runs the
same code with fewer seeds and episodes.
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import json
import threading
import time
from pathlib import Path

from rich.progress import BarColumn, Progress, TextColumn, TimeElapsedColumn

from sim_warehouse.config import ConfigError, load_preset
from wms_tools.cli import COMMANDS
from wms_tools.cli.common import new_run_dir, run_command
from wms_tools.experiments import reproduce
from wms_tools.experiments.report import write_outputs


def parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="wms reproduce", description=COMMANDS["reproduce"],
                                formatter_class=argparse.RawDescriptionHelpFormatter,
                                epilog=__doc__)
    p.add_argument("--quick", action="store_true", help="fewer seeds and episodes")
    p.add_argument("--seeds", type=int, help="training seeds (default 5; --quick 2)")
    p.add_argument("--episodes", type=int, help="training episodes per warehouse, FL and "
                   "DL (default 5000, the paper's budget; --quick 8)")
    p.add_argument("--preset", default="paper", help="the paper section's preset")
    p.add_argument("--sections", default=",".join(reproduce.SECTIONS),
                   help="comma-separated, of " + ", ".join(reproduce.SECTIONS) + " (default "
                        "all): paper: the paper's experiments; heavy: the per-robot model on "
                        "config/paper_heavy.yaml; mixed: fleets of 6, 10 and 14 robots")
    p.add_argument("--out", type=Path, help="output directory (default runs/<UTC time>)")
    p.add_argument("--resume", action="store_true",
                   help="go on with --out's stopped reproduction, with the plan it started "
                        "with: each training run resumes from its checkpoints (exactly, "
                        "as if never stopped); finished ones are read back")
    p.add_argument("--report-only", action="store_true",
                   help="train and evaluate nothing: rewrite --out's RESULTS.md and figures "
                        "from its results.json with this code")
    return p


def _run(args: argparse.Namespace) -> int:
    if args.report_only:
        return _report_only(args)
    plan = reproduce.QUICK if args.quick else reproduce.Plan()
    load_preset(args.preset)
    sections = tuple(x.strip() for x in args.sections.split(",") if x.strip())
    unknown = [x for x in sections if x not in reproduce.SECTIONS]
    if unknown or not sections:
        raise ConfigError(f"--sections: {args.sections!r}: expected some of "
                          f"{', '.join(reproduce.SECTIONS)}")
    plan = dataclasses.replace(plan, sections=sections)
    for key in ("seeds", "episodes"):
        value = getattr(args, key)
        if value is not None:
            if value < 1:
                raise ConfigError(f"--{key}: {value}: must be >= 1")
            plan = dataclasses.replace(plan, **{key: value})
    if args.resume and args.out is None:
        raise ConfigError("--resume: needs --out DIR, the stopped reproduction's directory")
    out = args.out or new_run_dir()
    out.mkdir(parents=True, exist_ok=True)
    with Progress(TextColumn("[bold]reproduce"), BarColumn(),
                  TextColumn("{task.completed}/{task.total} training runs"),
                  TimeElapsedColumn(), TextColumn("ETA {task.fields[eta]}"),
                  redirect_stdout=False) as bar:
        task = bar.add_task("train", total=len(reproduce.plan_jobs(args.preset, plan)),
                            eta="?")

        state = {"n": 0, "total": bar.tasks[0].total, "eta": "?"}

        def progress(n: int, total: int, eta_s: float) -> None:
            state.update(n=n, total=total, eta=f"{eta_s / 60:.0f} min")
            bar.update(task, completed=n, total=total, eta=state["eta"])

        with _heartbeat(state, quiet=bar.console.is_terminal):
            results = reproduce.run(args.preset, plan, out, progress, resume=args.resume)
    write_outputs(results, out)
    print(f"wms reproduce: {out}/RESULTS.md, results.json, fig4-8 PNGs "
          f"({results['wall_s']:.0f} s)")
    return 0


@contextlib.contextmanager
def _heartbeat(state: dict, quiet: bool, every_s: float = 10.0):
    """Not on a terminal (a log file, CI): a progress line every `every_s` seconds."""
    stop = threading.Event()
    start = time.monotonic()

    def beat():
        while not stop.wait(every_s):
            print(f"reproduce: {state['n']}/{state['total']} training runs, "
                  f"{(time.monotonic() - start) / 60:.1f} min, ETA {state['eta']}", flush=True)

    thread = None if quiet else threading.Thread(target=beat, daemon=True)
    if thread:
        thread.start()
    try:
        yield
    finally:
        stop.set()


def _report_only(args: argparse.Namespace) -> int:
    if args.out is None:
        raise ConfigError("--report-only: needs --out DIR, a finished run's directory")
    path = args.out / "results.json"
    try:
        results = json.loads(path.read_text())
    except (OSError, ValueError) as e:
        raise ConfigError(f"--report-only: {path}: {e}") from None
    write_outputs(reproduce.rederive(results, results.get("preset", args.preset)), args.out)
    print(f"wms reproduce: {args.out}/RESULTS.md, results.json, fig4-8 PNGs rewritten")
    return 0


def main(argv: list[str]) -> int:
    return run_command("wms reproduce", parser(), _run, argv)
