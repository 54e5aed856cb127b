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
import dataclasses
import json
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
    p.add_argument("--preset", default="paper")
    p.add_argument("--out", type=Path, help="output directory (default runs/<UTC time>)")
    p.add_argument("--report-only", action="store_true",
                   help="train and evaluate nothing: rewrite --out's RESULTS.md and figures "
                        "from its results.json with this code")
    return p


def _run(args: argparse.Namespace) -> int:
    if args.report_only:
        return _report_only(args)
    plan = reproduce.QUICK if args.quick else reproduce.Plan()
    load_preset(args.preset)
    for key in ("seeds", "episodes"):
        value = getattr(args, key)
        if value is not None:
            if value < 1:
                raise ConfigError(f"--{key}: {value}: must be >= 1")
            plan = dataclasses.replace(plan, **{key: value})
    out = args.out or new_run_dir()
    out.mkdir(parents=True, exist_ok=True)
    with Progress(TextColumn("[bold]reproduce"), BarColumn(),
                  TextColumn("{task.completed}/{task.total} training runs"),
                  TimeElapsedColumn()) as bar:
        task = bar.add_task("train", total=None)
        results = reproduce.run(args.preset, plan, out,
                                lambda n, total: bar.update(task, completed=n, total=total))
    write_outputs(results, out)
    print(f"wms reproduce: {out}/RESULTS.md, results.json, fig4-8 PNGs "
          f"({results['wall_s']:.0f} s)")
    return 0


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
