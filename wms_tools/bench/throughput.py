"""Where a learner's time goes: our PPO at N copies of a warehouse, beside MaskablePPO.

Used by ``./wms bench --only ppo`` (the "throughput" part of its JSON). Each run is one
fresh process (``wms_tools.bench.ppo.run_in_process``) training paper warehouse 1 with
the "fast" profile (wms_scheduler.trainer.PROFILES: 16 minibatches per epoch) for a few
updates of BATCH samples, after one update of warm-up, at N = 8 and N = 1024 copies, for
the Table I network ("mlp", paper observation) and the per-robot network ("per_robot",
its observation) at Table I's widths and epochs and at its own (trainer.PROFILES's
"per_robot": "per_robot_small"). Its wall time is split into

  engine             BatchEngine.step: the decision, services, time, arrivals
  observation        the slot view, the observation encoding and the action masks
  forward_sampling   PPO.act: normalisation, policy and value forward, sampling
  update             PPO.update: GAE and the epochs of minibatches
  other              the rest: rewards, record(), the episode log

with env-steps/s per process and its peak RSS (VmHWM). The update's arithmetic is
counted with torch's FlopCounterMode (forward and backward of one minibatch, times the
minibatches), so the update's GFLOP/s can be set against the machine's matmul GFLOP/s
measured in the same run (``matmul_gflops``) on one thread. MaskablePPO (sb3-contrib)
runs the same network, batch and minibatches on N Gymnasium copies (DummyVecEnv) in the
same run, at the same N.

Nothing here asserts a time: the verdict on the targets (TARGET_*) is data in the JSON.
The per-robot targets are ratios within one run, as absolute speeds on a shared machine
vary 2x from day to day: per_robot_small's env-steps/s over the MLP's at N = 1024, its
update's GFLOP/s over the matmul ceiling, its observation's share of the wall time, and
the MLP's own update against the ceiling (that it keeps its speed).
"""

from __future__ import annotations

import json
import sys
import time
from dataclasses import asdict, dataclass, field

#: samples per update (rollout_steps = BATCH / N)
BATCH = 16384
TARGET_STEPS_PER_S = 30_000      # per core, paper warehouse 1, Table I network
TARGET_ENGINE_SLOTS_PER_S = 1_000_000   # at N = 1024
TARGET_PEAK_RSS_BYTES = 1.5e9     # a training process at N = 1024
OBSERVATION = {"mlp": "paper", "per_robot": "per_robot"}
#: per_robot_small at N = 1024, against the same run's MLP and matmul ceiling
TARGET_PER_ROBOT_SPEED_OF_MLP = 0.70
TARGET_PER_ROBOT_UPDATE_OF_CEILING = 0.50
TARGET_OBSERVATION_SHARE_BELOW = 0.10
#: the MLP's update / ceiling at N = 1024 before the per-robot work (docs/results/
#: bench_ppo.json of 2026-12-15: 0.35); it keeps its speed if it stays within 10% of it
MLP_UPDATE_OF_CEILING_BEFORE = 0.35


def measured() -> dict:
    """What compare() runs: name -> (network, PPOConfig overrides on the fast profile):
    per_robot at Table I's widths, and per_robot_small, the per_robot profile's."""
    from wms_scheduler.trainer import PROFILES

    small = PROFILES["per_robot"]
    return {"mlp": ("mlp", {}), "per_robot": ("per_robot", {}),
            "per_robot_small": ("per_robot", {"hidden": small.hidden,
                                              "update_epochs": small.update_epochs})}


@dataclass(frozen=True)
class Spec:
    network: str = "mlp"
    envs: int = 1024
    updates: int = 3
    """timed updates, after one of warm-up"""
    seed: int = 0
    preset: str = "paper"
    warehouse: int = 0
    threads: int = 1
    batch: int = BATCH
    """samples per update"""
    overrides: dict = field(default_factory=dict)
    """PPOConfig fields set over the fast profile's (hidden, update_epochs)"""

    @property
    def rollout_steps(self) -> int:
        return max(1, self.batch // self.envs)


def update_flops(agent, batch: int) -> float:
    """Floating-point operations of one PPO update of `batch` samples: forward and
    backward of the minibatches, counted by torch on one minibatch."""
    import torch
    from torch.utils.flop_counter import FlopCounterMode

    c = agent.config
    size = c.samples_per_minibatch(batch)
    obs = torch.zeros(size, agent.obs_dim)
    dims = agent.net.dims(agent.obs_dim)
    mask = torch.ones(size, dims, agent.net.width, dtype=torch.bool)
    action = torch.zeros(size, dims, dtype=torch.long)
    with FlopCounterMode(display=False) as counter:
        logp, entropy, value = agent.net.evaluate(obs, mask, action)
        (logp.sum() + entropy.sum() + value.sum()).backward()
    agent.net.zero_grad()
    minibatches = -(-batch // size)
    return float(counter.get_total_flops()) * minibatches * c.update_epochs


def matmul_gflops(threads: int = 1, seconds: float = 1.0) -> dict:
    """Measured float32 matmul GFLOP/s on `threads` threads: the update's shapes
    (1024 x 128 @ 128 x 128) and a square 1024 matmul (near the machine's peak)."""
    import torch

    torch.set_num_threads(threads)
    out = {}
    for name, (m, k, n) in {"minibatch_1024x128x128": (1024, 128, 128),
                            "square_1024": (1024, 1024, 1024)}.items():
        a, b = torch.randn(m, k), torch.randn(k, n)
        a @ b
        reps, start = 0, time.perf_counter()
        while time.perf_counter() - start < seconds:
            a @ b
            reps += 1
        out[name] = 2 * m * k * n * reps / (time.perf_counter() - start) / 1e9
    out["ceiling"] = max(out.values())
    return out


def run_child(spec: Spec) -> dict:
    """Train, timed in parts, in this process."""
    import torch

    from sim_warehouse.config import load_preset
    from wms_scheduler.trainer import PROFILES, WarehouseLearner
    from wms_tools.bench.ppo import _status_bytes, _timed

    torch.set_num_threads(spec.threads)
    cfg = load_preset(spec.preset)[spec.warehouse]
    ppo = PROFILES["fast"].ppo(seed=spec.seed, network=spec.network,
                               rollout_steps=spec.rollout_steps, **spec.overrides)
    learner = WarehouseLearner.create(cfg, spec.envs, spec.seed, ppo, OBSERVATION[spec.network])
    learner.rollout_and_update()   # warm-up: allocations, torch's first calls
    env, agent = learner.env, learner.agent
    split = dict.fromkeys(("engine", "observation", "forward_sampling", "update"), 0.0)
    # instance attributes shadow the methods: the learner's own loop runs, timed in parts
    env.engine.step = _timed(env.engine.step, split, "engine")
    env._observe = _timed(env._observe, split, "observation")
    agent.act = _timed(agent.act, split, "forward_sampling")
    agent.update = _timed(agent.update, split, "update")
    steps0, cpu0, start = agent.steps, time.process_time(), time.perf_counter()
    for _ in range(spec.updates):
        learner.rollout_and_update()
    wall, cpu = time.perf_counter() - start, time.process_time() - cpu0
    steps = agent.steps - steps0
    split["other"] = wall - sum(split.values())
    flops = update_flops(agent, ppo.batch_size(spec.envs)) * spec.updates
    return {"network": spec.network, "hidden": list(ppo.hidden),
            "update_epochs": ppo.update_epochs, "envs": spec.envs,
            "rollout_steps": spec.rollout_steps,
            "samples_per_minibatch": ppo.samples_per_minibatch(ppo.batch_size(spec.envs)),
            "env_steps": steps, "wall_s": wall, "env_steps_per_s": steps / wall,
            "env_steps_per_cpu_s": steps / cpu,
            "engine_warehouse_slots_per_s": steps / split["engine"],
            "time_split_s": split, "time_share": {k: v / wall for k, v in split.items()},
            "update_gflop": flops / 1e9, "update_gflops_per_s": flops / split["update"] / 1e9,
            "peak_rss_bytes": _status_bytes("VmHWM"), "torch_threads": torch.get_num_threads()}


def per_robot_targets(ours: dict, ceiling: float) -> dict:
    """The per-robot targets, each a ratio within this run, with its verdict."""
    small, mlp = ours["per_robot_small_n1024"], ours["mlp_n1024"]
    speed = small["env_steps_per_s"] / mlp["env_steps_per_s"]
    update = small["update_gflops_per_s"] / ceiling
    observation = small["time_share"]["observation"]
    mlp_update = mlp["update_gflops_per_s"] / ceiling
    return {
        "hidden": small["hidden"], "update_epochs": small["update_epochs"],
        "env_steps_per_s_of_mlp": speed,
        "env_steps_per_s_of_mlp_wanted": TARGET_PER_ROBOT_SPEED_OF_MLP,
        "speed_met": speed >= TARGET_PER_ROBOT_SPEED_OF_MLP,
        "update_of_matmul_ceiling": update,
        "update_of_matmul_ceiling_wanted": TARGET_PER_ROBOT_UPDATE_OF_CEILING,
        "update_met": update >= TARGET_PER_ROBOT_UPDATE_OF_CEILING,
        "observation_share": observation,
        "observation_share_wanted_below": TARGET_OBSERVATION_SHARE_BELOW,
        "observation_met": observation < TARGET_OBSERVATION_SHARE_BELOW,
        "mlp_update_of_matmul_ceiling": mlp_update,
        "mlp_update_of_matmul_ceiling_before": MLP_UPDATE_OF_CEILING_BEFORE,
        "mlp_keeps_speed_met": mlp_update >= 0.9 * MLP_UPDATE_OF_CEILING_BEFORE,
        "table_i_widths_env_steps_per_s_of_mlp": (ours["per_robot_n1024"]["env_steps_per_s"]
                                                  / mlp["env_steps_per_s"]),
        "where": "per_robot_small (per_robot observation and network, the per_robot "
                 "profile's widths and epochs) against mlp, N = 1024, one thread, the same run",
    }


def compare(quick: bool, seed: int, log=None) -> dict:
    """Ours at N = 8 and 1024 for each of measured(), MaskablePPO at both N, the ceiling."""
    from wms_tools.bench import ppo as ppo_bench

    updates, batch = (1, 2048) if quick else (3, BATCH)
    sizes = (8, 1024)
    ours = {}
    for name, (network, overrides) in measured().items():
        for n in sizes:
            spec = Spec(network=network, envs=n, updates=updates, seed=seed, batch=batch,
                        overrides=overrides)
            if log:
                log(f"ppo throughput: ours, {name}, N = {n}")
            ours[f"{name}_n{n}"] = ppo_bench.run_in_process(
                "wms_tools.bench.throughput", asdict(spec), spec.threads)
    peers = {}
    for n in sizes:
        if log:
            log(f"ppo throughput: sb3_maskable, mlp, N = {n}")
        spec = ppo_bench.RunSpec(trainer="sb3_maskable", envs=n, updates=updates, seed=seed,
                                 profile="fast", rollout_steps=max(1, batch // n),
                                 eval_warehouses=2, eval_slots=10)
        r = ppo_bench.run_trainer(spec)
        r.pop("eval_mean_queue", None)
        peers[f"sb3_maskable_n{n}"] = r
    ceiling = matmul_gflops()
    big = ours["mlp_n1024"]
    return {
        "batch_samples_per_update": batch,
        "matmul_gflops_1_thread": ceiling,
        "ours": ours, "peers": peers,
        "update_fraction_of_matmul_ceiling": {
            k: r["update_gflops_per_s"] / ceiling["ceiling"] for k, r in ours.items()},
        "target": {
            "env_steps_per_s_wanted": TARGET_STEPS_PER_S,
            "env_steps_per_s": big["env_steps_per_s"],
            "env_steps_per_s_met": big["env_steps_per_s"] >= TARGET_STEPS_PER_S,
            "engine_slots_per_s_wanted": TARGET_ENGINE_SLOTS_PER_S,
            "engine_slots_per_s": big["engine_warehouse_slots_per_s"],
            "engine_met": big["engine_warehouse_slots_per_s"] >= TARGET_ENGINE_SLOTS_PER_S,
            "peak_rss_bytes_wanted_below": TARGET_PEAK_RSS_BYTES,
            "peak_rss_bytes": big["peak_rss_bytes"],
            "peak_rss_met": (big["peak_rss_bytes"] or 0) < TARGET_PEAK_RSS_BYTES,
            "speedup_over_sb3_maskable_n1024": (big["env_steps_per_s"]
                                                / peers["sb3_maskable_n1024"]["env_steps_per_s"]),
            "where": "mlp (Table I network, paper observation), N = 1024, one thread",
        },
        "per_robot_target": per_robot_targets(ours, ceiling["ceiling"]),
        "notes": {
            "env_steps_per_s": "env steps of all copies / wall time of the timed updates "
                               "(rollouts and updates), one process on one thread",
            "update_gflops_per_s": "the update's counted FLOPs / its wall time",
            "sb3": "MaskablePPO with the same network, rollout, minibatch size and epochs "
                   "on N WarehouseEnv in a DummyVecEnv: its time split is env / "
                   "rollout_other / update (wms_tools.bench.ppo)",
        },
    }


if __name__ == "__main__":
    print(json.dumps(run_child(Spec(**json.loads(sys.argv[1])))))
