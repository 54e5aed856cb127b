"""Our PPO against stable-baselines3's, trained on the same warehouse, side by side.

Used by ``./wms bench --only ppo``. Every trainer learns config/paper.yaml warehouse 1 for
the same number of env steps (``updates`` x rollout_steps x envs), with the same network
and hyperparameters (``wms_scheduler.ppo.PPOConfig``, Table I), and is then evaluated
deterministically on the same held-out seeds. The trainers:

``ours_batched``  ``WarehouseLearner.create`` + ``rollout_and_update``: our PPO on
                  ``WarehouseVecEnv`` (N copies stepped together by one numpy engine): the
                  way ``./wms train`` runs.
``ours_fast``     the same, with the "fast" profile's update (16 minibatches per epoch,
                  its learning rate; wms_scheduler.trainer.PROFILES) on the same copies
                  and rollouts: whether the fast setting learns as Table I's does.
``ours_gym``      our PPO on N ``WarehouseEnv`` Gymnasium environments stepped one after
                  another by ``GymVecEnv``: the same environment as the SB3 runs, so the
                  gap between the two "ours" rows is what the batched engine buys.
``sb3_maskable``  sb3-contrib's MaskablePPO on N ``WarehouseEnv`` in a DummyVecEnv under
                  VecNormalize set as our normalisation (``sb3_normalizer``); masks from
                  ``WarehouseEnv.action_masks`` (MultiDiscrete masks: the (K, 3) mask
                  flattened to 3K). The like-for-like peer: it masks invalid actions as our
                  agent does.
``sb3_ppo``       stable-baselines3's PPO, the same but without masks (busy robots and
                  empty queues are refused by the engine instead). Same speed question,
                  different learning problem: shown for the speed of plain SB3.

Same for all: N parallel environments, policy and value networks obs -> 128 tanh x 3
(separate, orthogonal init, output gains 0.01 and 1), Adam (eps 1e-5) at lr 1e-4,
rollout 256 steps per environment, minibatch 20, 4 epochs, gamma 0.995, GAE 0.95, clip 0.1,
entropy 0.01, max grad norm 0.5, advantages normalised per minibatch, observations
normalised by a running mean/std clipped at 10, rewards (PPOConfig.norm_reward) divided
by the running std of the discounted return, truncation (the episode's time limit)
bootstrapped with the final observation's value, torch on 1 thread, CPU. Where the two
losses are written differently, the SB3 arguments are chosen so that the objective is the
same (see ``sb3_kwargs``): SB3's value loss is mean((R - V)^2), ours 0.5 x that, so SB3
gets vf_coef / 2; SB3 clips the value prediction around the old one (clip_range_vf =
clip 0.1) and regresses the clipped one, ours takes the larger of the clipped and the
unclipped loss (CleanRL's form): the one difference left in the loss (the others, in how
actions are drawn and the training environments seeded: ``_differences``).

Measured per trainer, each in its own Python process (so one's memory does not count for
the next, and each starts from the same cold state): wall time of the training alone
(not imports and set-up), hence env-steps/s; the split of that time into environment
stepping (with mask queries), the rest of the rollout (policy forward, sampling, buffers)
and the updates; peak RSS (VmHWM of /proc/self/status at the end of training: torch's
tensors are not seen by tracemalloc) and the RSS before training (imports, model); and the
learning result: the trained policy scheduling ``eval_warehouses`` warehouses for
``eval_slots`` slots on ``wms_scheduler.runner.run_policy`` from empty, seeds from
``EVAL_SEED_BASE`` (arrivals do not depend on the policy, so all policies see the same
tasks), deterministic actions, mean queue after each decision per warehouse; its mean and
95% CI over the warehouses, and the paired difference to ``ours_batched``.

Nothing here asserts a time: the verdict on the 3x target is data in the JSON.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import NamedTuple

import numpy as np

TRAINERS = ("ours_batched", "ours_fast", "ours_gym", "sb3_maskable", "sb3_ppo")
LIKE_FOR_LIKE = "sb3_maskable"
TARGET_SPEEDUP = 3.0


@dataclass(frozen=True)
class RunSpec:
    """One training run, as handed to its subprocess."""

    trainer: str
    preset: str = "paper"
    warehouse: int = 0
    """index into the preset's warehouses"""
    envs: int = 8
    """parallel copies of the warehouse (the same for every trainer)"""
    updates: int = 20
    """PPO updates: env steps = updates x rollout_steps x envs"""
    seed: int = 0
    eval_warehouses: int = 32
    eval_slots: int = 720
    threads: int = 1
    """torch threads: the networks are small, and the machine's cores are shared"""
    profile: str = "paper"
    """wms_scheduler.trainer.PROFILES: the PPO batch (minibatches, learning rate)"""
    rollout_steps: int | None = None
    """None: the profile's"""

    def steps(self, rollout_steps: int) -> int:
        return self.updates * rollout_steps * self.envs


# Hyperparameters ---------------------------------------------------------------------
def ppo_config(spec: RunSpec):
    """The spec's profile (Table I for "paper"), with its rollout length if it sets one."""
    from wms_scheduler.trainer import PROFILES

    extra = {} if spec.rollout_steps is None else {"rollout_steps": spec.rollout_steps}
    return PROFILES[spec.profile].ppo(seed=spec.seed, **extra)


def sb3_kwargs(c, envs: int = 1) -> dict:
    """SB3 (Maskable)PPO arguments with the same objective as our PPOConfig c on `envs`
    parallel environments (the minibatch size can depend on the batch)."""
    from torch import nn

    return {
        "learning_rate": c.learning_rate, "n_steps": c.rollout_steps,
        "batch_size": c.samples_per_minibatch(c.batch_size(envs)),
        "n_epochs": c.update_epochs, "gamma": c.gamma,
        "gae_lambda": c.gae_lambda, "clip_range": c.clip_coef,
        "clip_range_vf": c.clip_coef if c.clip_vloss else None,
        "normalize_advantage": c.norm_adv, "ent_coef": c.ent_coef,
        # SB3's value loss is mse, ours 0.5 x mse (CleanRL's): half the weight, same loss
        "vf_coef": c.vf_coef / 2, "max_grad_norm": c.max_grad_norm,
        "policy_kwargs": {"net_arch": {"pi": list(c.hidden), "vf": list(c.hidden)},
                          "activation_fn": nn.Tanh, "ortho_init": True},
        "device": "cpu", "seed": c.seed, "verbose": 0,
    }


def sb3_normalizer(venv, c):
    """VecNormalize doing what our PPO does to observations and rewards under config c:
    observations by a running mean/std clipped at 10; rewards (when c.norm_reward) divided
    by the running std of the discounted return, not clipped (ours does not clip them)."""
    from stable_baselines3.common.vec_env import VecNormalize

    return VecNormalize(venv, norm_obs=c.norm_obs, norm_reward=c.norm_reward, clip_obs=10.0,
                        clip_reward=float("inf"), gamma=c.gamma, epsilon=1e-8)


def _differences(c) -> list[str]:
    out = ["value clipping: SB3 regresses the clipped value prediction only; ours takes "
           "max(clipped, unclipped) loss (CleanRL)" if c.clip_vloss else
           "no value clipping on either side"]
    if c.anneal_lr:
        out.append("ours anneals the learning rate, SB3 here does not")
    out.append("action sampling: ours Gumbel-max with its own generator, SB3 "
               "torch.distributions.Categorical per robot: same distribution, other draws")
    out.append("training environments: ours_batched runs WarehouseVecEnv as ./wms train "
               "does (one engine seeded for all N copies; its episode rule: "
               "wms_scheduler/env.py), the Gymnasium runs N WarehouseEnv (copy i seeded "
               "seed + i, each restarting empty every episode_slots slots)")
    return out


# Child: one trainer in this process --------------------------------------------------
class Trained(NamedTuple):
    """What a trainer hands back: the policy for evaluation and its measurements."""

    policy: Callable     # (view, mask) -> actions, deterministic
    env_steps: int
    wall_s: float        # training only
    cpu_s: float
    env_s: float         # environment steps, resets, mask queries
    update_s: float      # PPO updates
    rss_before: int | None


def _status_bytes(key: str) -> int | None:
    """VmHWM / VmRSS of this process in bytes (Linux); None elsewhere."""
    try:
        for line in Path("/proc/self/status").read_text().splitlines():
            if line.startswith(key + ":"):
                return int(line.split()[1]) * 1024
    except (OSError, ValueError):
        pass
    return None


def _timed(fn, totals: dict, key: str):
    """fn, adding its wall time to totals[key] on every call."""

    def call(*args, **kwargs):
        t0 = time.perf_counter()
        try:
            return fn(*args, **kwargs)
        finally:
            totals[key] += time.perf_counter() - t0

    return call


def _train_ours(spec: RunSpec, cfg, gym_env: bool):
    from wms_scheduler.env import GymVecEnv, WarehouseEnv
    from wms_scheduler.ppo import PPO
    from wms_scheduler.trainer import WarehouseLearner, agent_policy, train_seed

    c = ppo_config(spec)
    split = {"env_s": 0.0, "update_s": 0.0}
    if gym_env:
        env = GymVecEnv([WarehouseEnv(cfg) for _ in range(spec.envs)],
                        seed=train_seed(spec.seed, cfg.warehouse_id))
        agent = PPO(env.obs_dim, env.nvec, c)
        obs, mask = env.reset()
    else:
        learner = WarehouseLearner.create(cfg, spec.envs, spec.seed, c, "paper")
        env, agent = learner.env, learner.agent
    # instance attributes shadow the methods: the trainer's own loop runs, timed in parts
    env.step = _timed(env.step, split, "env_s")
    agent.update = _timed(agent.update, split, "update_s")
    rss0 = _status_bytes("VmRSS")
    cpu0, start = time.process_time(), time.perf_counter()
    for _ in range(spec.updates):
        if gym_env:  # rollout_and_update's loop, without its episode log (it reads
            # info["queue"], which GymVecEnv does not pass on)
            while not agent.ready:
                action = agent.act(obs, mask)
                obs, mask, r, term, trunc, info = env.step(action)
                agent.record(r, term, trunc, info.get("final_obs"))
            agent.update(obs)
        else:
            learner.rollout_and_update()
    return Trained(agent_policy(agent, "paper", cfg.layout, "most_probable"), agent.steps,
                   time.perf_counter() - start, time.process_time() - cpu0, split["env_s"],
                   split["update_s"], rss0)


class _Split:
    """SB3 timing: a VecEnv wrapper timing the environments (steps, resets, mask queries)
    and a callback timing each rollout; the rest of learn() is the updates."""

    def __init__(self):
        self.totals = {"env_s": 0.0, "rollout_s": 0.0}

    def wrap(self, venv):
        from stable_baselines3.common.vec_env import VecEnvWrapper

        totals = self.totals

        class Timed(VecEnvWrapper):
            def reset(self):
                return _timed(self.venv.reset, totals, "env_s")()

            def step_wait(self):
                return _timed(self.venv.step_wait, totals, "env_s")()

            def env_method(self, *args, **kwargs):
                return _timed(self.venv.env_method, totals, "env_s")(*args, **kwargs)

        return Timed(venv)

    def callback(self):
        from stable_baselines3.common.callbacks import BaseCallback

        totals = self.totals

        class Rollouts(BaseCallback):
            def _on_rollout_start(self) -> None:
                self._t0 = time.perf_counter()

            def _on_rollout_end(self) -> None:
                totals["rollout_s"] += time.perf_counter() - self._t0

            def _on_step(self) -> bool:
                return True

        return Rollouts()


def _train_sb3(spec: RunSpec, cfg, masked: bool):
    from stable_baselines3 import PPO as SB3PPO
    from stable_baselines3.common.vec_env import DummyVecEnv

    from wms_scheduler.env import WarehouseEnv
    from wms_scheduler.observation import encode
    from wms_scheduler.trainer import train_seed

    c = ppo_config(spec)
    kwargs = sb3_kwargs(c, spec.envs)
    kwargs["seed"] = train_seed(spec.seed, cfg.warehouse_id)  # DummyVecEnv: copy i, seed + i
    split = _Split()
    venv = DummyVecEnv([lambda: WarehouseEnv(cfg) for _ in range(spec.envs)])
    venv = sb3_normalizer(split.wrap(venv), c)
    if masked:
        from sb3_contrib import MaskablePPO

        model = MaskablePPO("MlpPolicy", venv, **kwargs)
    else:
        model = SB3PPO("MlpPolicy", venv, **kwargs)
    steps = spec.steps(c.rollout_steps)
    rss0 = _status_bytes("VmRSS")
    cpu0, start = time.process_time(), time.perf_counter()
    model.learn(total_timesteps=steps, callback=split.callback(), progress_bar=False)
    wall, cpu = time.perf_counter() - start, time.process_time() - cpu0
    venv.training = False  # evaluation: the normaliser's statistics stay as trained

    def policy(view, mask):
        obs = venv.normalize_obs(encode("paper", view, cfg.layout)).astype(np.float32)
        extra = {"action_masks": mask.reshape(len(mask), -1)} if masked else {}
        action, _ = model.predict(obs, deterministic=True, **extra)
        return np.asarray(action, np.int8).reshape(mask.shape[:2])

    t = split.totals
    return Trained(policy, int(model.num_timesteps), wall, cpu, t["env_s"],
                   wall - t["rollout_s"], rss0)


def run_child(spec: RunSpec) -> dict:
    """Train, measure and evaluate one trainer in this process."""
    import torch

    from sim_warehouse.config import load_preset
    from wms_scheduler.runner import run_policy
    from wms_scheduler.trainer import EVAL_SEED_BASE

    torch.set_num_threads(spec.threads)
    cfg = load_preset(spec.preset)[spec.warehouse]
    if spec.trainer in ("ours_batched", "ours_fast", "ours_gym"):
        t = _train_ours(spec, cfg, spec.trainer == "ours_gym")
    elif spec.trainer in ("sb3_maskable", "sb3_ppo"):
        t = _train_sb3(spec, cfg, spec.trainer == "sb3_maskable")
    else:
        raise ValueError(f"trainer {spec.trainer!r}: expected one of {', '.join(TRAINERS)}")
    peak = _status_bytes("VmHWM")  # before evaluation, which is not part of training
    summary, _ = run_policy([cfg] * spec.eval_warehouses, t.policy, spec.eval_slots,
                            seed=EVAL_SEED_BASE + spec.seed)
    return {
        "trainer": spec.trainer, "env_steps": t.env_steps, "wall_s": t.wall_s,
        "env_steps_per_s": t.env_steps / t.wall_s, "cpu_s": t.cpu_s,
        "env_steps_per_cpu_s": t.env_steps / t.cpu_s,
        "time_split_s": {"env": t.env_s, "rollout_other": t.wall_s - t.env_s - t.update_s,
                         "update": t.update_s},
        "peak_rss_bytes": peak, "rss_before_training_bytes": t.rss_before,
        "eval_mean_queue": summary.mean_queue.tolist(),
        "torch_threads": torch.get_num_threads(),
    }


# Parent: every trainer in its own process ----------------------------------------------
def run_trainer(spec: RunSpec, timeout_s: float = 1800) -> dict:
    """run_child(spec) in a fresh Python process."""
    return run_in_process("wms_tools.bench.ppo", asdict(spec), spec.threads, timeout_s)


def run_in_process(module: str, spec: dict, threads: int, timeout_s: float = 1800) -> dict:
    """`python -m module json(spec)` in a fresh process (so one run's memory and warm
    caches do not count for the next); its JSON is the last line it prints."""
    from wms_tools.launch import workspace

    cmd = [sys.executable, "-m", module, json.dumps(spec)]
    env = workspace.runtime_env(os.environ)
    env["OMP_NUM_THREADS"] = str(threads)  # before torch starts its pools
    run = subprocess.run(cmd, cwd=workspace.ROOT, env=env, capture_output=True, text=True,
                         timeout=timeout_s)
    if run.returncode != 0:
        raise RuntimeError(f"ppo bench, {module} {spec}: exit {run.returncode}: "
                           f"{run.stderr[-2000:]}")
    return json.loads(run.stdout.strip().splitlines()[-1])


def _ci(x) -> dict:
    from sim_warehouse.stats import mean_ci

    m, half = mean_ci(x)
    return {"mean": m, "ci95_half": half}


def reference_policies(spec: RunSpec) -> dict:
    """Heuristics on the evaluation seeds, for the scale of the learned queues."""
    from sim_warehouse.config import load_preset
    from wms_scheduler.policy_spec import resolve
    from wms_scheduler.runner import run_policy
    from wms_scheduler.trainer import EVAL_SEED_BASE

    cfg = load_preset(spec.preset)[spec.warehouse]
    out = {}
    for name in ("fcfs_fastest", "random"):
        (policy,), _ = resolve(name, [cfg], seed=spec.seed)
        summary, _ = run_policy([cfg] * spec.eval_warehouses, policy, spec.eval_slots,
                                seed=EVAL_SEED_BASE + spec.seed)
        out[name] = _ci(summary.mean_queue)
    return out


def learning_verdict(diff: dict) -> str:
    """'same', 'ours_better', 'ours_worse' or 'unknown' from the paired (peer - ours) queue
    difference {"mean", "ci95_half"}: a lower queue is better."""
    m, half = diff["mean"], diff["ci95_half"]
    if half is None or not np.isfinite(half):
        return "unknown"
    if abs(m) <= half:
        return "same"
    return "ours_better" if m > 0 else "ours_worse"


def compare(base: RunSpec, trainers: tuple[str, ...] = TRAINERS, log=None) -> dict:
    """Every trainer on the same spec, one after another; speeds, memory, queues, verdict."""
    from sim_warehouse.config import load_preset

    c = ppo_config(base)
    cfg = load_preset(base.preset)[base.warehouse]
    runs, queues = {}, {}
    for name in trainers:
        if log:
            log(f"ppo: {name}, {base.steps(c.rollout_steps)} env steps")
        spec = RunSpec(**{**asdict(base), "trainer": name})
        if name == "ours_fast":   # the same copies and rollout, the fast profile's update
            spec = RunSpec(**{**asdict(spec), "profile": "fast",
                              "rollout_steps": c.rollout_steps})
        r = run_trainer(spec)
        queues[name] = np.asarray(r["eval_mean_queue"])
        r["eval_mean_queue"] = _ci(queues[name])
        runs[name] = r
    ref = runs.get("ours_batched")
    if ref is not None:
        for name, r in runs.items():
            if name != "ours_batched":
                r["speedup_of_ours_batched"] = ref["env_steps_per_s"] / r["env_steps_per_s"]
                r["cpu_speedup_of_ours_batched"] = (ref["env_steps_per_cpu_s"]
                                                    / r["env_steps_per_cpu_s"])
                # paired: the evaluation warehouses see the same tasks under every policy
                r["eval_queue_minus_ours"] = _ci(queues[name] - queues["ours_batched"])
    out = {
        "params": {**asdict(base), "trainer": list(trainers), "warehouse_name": cfg.name,
                   "env_steps": base.steps(c.rollout_steps),
                   "ppo": asdict(c) | {"hidden": list(c.hidden)},
                   "sb3_kwargs": {k: (v if k != "policy_kwargs" else
                                      {**v, "activation_fn": v["activation_fn"].__name__})
                                  for k, v in sb3_kwargs(c, base.envs).items()},
                   "differences": _differences(c)},
        "notes": {
            "env_steps_per_s": "env steps (all parallel copies) / wall time of training "
                               "(rollouts and updates; not imports, set-up, evaluation)",
            "env_steps_per_cpu_s": "the same over the process's CPU time (all its threads): "
                                   "less sensitive than wall time to other load on a "
                                   "shared machine, as one process uses one core",
            "time_split_s": "env: environment steps, resets and mask queries; update: PPO "
                            "updates (GAE, epochs of minibatches); rollout_other: the rest "
                            "of collection (observation normalisation, policy forward, "
                            "sampling, storing)",
            "peak_rss_bytes": "VmHWM of the trainer's own process at the end of training "
                              "(imports, model, buffers, everything torch allocated)",
            "eval_mean_queue": f"mean queue after each decision over {base.eval_slots} slots "
                               f"from empty, deterministic policy; mean and 95% CI over "
                               f"{base.eval_warehouses} evaluation warehouses",
            "eval_queue_minus_ours": "paired difference (this trainer - ours_batched) per "
                                     "evaluation warehouse: mean and 95% CI",
            "like_for_like": f"{LIKE_FOR_LIKE}: masks invalid actions as ours does",
            "one_training_seed": "each trainer learns once, from one seed: the spread of the "
                                 "learned queue over training seeds is not measured here",
        },
        "runs": runs,
        "reference_policies": reference_policies(base),
    }
    peer = runs.get(LIKE_FOR_LIKE)
    if ref is not None and peer is not None:
        learning = learning_verdict(peer["eval_queue_minus_ours"])
        out["target"] = {
            "speedup_wanted": TARGET_SPEEDUP, "peer": LIKE_FOR_LIKE,
            "speedup": peer["speedup_of_ours_batched"],
            "speedup_met": peer["speedup_of_ours_batched"] >= TARGET_SPEEDUP,
            "cpu_speedup": peer["cpu_speedup_of_ours_batched"],
            "learning": learning,
            "learning_rule": "paired 95% CI of (peer - ours) mean queue: 'same' if it "
                             "contains 0, 'ours_better' if above 0, 'ours_worse' if below",
            "met": peer["speedup_of_ours_batched"] >= TARGET_SPEEDUP
                   and learning in ("same", "ours_better"),
        }
    return out


if __name__ == "__main__":
    print(json.dumps(run_child(RunSpec(**json.loads(sys.argv[1])))))
