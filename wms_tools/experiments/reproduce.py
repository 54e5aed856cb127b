"""The paper's experiments (section IV), run in-process with the graph's own code.

Training: for every seed, the three warehouses of a preset learn DL (each alone) and FL
(wms_scheduler.federated: the fed_server's round code), from the same initial model,
for the same number of PPO updates; jobs run in parallel processes, one per core.
Evaluation: every trained policy, sampling its actions as in training, on held-out
seeds (wms_scheduler.evaluation), next to the heuristics and the queueing bounds; and
over the grid of arrival rates of Figs 7-8. Every number lands in results.json; the
figures and RESULTS.md are drawn from it alone.
"""

from __future__ import annotations

import dataclasses
import os
import subprocess
import time
from concurrent.futures import ProcessPoolExecutor, as_completed
from pathlib import Path

import numpy as np

from sim_warehouse.config import load_preset
from sim_warehouse.stats import mean_ci
from sim_warehouse.theory import warehouse_analysis

GRID = tuple(range(1, 7))   # lambda_I and lambda_O per minute, Figs 7-8


@dataclasses.dataclass(frozen=True)
class Plan:
    seeds: int = 5
    updates: int = 24          # PPO updates per warehouse (FL: rounds x Omega)
    envs: int = 8              # parallel copies of each warehouse
    rollout_steps: int = 256
    learning_rate: float = 1e-3
    omega: int = 1             # FL local epochs per round
    m_bar: int = 3             # FL warehouses per round
    eval_episodes: int = 30
    grid_episodes: int = 4
    ablation: tuple = ((4, 3), (1, 1))   # (Omega, M-bar) besides the main one
    ablation_seeds: int = 2
    per_robot_seeds: int = 2   # the shared-weights agent: mixed fleets, and paper beside MLP
    optimum_updates: int = 150  # PPO on config/small.yaml against ./wms optimal's optimum
    optimum_copies: int = 1024  # evaluation: copies x slots (after a warm-up of slots / 6)
    optimum_slots: int = 1800


QUICK = Plan(seeds=2, updates=6, envs=2, rollout_steps=256, eval_episodes=6, grid_episodes=1,
             ablation=((2, 3), (1, 1)), ablation_seeds=1, per_robot_seeds=1,
             optimum_updates=10, optimum_copies=64, optimum_slots=600)

MIXED = "mixed_fleets"   # config/mixed_fleets.yaml: 6, 10 and 14 robots


def train_job(preset: str, mode: str, seed: int, plan: Plan, omega: int, m_bar: int,
              out: Path, network: str = "mlp") -> dict:
    """One training run of all warehouses (a separate process): saves the checkpoints
    under `out` and returns the per-episode logs. network "per_robot" observes
    "per_robot" too (weights shared over robots: any fleet size)."""
    import torch

    from fed_server.rounds import FedConfig
    from wms_scheduler.federated import FederatedTrainer
    from wms_scheduler.ppo import PPOConfig
    from wms_scheduler.trainer import WarehouseLearner

    torch.set_num_threads(1)
    start = time.monotonic()
    ppo = PPOConfig(seed=seed, rollout_steps=plan.rollout_steps,
                    learning_rate=plan.learning_rate, network=network)
    observation = "per_robot" if network == "per_robot" else "paper"
    learners = [WarehouseLearner.create(c, plan.envs, seed, ppo, observation)
                for c in load_preset(preset)]
    if mode == "fl":
        fed = FederatedTrainer(learners, FedConfig(m_bar=m_bar, local_epochs=omega, seed=seed),
                               init_seed=seed)
        for _ in range(plan.updates // omega):
            fed.round()
    else:
        for _ in range(plan.updates):
            for ln in learners:
                ln.rollout_and_update()
    for ln in learners:
        ln.save(out / ln.config.name / "checkpoint.pt")
    return {"preset": preset, "network": network, "mode": mode, "seed": seed, "omega": omega,
            "m_bar": m_bar, "dir": str(out),
            "wall_s": time.monotonic() - start,
            "logs": {ln.config.name: _windows(ln, plan.envs) for ln in learners}}


def optimum_job(plan: Plan, out: Path) -> dict:
    """PPO on the small instance with wms_scheduler.optimal's settings (a separate process)."""
    import torch

    from wms_scheduler import optimal as opt
    from wms_scheduler.ppo import PPOConfig
    from wms_scheduler.trainer import WarehouseLearner

    torch.set_num_threads(1)
    start = time.monotonic()
    (cfg,) = load_preset("small")
    learner = WarehouseLearner.create(cfg, opt.SMALL_PPO_ENVS, 0,
                                      PPOConfig(seed=0, **opt.SMALL_PPO))
    learner.agent.total_updates = plan.optimum_updates   # the annealing's horizon
    for _ in range(plan.optimum_updates):
        learner.rollout_and_update()
    learner.save(out / cfg.name / "checkpoint.pt")
    return {"mode": "optimum", "dir": str(out), "wall_s": time.monotonic() - start}


def _optimum(job: dict, plan: Plan) -> dict:
    """./wms optimal's exact values beside PPO's mean queue (long runs from empty)."""
    from wms_scheduler import optimal as opt
    from wms_scheduler.evaluation import resolve_policies
    from wms_scheduler.runner import run_policy
    from wms_scheduler.trainer import EVAL_SEED_BASE
    from wms_tools.experiments.optimum import optimum

    configs = load_preset("small")
    exact = optimum(configs[0], opt.DEFAULT_Q_MAX)
    (policy,), _ = resolve_policies(job["dir"], configs)   # most probable action
    summary, _ = run_policy(configs * plan.optimum_copies, policy, plan.optimum_slots,
                            EVAL_SEED_BASE, warmup=plan.optimum_slots // 6)
    mean, half = mean_ci(summary.mean_queue)
    best = exact["optimal"]["mean_queue"]
    return {"optimal": best, "best_heuristic": exact["best_heuristic"],
            "heuristics": {p["name"]: p["mean_queue"] for p in exact["policies"]},
            "ppo": {"mean": mean, "ci95": half, "gap": mean / best - 1,
                    "updates": plan.optimum_updates, "train_wall_s": job["wall_s"]}}


def _windows(learner, envs: int) -> dict:
    """Per episode window: the mean over the parallel copies (they end windows together)."""
    log = learner.log
    n = len(log) // envs
    reward = np.array([e.reward for e in log[:n * envs]]).reshape(n, envs).mean(1)
    queue = np.array([e.mean_queue for e in log[:n * envs]]).reshape(n, envs).mean(1)
    return {"reward": reward.tolist(), "queue": queue.tolist()}


def run(preset: str, plan: Plan, out: Path, progress=None) -> dict:
    """Train, evaluate, and return the results (figures and RESULTS.md come from them)."""
    import torch

    # one thread: these networks are small, and torch's thread pool spinning against the
    # training processes made the evaluation 30x slower
    torch.set_num_threads(1)
    started = time.monotonic()
    om, mb = plan.omega, plan.m_bar
    jobs = [(preset, "mlp", mode, s, om, mb) for mode in ("dl", "fl") for s in range(plan.seeds)]
    jobs += [(preset, "mlp", "fl", s, o, m) for o, m in plan.ablation
             for s in range(plan.ablation_seeds)]
    jobs += [(MIXED, "per_robot", mode, s, om, mb) for mode in ("dl", "fl")
             for s in range(plan.per_robot_seeds)]
    jobs += [(preset, "per_robot", "fl", s, om, mb) for s in range(plan.per_robot_seeds)]
    done = []
    workers = min(len(jobs), max(1, len(os.sched_getaffinity(0))))
    with ProcessPoolExecutor(workers) as pool:
        futures = [pool.submit(optimum_job, plan, out / "models" / "small_optimum")]
        futures += [pool.submit(train_job, pre, mode, s, plan, o, m, out / "models" /
                                f"{pre}_{net}_{mode}_omega{o}_mbar{m}_seed{s}", net)
                    for pre, net, mode, s, o, m in jobs]
        for f in as_completed(futures):
            done.append(f.result())
            if progress:
                progress(len(done), len(futures))
    train_s = time.monotonic() - started
    configs = load_preset(preset)
    results = {"preset": preset, "plan": dataclasses.asdict(plan), "commit": _commit(),
               "train_wall_s": train_s, "warehouses": [c.name for c in configs],
               "theory": {c.name: _theory(c) for c in configs}}
    (optimum,) = [j for j in done if j["mode"] == "optimum"]
    done = [j for j in done if j["mode"] != "optimum"]
    paper = [j for j in done if j["preset"] == preset and j["network"] == "mlp"]
    main = [j for j in paper if (j["omega"], j["m_bar"]) == (plan.omega, plan.m_bar)]
    results["curves"] = _curves(main, configs)
    results["evaluation"] = _evaluate_all(main, configs, plan)
    results["ablation"] = _ablation(paper, configs, plan)
    results["grid"] = _grid(main, configs, plan)
    results["per_robot"] = _per_robot(done, preset, configs, plan)
    results["optimum"] = _optimum(optimum, plan)
    results["wall_s"] = time.monotonic() - started
    return results


def _commit() -> str:
    try:
        return subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True,
                              text=True, cwd=Path(__file__).parent).stdout.strip()
    except OSError:
        return "unknown"


def _theory(cfg) -> dict:
    a = warehouse_analysis(cfg)
    return {k: a[k] for k in ("rho", "eq7_lq", "ctmc_lq", "eq1_lq", "pooled_lq_lower")}


def _band(rows: list[list[float]]) -> dict:
    """Mean and 95% CI half-width over seeds, per episode (rows cut to the shortest)."""
    n = min(len(r) for r in rows)
    x = np.array([r[:n] for r in rows])
    ci = [mean_ci(x[:, i]) for i in range(n)]
    return {"mean": [m for m, _ in ci], "ci95": [h for _, h in ci]}


def _curves(jobs: list[dict], configs) -> dict:
    out = {}
    for mode in ("fl", "dl"):
        mine = [j for j in jobs if j["mode"] == mode]
        out[mode] = {c.name: {k: _band([j["logs"][c.name][k] for j in mine])
                              for k in ("reward", "queue")} for c in configs}
    return out


def _policy_queues(dirs: list[str], configs, episodes: int) -> list[list[float]]:
    """Per trained run, per warehouse: the mean queue over the evaluation episodes."""
    from wms_scheduler.evaluation import evaluate, resolve_policies

    per_run = []
    for d in dirs:
        pols, _ = resolve_policies(d, configs, sample=True)
        per_run.append([e.estimates["mean_queue"].mean
                        for e in evaluate(configs, pols, episodes=episodes)])
    return per_run


def _evaluate_modes(jobs: list[dict], configs, plan: Plan, modes=("fl", "dl")) -> dict:
    out = {}
    for mode in modes:
        runs = _policy_queues([j["dir"] for j in jobs if j["mode"] == mode], configs,
                              plan.eval_episodes)
        out[mode] = {c.name: dict(zip(("mean", "ci95"), mean_ci([r[i] for r in runs])),
                                  seeds=[r[i] for r in runs]) for i, c in enumerate(configs)}
    return out


def _evaluate_all(jobs: list[dict], configs, plan: Plan) -> dict:
    from wms_scheduler.evaluation import evaluate, resolve_policies

    out = _evaluate_modes(jobs, configs, plan)
    for name in ("fcfs_fastest", "nearest"):
        pols, _ = resolve_policies(name, configs)
        ev = evaluate(configs, pols, episodes=plan.eval_episodes)
        out[name] = {c.name: {"mean": e.estimates["mean_queue"].mean,
                              "ci95": e.estimates["mean_queue"].half_width}
                     for c, e in zip(configs, ev)}
    return out


def _per_robot(jobs: list[dict], preset: str, configs, plan: Plan) -> dict:
    """The shared-weights agent: FL and DL on the mixed fleets, FL on the paper's."""
    mixed_cfgs = load_preset(MIXED)
    mixed = [j for j in jobs if j["preset"] == MIXED]
    paper = [j for j in jobs if j["preset"] == preset and j["network"] == "per_robot"]
    return {"mixed_fleets": {"fleets": {c.name: c.n_robots for c in mixed_cfgs},
                             "theory": {c.name: _theory(c) for c in mixed_cfgs},
                             "evaluation": _evaluate_all(mixed, mixed_cfgs, plan)},
            "paper_fl": _evaluate_modes(paper, configs, plan, ("fl",))}


def _ablation(jobs: list[dict], configs, plan: Plan) -> list[dict]:
    rows = []
    settings = [(plan.omega, plan.m_bar), *plan.ablation]
    for om, mb in settings:
        mine = [j for j in jobs if j["mode"] == "fl" and (j["omega"], j["m_bar"]) == (om, mb)]
        mine = sorted(mine, key=lambda j: j["seed"])[:plan.ablation_seeds]
        runs = _policy_queues([j["dir"] for j in mine], configs, plan.eval_episodes)
        rows.append({"omega": om, "m_bar": mb, "seeds": len(mine), "queue": {
            c.name: dict(zip(("mean", "ci95"), mean_ci([r[i] for r in runs])))
            for i, c in enumerate(configs)}})
    return rows


def _grid(jobs: list[dict], configs, plan: Plan) -> dict:
    """Mean queue over lambda_I x lambda_O for FL and DL (mean over seeds), per warehouse."""
    from wms_scheduler.evaluation import evaluate, resolve_policies

    points = [(li, lo) for li in GRID for lo in GRID]
    out = {"rates_per_min": list(GRID)}
    for mode in ("fl", "dl"):
        per_seed = []
        for j in (j for j in jobs if j["mode"] == mode):
            grid_cfgs = [dataclasses.replace(c, rate_storage_per_min=float(li),
                                             rate_retrieval_per_min=float(lo))
                         for c in configs for li, lo in points]
            trained, _ = resolve_policies(j["dir"], configs, sample=True)
            pols = [p for p in trained for _ in points]
            ev = evaluate(grid_cfgs, pols, episodes=plan.grid_episodes)
            per_seed.append(np.array([e.estimates["mean_queue"].mean for e in ev]))
        mean = np.mean(per_seed, axis=0).reshape(len(configs), len(GRID), len(GRID))
        out[mode] = {c.name: mean[i].tolist() for i, c in enumerate(configs)}
    rho = [[warehouse_analysis(dataclasses.replace(c, rate_storage_per_min=float(li),
                                                   rate_retrieval_per_min=float(lo)))["rho"]
            for li, lo in points] for c in configs]
    out["rho"] = {c.name: np.reshape(r, (len(GRID), len(GRID))).tolist()
                  for c, r in zip(configs, rho)}
    return out

