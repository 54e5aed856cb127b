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
from wms_tools.experiments.report import half_width

GRID = tuple(range(1, 7))   # lambda_I and lambda_O per minute, Figs 7-8


@dataclasses.dataclass(frozen=True)
class Plan:
    seeds: int = 5
    episodes: int = 5000       # per warehouse, of episode_slots slots: the paper's budget
    profile: str = "fast"      # wms_scheduler.trainer.PROFILES: copies and PPO batch
    envs: int = 256            # parallel copies of each warehouse
    rollout_steps: int = 64
    omega: int = 1             # FL local epochs per round
    m_bar: int = 3             # FL warehouses per round
    eval_episodes: int = 30
    grid_episodes: int = 4
    ablation: tuple = ((4, 3), (1, 1))   # (Omega, M-bar) besides the main one
    ablation_seeds: int = 2
    ablation_episodes: int = 1000        # a fifth of the budget: the ablation compares
    per_robot_seeds: int = 1   # the shared-weights agent: mixed fleets, and paper beside MLP
    per_robot_episodes: int = 400        # its network costs about 8x the MLP's per step
    reference: bool = True     # the rollout policy (wms_scheduler.rollout) beside them
    curve_window: int = 250    # Figs 4-5: moving average over this many episodes
    curve_stride: int = 10     # and one point every this many
    optimum_updates: int = 150  # PPO on config/small.yaml against ./wms optimal's optimum
    optimum_copies: int = 1024  # evaluation: copies x slots (after a warm-up of slots / 6)
    optimum_slots: int = 1800

    def updates(self, episodes: int, episode_slots: int, omega: int = 1) -> int:
        """PPO updates per warehouse for at least `episodes` whole episodes (each copy
        runs whole episodes; a multiple of omega, so FL runs whole rounds)."""
        slots = -(-episodes // self.envs) * episode_slots    # per copy
        rounds = -(-slots // (self.rollout_steps * omega))
        return max(1, rounds) * omega


QUICK = Plan(seeds=2, episodes=8, envs=8, rollout_steps=64, eval_episodes=6, grid_episodes=1,
             ablation=((2, 3), (1, 1)), ablation_seeds=1, ablation_episodes=4,
             per_robot_seeds=1, per_robot_episodes=4, curve_window=2, curve_stride=1,
             optimum_updates=10, optimum_copies=64, optimum_slots=600)

MIXED = "mixed_fleets"   # config/mixed_fleets.yaml: 6, 10 and 14 robots


def train_job(preset: str, mode: str, seed: int, plan: Plan, omega: int, m_bar: int,
              out: Path, network: str = "mlp", episodes: int | None = None) -> dict:
    """One training run of all warehouses (a separate process): saves the checkpoints
    under `out` and returns the per-episode logs. network "per_robot" observes
    "per_robot" too (weights shared over robots: any fleet size)."""
    import torch

    from fed_server.rounds import FedConfig
    from wms_scheduler.federated import FederatedTrainer
    from wms_scheduler.trainer import PROFILES, learners_for

    torch.set_num_threads(1)
    start = time.monotonic()
    ppo = PROFILES[plan.profile].ppo(seed=seed, rollout_steps=plan.rollout_steps,
                                     network=network)
    observation = "per_robot" if network == "per_robot" else "paper"
    configs = load_preset(preset)
    updates = plan.updates(plan.episodes if episodes is None else episodes,
                           configs[0].episode_slots, omega)
    learners = learners_for(configs, plan.envs, seed, ppo, observation)
    if mode == "fl":
        fed = FederatedTrainer(learners, FedConfig(m_bar=m_bar, local_epochs=omega, seed=seed),
                               init_seed=seed)
        for _ in range(updates // omega):
            fed.round()
    else:
        for _ in range(updates):
            for ln in learners:
                ln.rollout_and_update()
    for ln in learners:
        ln.save(out / ln.config.name / "checkpoint.pt")
    return {"preset": preset, "network": network, "mode": mode, "seed": seed, "omega": omega,
            "m_bar": m_bar, "dir": str(out), "updates": updates,
            "episodes": min(ln.episodes for ln in learners),
            "env_steps": sum(ln.agent.steps for ln in learners),
            "wall_s": time.monotonic() - start,
            "logs": {ln.config.name: _episodes(ln) for ln in learners}}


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


def _episodes(learner) -> dict:
    """Every episode's reward and mean queue, in the order they ended (the parallel copies
    end theirs together, one after another in the log)."""
    return {"reward": [e.reward for e in learner.log],
            "queue": [e.mean_queue for e in learner.log]}


def run(preset: str, plan: Plan, out: Path, progress=None) -> dict:
    """Train, evaluate, and return the results (figures and RESULTS.md come from them)."""
    import torch

    # one thread: these networks are small, and torch's thread pool spinning against the
    # training processes made the evaluation 30x slower
    torch.set_num_threads(1)
    started = time.monotonic()
    om, mb = plan.omega, plan.m_bar
    jobs = [(preset, "mlp", mode, s, om, mb, plan.episodes) for mode in ("dl", "fl")
            for s in range(plan.seeds)]
    jobs += [(preset, "mlp", "fl", s, o, m, plan.ablation_episodes) for o, m in plan.ablation
             for s in range(plan.ablation_seeds)]
    jobs += [(MIXED, "per_robot", mode, s, om, mb, plan.per_robot_episodes)
             for mode in ("dl", "fl") for s in range(plan.per_robot_seeds)]
    jobs += [(preset, "per_robot", "fl", s, om, mb, plan.per_robot_episodes)
             for s in range(plan.per_robot_seeds)]
    # the longest first, so the pool's two workers end together
    jobs.sort(key=lambda j: -j[-1] * (5 if j[1] == "per_robot" else 1))
    done = []
    workers = min(len(jobs), max(1, len(os.sched_getaffinity(0))))
    with ProcessPoolExecutor(workers) as pool:
        futures = [pool.submit(optimum_job, plan, out / "models" / "small_optimum")]
        futures += [pool.submit(train_job, pre, mode, s, plan, o, m, out / "models" /
                                f"{pre}_{net}_{mode}_omega{o}_mbar{m}_seed{s}", net, ep)
                    for pre, net, mode, s, o, m, ep in jobs]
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
    results["model"] = _export_model(main, out / "model" / f"{Path(preset).stem}.npz")
    results["training"] = {"jobs": len(done), "env_steps": sum(j["env_steps"] for j in done),
                           "main_updates": main[0]["updates"] if main else 0,
                           "main_episodes": min(j["episodes"] for j in main) if main else 0}
    results["curves"] = _curves(main, configs, plan)
    results["paired"] = _paired(main, configs, plan)
    results["evaluation"] = _evaluate_all(main, configs, plan, reference=plan.reference)
    results["quality"] = _quality(results["evaluation"], configs)
    results["ablation"] = _ablation(paper, configs, plan)
    results["grid"] = _grid(main, configs, plan)
    results["per_robot"] = _per_robot(done, preset, configs, plan)
    results["optimum"] = _optimum(optimum, plan)
    results["wall_s"] = time.monotonic() - started
    return results


def _export_model(jobs: list[dict], path: Path) -> dict | None:
    """The federated model of the first FL seed, as a policy checkpoint (agent, observation,
    warehouse: arrays and JSON, no pickle) that `./wms demo` federates on from. After the
    last round every selected warehouse holds the global weights; warehouse 1's file also
    carries its observation statistics, which the weights were trained with."""
    from wms_scheduler.trainer import load_agent, save_checkpoint

    fl = sorted((j for j in jobs if j["mode"] == "fl"), key=lambda j: j["seed"])
    if not fl:
        return None
    source = Path(fl[0]["dir"]) / "warehouse_1" / "checkpoint.pt"
    # the agent and what it was trained on; the environments' state (256 copies) stays
    agent, state = load_agent(source)
    path.parent.mkdir(parents=True, exist_ok=True)
    save_checkpoint(path, {"agent": agent.state_dict(), "observation": state["observation"],
                           "config": state["config"]})
    return {"file": path.name, "from": str(source.relative_to(path.parent.parent)),
            "seed": fl[0]["seed"], "mode": "fl", "bytes": path.stat().st_size}


def rederive(results: dict, preset: str) -> dict:
    """A finished run's results with what is computed from its evaluation recomputed by
    this code (the quality table), nothing trained or evaluated again; "report_commit"
    says which code did it."""
    results = dict(results)
    results["quality"] = _quality(results["evaluation"], load_preset(preset))
    results["report_commit"] = _commit()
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


def _smoothed(y: list[float], window: int, stride: int) -> tuple[list[int], list[float]]:
    """Moving average over `window` episodes, one point every `stride`: (episode, value)."""
    y = np.asarray(y, float)
    w = max(1, min(window, len(y)))
    avg = np.convolve(y, np.ones(w) / w, mode="valid")[::stride]
    return list(range(w, w + stride * len(avg), stride)), avg.tolist()


def _curves(jobs: list[dict], configs, plan: Plan) -> dict:
    """Figs 4-5: every episode of every seed, smoothed, then mean and band over seeds."""
    out: dict = {"window": plan.curve_window, "stride": plan.curve_stride}
    for mode in ("fl", "dl"):
        mine = [j for j in jobs if j["mode"] == mode]
        out[mode] = {}
        for c in configs:
            out[mode][c.name] = {}
            for k in ("reward", "queue"):
                series = [_smoothed(j["logs"][c.name][k], plan.curve_window, plan.curve_stride)
                          for j in mine]
                band = _band([v for _, v in series])
                band["episode"] = series[0][0][:len(band["mean"])]
                out[mode][c.name][k] = band
    return out


def _paired(jobs: list[dict], configs, plan: Plan) -> dict:
    """The paper's claims over seeds: seed s's FL run against seed s's DL run (the same
    initial model and training seeds), on the last tenth of the episodes."""
    by_seed = {m: {j["seed"]: j for j in jobs if j["mode"] == m} for m in ("fl", "dl")}
    seeds = sorted(set(by_seed["fl"]) & set(by_seed["dl"]))
    out = {"seeds": seeds, "tail": "the last 10% of each run's episodes"}
    for c in configs:
        out[c.name] = {}
        for k in ("reward", "queue"):
            tails = {m: [float(np.mean(by_seed[m][s]["logs"][c.name][k][
                -max(1, len(by_seed[m][s]["logs"][c.name][k]) // 10):])) for s in seeds]
                for m in ("fl", "dl")}
            diff = np.subtract(tails["fl"], tails["dl"])
            mean, half = mean_ci(diff) if len(diff) else (float("nan"), float("nan"))
            out[c.name][k] = {"fl": tails["fl"], "dl": tails["dl"],
                              "fl_minus_dl": {"mean": mean, "ci95": half}}
    return out


#: what every evaluation reports beside the after-decision mean queue
EXTRA_MEASURES = ("time_avg_queue", "mean_wait_s")
#: the heuristics every evaluation reports, and the non-learning reference
HEURISTIC_ROWS = ("fcfs_fastest", "nearest")
REFERENCE = "rollout"


def _summary(ev) -> dict:
    """One evaluation's mean queue (after each decision), its time average and the mean
    wait, each with the 95% CI over episodes."""
    out = {"mean": ev.estimates["mean_queue"].mean,
           "ci95": ev.estimates["mean_queue"].half_width}
    for key in EXTRA_MEASURES:
        if key in ev.estimates:
            out[key] = {"mean": ev.estimates[key].mean, "ci95": ev.estimates[key].half_width}
    return out


def _policy_runs(dirs: list[str], configs, episodes: int, sample: bool) -> list[list[dict]]:
    """Per trained run, per warehouse: its evaluation summary."""
    from wms_scheduler.evaluation import evaluate, resolve_policies

    per_run = []
    for d in dirs:
        pols, _ = resolve_policies(d, configs, sample=sample)
        per_run.append([_summary(e) for e in evaluate(configs, pols, episodes=episodes)])
    return per_run


def _over_seeds(runs: list[list[dict]], i: int) -> dict:
    """Mean over seeds +- 95% CI over seeds of warehouse i, for each measure."""
    mean, half = mean_ci([r[i]["mean"] for r in runs])
    out = {"mean": mean, "ci95": half, "seeds": [r[i]["mean"] for r in runs]}
    for key in EXTRA_MEASURES:
        if runs and key in runs[0][i]:
            m, h = mean_ci([r[i][key]["mean"] for r in runs])
            out[key] = {"mean": m, "ci95": h}
    return out


def _evaluate_modes(jobs: list[dict], configs, plan: Plan, modes=("fl", "dl")) -> dict:
    """Each mode's policies sampling their actions (as trained) and, as "<mode>_greedy",
    taking each robot's most probable action."""
    out = {}
    for mode in modes:
        dirs = [j["dir"] for j in sorted(jobs, key=lambda j: j["seed"]) if j["mode"] == mode]
        for key, sample in ((mode, True), (f"{mode}_greedy", False)):
            runs = _policy_runs(dirs, configs, plan.eval_episodes, sample)
            out[key] = {c.name: _over_seeds(runs, i) for i, c in enumerate(configs)}
    return out


def _evaluate_all(jobs: list[dict], configs, plan: Plan, reference: bool = False) -> dict:
    from wms_scheduler.evaluation import evaluate, resolve_policies

    out = _evaluate_modes(jobs, configs, plan)
    names = HEURISTIC_ROWS + ((REFERENCE,) if reference else ())
    for name in names:
        pols, _ = resolve_policies(name, configs)
        ev = evaluate(configs, pols, episodes=plan.eval_episodes)
        out[name] = {c.name: _summary(e) for c, e in zip(configs, ev)}
    return out


def _quality(ev: dict, configs) -> dict:
    """Issue 9's test: each trained policy's mean queue minus the best heuristic's, over
    seeds (every seed is evaluated on the same episodes as the heuristics: paired), and
    the share of the gap between the best heuristic and the rollout reference it closes
    (only where the reference is below the heuristic by more than its CI: a share of a gap
    within the noise means nothing)."""
    out = {}
    for c in configs:
        best = min(HEURISTIC_ROWS, key=lambda k: ev[k][c.name]["mean"])
        b = ev[best][c.name]["mean"]
        row = {"best_heuristic": best, "best_heuristic_mean": b}
        ref = ev.get(REFERENCE, {}).get(c.name)
        for key in ("fl", "fl_greedy", "dl", "dl_greedy"):
            seeds = np.asarray(ev[key][c.name]["seeds"]) - b
            mean, half = mean_ci(seeds)
            row[key] = {"minus_best": {"mean": mean, "ci95": half},
                        "no_worse": bool(mean - half <= 0) if half == half else None}
            if ref is not None and b - ref["mean"] > half_width(ref):   # a gap the CI sees
                row[key]["gap_closed"] = (b - ev[key][c.name]["mean"]) / (b - ref["mean"])
        if ref is not None:
            row["reference_minus_best"] = ref["mean"] - b
            row["reference_below_best"] = bool(b - ref["mean"] > half_width(ref))
        out[c.name] = row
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
        runs = _policy_runs([j["dir"] for j in mine], configs, plan.eval_episodes, True)
        rows.append({"omega": om, "m_bar": mb, "seeds": len(mine),
                     "episodes": min((j["episodes"] for j in mine), default=0),
                     "queue": {c.name: _over_seeds(runs, i) for i, c in enumerate(configs)}})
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

