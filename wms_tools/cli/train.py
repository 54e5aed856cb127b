"""./wms train: train the warehouses' PPO agents in-process.

--mode dl: each warehouse trains its own agent (the paper's "DL" baseline).
--mode fl: federated (paper Alg. 2) with the fed_server's core: every round each
warehouse trains --local-epochs PPO updates, --m-bar selected ones send their weights,
the server aggregates (--aggregation) and the selected load the global model. In <out>/
also fed_rounds.csv (one row per round) and fed_server.pt (the server's checkpoint).
--network per_robot --observation per_robot: one model for every fleet size (weights
shared over robots), so warehouses of different fleets federate (preset mixed_fleets).
Per warehouse, in <out>/warehouse_<m>/: log.csv (one row per episode: reward, mean queue,
steps), checkpoint.pt (agent, optimizer, normaliser, RNG and environment state: resume
with --resume), and in <out>/: training.png (reward and queue against episodes) and
summary.json.
"""

from __future__ import annotations

import argparse
import csv
import dataclasses
import json
import sys
import time
from pathlib import Path

import torch
from rich.progress import BarColumn, Progress, TextColumn, TimeElapsedColumn

from fed_server.aggregation import RULES
from fed_server.rounds import FedConfig
from sim_warehouse.config import ConfigError, load_preset
from wms_scheduler.federated import FederatedTrainer
from wms_scheduler.networks import NETWORKS
from wms_scheduler.observation import OBSERVATIONS
from wms_scheduler.ppo import PPOConfig
from wms_scheduler.reward import REWARD_KINDS, RewardConfig
from wms_scheduler.trainer import PROFILES, WarehouseLearner, learners_for, train_seed
from wms_tools.cli import COMMANDS
from wms_tools.cli.common import new_run_dir, run_command
from wms_tools.experiments import plots


def parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="wms train", description=COMMANDS["train"],
                                formatter_class=argparse.RawDescriptionHelpFormatter,
                                epilog=__doc__)
    p.add_argument("--mode", choices=["dl", "fl"], default="dl",
                   help="dl: independent agents; fl: federated averaging")
    p.add_argument("--m-bar", type=int, default=FedConfig.m_bar,
                   help=f"fl: warehouses selected per round (default {FedConfig.m_bar})")
    p.add_argument("--local-epochs", type=int, default=FedConfig.local_epochs,
                   help="fl: Omega, PPO updates per warehouse per round "
                        f"(default {FedConfig.local_epochs})")
    p.add_argument("--aggregation", choices=list(RULES), default=FedConfig.aggregation,
                   help=f"fl: aggregation rule (default {FedConfig.aggregation})")
    p.add_argument("--trim", type=float, default=FedConfig.trim,
                   help=f"fl: trimmed_mean's cut per end (default {FedConfig.trim})")
    p.add_argument("--backend", choices=["inproc"], default="inproc",
                   help="inproc: the batched engine in this process")
    p.add_argument("--preset", default="paper")
    p.add_argument("--episodes", type=int, default=200, help="episodes per warehouse")
    p.add_argument("--profile", choices=list(PROFILES), default="fast",
                   help="fast: 256 copies, 16 minibatches per epoch, lr 3e-4 (about 25x the "
                        "env-steps/s); paper: 8 copies, Table I's minibatch 20 and lr 1e-4. "
                        "--envs and the PPO flags below override its values (default fast)")
    p.add_argument("--envs", type=int, help="parallel copies of each warehouse "
                   "(default: the profile's)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", type=Path, help="output directory (default runs/<UTC time>)")
    p.add_argument("--resume", action="store_true", help="continue from <out>'s checkpoints")
    p.add_argument("--observation", choices=OBSERVATIONS, default="paper")
    p.add_argument("--reward", choices=REWARD_KINDS, default="paper")
    p.add_argument("--threads", type=int, default=1,
                   help="torch threads (1: the networks are small; the engine is numpy)")
    p.add_argument("--checkpoint-every", type=int, default=10, help="updates between checkpoints")
    p.add_argument("--hidden", type=_hidden, default=PPOConfig.hidden,
                   help="PPO: hidden layer widths, comma-separated "
                        f"(default {','.join(map(str, PPOConfig.hidden))}, Table I)")
    for name, f in PPOConfig.__dataclass_fields__.items():
        if name in _NOT_FLAGS:
            continue
        flag = "--" + name.replace("_", "-")
        if name == "network":
            p.add_argument(flag, choices=list(NETWORKS), default=f.default,
                           help=f"PPO: mlp (Table I, one fleet size) or per_robot (weights "
                                f"shared over robots, any fleet size; needs --observation "
                                f"per_robot) (default {f.default})")
        elif f.type in ("bool", bool):
            p.add_argument(flag, type=lambda s: s.lower() in ("1", "true", "yes"),
                           default=f.default, help=f"PPO: {name} (default {f.default})")
        elif name in _PROFILE_FIELDS:
            kind = float if isinstance(f.default, float) else int
            p.add_argument(flag, type=kind, help=f"PPO: {name} (default: the profile's)")
        else:
            kind = float if isinstance(f.default, float) else int
            p.add_argument(flag, type=kind, default=f.default,
                           help=f"PPO: {name} (default {f.default})")
    return p


#: PPOConfig fields without a flag of their own: the seed is --seed, robot_features
#: follows from the observation, hidden has its own parser
_NOT_FLAGS = ("hidden", "seed", "robot_features")
#: PPOConfig fields a Profile sets: their flags default to the profile's
_PROFILE_FIELDS = ("rollout_steps", "num_minibatches", "learning_rate")


def _hidden(text: str) -> tuple[int, ...]:
    try:
        widths = tuple(int(w) for w in text.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r}: expected widths like 128,128,128") from None
    if not widths or min(widths) < 1:
        raise argparse.ArgumentTypeError(f"{text!r}: widths must be >= 1")
    return widths


def ppo_config(args) -> PPOConfig:
    values = {n: getattr(args, n) for n in PPOConfig.__dataclass_fields__
              if n not in _NOT_FLAGS and getattr(args, n) is not None}
    if values["network"] == "per_robot" and args.observation != "per_robot":
        raise ConfigError(f"--network per_robot: needs --observation per_robot (robot blocks "
                          f"of the same features for every robot), not {args.observation!r}")
    return PROFILES[args.profile].ppo(seed=args.seed, hidden=args.hidden, **values)


def _checked(args: argparse.Namespace):
    """The run's configurations; ConfigError with the one line of any bad value."""
    try:
        configs = load_preset(args.preset)
        ppo = ppo_config(args)
        if args.envs is None:
            args.envs = PROFILES[args.profile].envs
        reward_cfg = RewardConfig(args.reward)
        train_seed(args.seed, 0)   # in range, or the one-line error
        fed = FedConfig(m_bar=args.m_bar, local_epochs=args.local_epochs,
                        aggregation=args.aggregation, trim=args.trim, seed=args.seed)
    except ValueError as exc:      # the cores' dataclasses refuse with ValueError too
        raise ConfigError(str(exc)) from exc
    for key in ("episodes", "envs", "threads"):
        if getattr(args, key) < 1:
            raise ConfigError(f"--{key}: {getattr(args, key)}: must be >= 1")
    return configs, ppo, reward_cfg, fed


def _run(args: argparse.Namespace) -> int:
    configs, ppo, reward_cfg, fed = _checked(args)
    torch.set_num_threads(args.threads)
    out = args.out or new_run_dir()
    out.mkdir(parents=True, exist_ok=True)
    learners = []
    for cfg in configs:
        ckpt = out / cfg.name / "checkpoint.pt"
        if args.resume and ckpt.exists():
            learners.append(_resumed(WarehouseLearner.load, ckpt))
        else:
            (learner,) = learners_for([cfg], args.envs, args.seed, ppo, args.observation,
                                      reward_cfg)
            learners.append(learner)
    trainer = None
    if args.mode == "fl":
        try:
            trainer = FederatedTrainer(learners, fed, init_seed=args.seed)
        except ValueError as e:
            print(f"wms train: {e}", file=sys.stderr)
            return 2
        if args.resume and (out / "fed_server.pt").exists():
            _resumed(trainer.load_server, out)   # the learners' weights: their checkpoints
        elif not args.resume:
            (out / "fed_rounds.csv").write_text("round,selected,accepted,stragglers,steps\n")
    written = {ln.config.name: len(ln.log) if args.resume else 0 for ln in learners}
    if not args.resume:
        for ln in learners:
            _csv_header(out / ln.config.name / "log.csv")
    start, steps0 = time.monotonic(), sum(ln.agent.steps for ln in learners)
    with Progress(TextColumn("[bold]{task.description}"), BarColumn(),
                  TextColumn("{task.completed:.0f}/{task.total:.0f} episodes"),
                  TextColumn("{task.fields[status]}"), TimeElapsedColumn()) as bar:
        task = bar.add_task(f"train {args.mode}", total=args.episodes * len(learners),
                            status="")
        updates = 0
        while any(ln.episodes < args.episodes for ln in learners):
            if trainer is None:
                for ln in learners:
                    if ln.episodes < args.episodes:
                        ln.rollout_and_update()
            else:   # rounds keep every warehouse in step, so all train to the last round
                result = trainer.round()
                with open(out / "fed_rounds.csv", "a") as f:
                    f.write(f"{result.round},{_ids(result.selected)},{_ids(result.accepted)},"
                            f"{_ids(result.stragglers)},{learners[0].agent.steps}\n")
            updates += 1
            for ln in learners:
                _csv_append(out / ln.config.name / "log.csv", ln.log[written[ln.config.name]:])
                written[ln.config.name] = len(ln.log)
            if updates % args.checkpoint_every == 0:
                _save(learners, trainer, out)
            rate = (sum(ln.agent.steps for ln in learners) - steps0) / (time.monotonic() - start)
            last = [ln.log[-1] for ln in learners if ln.log]
            status = "  ".join(f"{ln.config.name[-1]}: r {e.reward:.0f} q {e.mean_queue:.2f}"
                               for ln, e in zip(learners, last))
            bar.update(task, completed=sum(min(ln.episodes, args.episodes) for ln in learners),
                       status=f"{status}  {rate:,.0f} steps/s")
    _save(learners, trainer, out)
    summary = {"mode": args.mode, "preset": args.preset, "seed": args.seed,
               "profile": args.profile, "envs": args.envs,
               "episodes": args.episodes, "wall_s": time.monotonic() - start,
               "ppo": vars(ppo) | {"hidden": list(ppo.hidden)},
               "fed": dataclasses.asdict(fed) if trainer else None,
               "fed_status": trainer.core.status() if trainer else None,
               "warehouses": {ln.config.name: {
                   "episodes": ln.episodes, "steps": ln.agent.steps,
                   "last10_mean_queue": _tail_mean([e.mean_queue for e in ln.log]),
                   "last10_reward": _tail_mean([e.reward for e in ln.log]),
                   "checkpoint": str(out / ln.config.name / "checkpoint.pt")}
                   for ln in learners}}
    (out / "summary.json").write_text(json.dumps(summary, indent=2) + "\n")
    plots.training_curves({ln.config.name: ln.log for ln in learners}, out / "training.png",
                          title=f"{args.mode.upper()} training, preset {args.preset}, "
                                f"seed {args.seed}")
    print(f"wms train: {out}/summary.json, training.png, warehouse_<m>/log.csv, checkpoint.pt")
    return 0


def main(argv: list[str]) -> int:
    return run_command("wms train", parser(), _run, argv)


def _resumed(load, path: Path):
    """load(path) for --resume; a checkpoint that cannot be used (missing, empty, damaged,
    another run's) is bad input: ConfigError, its one line, exit 2."""
    try:
        return load(path)
    except ValueError as e:
        raise ConfigError(f"--resume: {e}") from None


def _ids(ids) -> str:
    return " ".join(map(str, ids))


def _save(learners, trainer, out: Path) -> None:
    if trainer is not None:
        trainer.save(out)
    else:
        for ln in learners:
            ln.save(out / ln.config.name / "checkpoint.pt")


def _tail_mean(x: list[float], n: int = 10) -> float | None:
    return sum(x[-n:]) / len(x[-n:]) if x else None


FIELDS = ("episode", "reward", "mean_queue", "steps")


def _csv_header(path: Path) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path, "w", newline="") as f:
        csv.writer(f).writerow(FIELDS)


def _csv_append(path: Path, rows) -> None:
    with open(path, "a", newline="") as f:
        w = csv.writer(f)
        for e in rows:
            w.writerow([getattr(e, k) for k in FIELDS])
