"""The WMS's policy from its node parameters, at start-up and at run time. Pure: no rclpy.

At start-up (make_wms_policy): a heuristic or `rollout` by name, or `policy:=ppo`, a PPO
agent that acts from `checkpoint` (mode act), learns online (mode learn, a new agent of the
`ppo.*` PPOConfig seeded by `policy_seed`), or resumes learning from `checkpoint` when that
file exists. At run time (runtime_policy): a switch to another heuristic while a heuristic
runs, or to another checkpoint while PPO acts. A bad value is a ConfigError of one line
naming it: the node exits 2 with it at start-up and refuses the change with it at run time.
A heuristic loads no torch (nor the agent's modules): they are imported for policy:=ppo.
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path
from typing import TYPE_CHECKING, NamedTuple

from sim_warehouse.config import ConfigError, WarehouseConfig
from sim_warehouse.kinds import N_ACTIONS

from .observation import observation_size
from .policies import HEURISTICS, REFERENCES, Policy
from .policy_spec import load_agent_for, resolve
from .ppo_config import PPOConfig

if TYPE_CHECKING:
    from .trainer import OnlineLearner

MODES = ("act", "learn")
#: the PPOConfig fields a node sets as `ppo.<field>` (hidden is Table I's; the seed is policy_seed)
PPO_FIELDS = {k: v.default for k, v in PPOConfig.__dataclass_fields__.items()
              if k not in ("hidden", "seed")}
#: the node parameters make_wms_policy reads, with their defaults
POLICY_PARAMS = {"policy": "fcfs_fastest", "policy_seed": -1, "observation": "paper",
                 "mode": "act", "checkpoint": "", "torch_threads": 1,
                 **{f"ppo.{k}": v for k, v in PPO_FIELDS.items()}}
#: the parameters runtime_policy can change while the node runs
RUNTIME_PARAMS = ("policy", "checkpoint")


class WmsPolicy(NamedTuple):
    """What the WMS runs."""

    policy: Policy
    """called for every slot's decision"""
    learner: OnlineLearner | None
    """mode learn: the policy itself, which also takes each slot's reward and holds the
    agent to checkpoint and federate; None otherwise"""
    resumed: bool
    """mode learn: the agent is the checkpoint's, not a new one"""


def policy_seed(p: dict, cfg: WarehouseConfig) -> int:
    """`policy_seed`, or the warehouse's seed when it is negative (the default)."""
    return p["policy_seed"] if p["policy_seed"] >= 0 else cfg.seed


def named_policy(name: str, cfg: WarehouseConfig, seed: int) -> Policy:
    """A heuristic or a reference (rollout) by name, through the one resolver; the
    `policy` parameter names no files (a checkpoint is `checkpoint`'s): ValueError naming
    all the names otherwise."""
    if name not in HEURISTICS + REFERENCES:
        raise ValueError(f"policy: {name!r}: unknown (known: "
                         f"{', '.join(HEURISTICS + REFERENCES)})")
    (policy,), _ = resolve(name, [cfg], seed=seed)
    return policy


def checkpoint_policy(path: str, cfg: WarehouseConfig) -> Policy:
    """Mode act: the checkpoint's agent acting as deployed (wms_scheduler.acting), through
    the one resolver; ConfigError of one line naming a bad file or a misfit."""
    if not path:
        raise ConfigError("checkpoint: '': mode:=act needs a checkpoint file")
    try:
        (policy,), _ = resolve(Path(path), [cfg], acting="deployed")
    except ValueError as e:
        raise ConfigError(f"checkpoint: {e}") from None
    return policy


def make_wms_policy(p: dict, cfg: WarehouseConfig, *, federated: bool = False,
                    on_update: Callable[[dict], None] | None = None) -> WmsPolicy:
    """The start-up policy from the parameters p (POLICY_PARAMS' names); `federated`: the
    WMS takes part in FedAvg, so it must learn; on_update gets each PPO update's statistics.
    ConfigError (one line) for a bad name, mode or checkpoint."""
    if p["policy"] != "ppo":
        if federated:
            raise ConfigError(f"fed.enabled: true needs policy:=ppo, not {p['policy']!r}")
        try:
            return WmsPolicy(named_policy(p["policy"], cfg, policy_seed(p, cfg)), None, False)
        except ValueError as e:
            raise ConfigError(f"{e} or 'ppo'") from None
    if p["mode"] not in MODES:
        raise ConfigError(f"mode: {p['mode']!r}: expected one of {', '.join(MODES)}")
    if not isinstance(p["torch_threads"], int) or p["torch_threads"] < 1:
        raise ConfigError(f"torch_threads: {p['torch_threads']!r}: must be an integer >= 1")
    import torch  # and the agent's modules: only for policy:=ppo

    from .ppo import PPO
    from .trainer import OnlineLearner

    torch.set_num_threads(p["torch_threads"])
    if federated and p["mode"] != "learn":
        raise ConfigError("fed.enabled: true needs mode:=learn (a federated WMS trains)")
    path = p["checkpoint"]
    if p["mode"] == "act":
        return WmsPolicy(checkpoint_policy(path, cfg), None, False)
    resumed = bool(path) and Path(path).exists()
    if resumed:
        try:
            agent, observation = load_agent_for(path, cfg)
        except ValueError as e:
            raise ConfigError(f"checkpoint: {e}") from None
    else:
        try:
            config = PPOConfig(seed=policy_seed(p, cfg),
                               **{k: p[f"ppo.{k}"] for k in PPO_FIELDS})
            obs_dim = observation_size(p["observation"], cfg.n_robots)
        except (ValueError, TypeError) as e:
            raise ConfigError(str(e)) from None
        agent = PPO(obs_dim, [N_ACTIONS] * cfg.n_robots, config)
        observation = p["observation"]
    learner = OnlineLearner(agent, observation, cfg.layout, on_update)
    return WmsPolicy(learner, learner, resumed)


def runtime_policy(changes: dict, p: dict, cfg: WarehouseConfig) -> Policy | None:
    """The policy that `changes` (of RUNTIME_PARAMS only) switch to while the WMS runs with
    the parameters p (None: nothing to switch); ConfigError with the one-line reason to
    refuse them, the running policy staying."""
    ppo = p["policy"] == "ppo"
    policy = None
    for name, value in changes.items():
        if name == "policy":
            if ppo or value == "ppo":
                raise ConfigError(f"policy: {value!r}: only a switch between heuristics "
                                  f"({', '.join(HEURISTICS + REFERENCES)}) is possible at "
                                  "run time")
            try:
                policy = named_policy(value, cfg, policy_seed(p, cfg))
            except ValueError as e:
                raise ConfigError(str(e)) from None
        elif name == "checkpoint":
            if not (ppo and p["mode"] == "act"):
                raise ConfigError("checkpoint: changes at run time with policy:=ppo "
                                  "mode:=act only")
            if not isinstance(value, str):
                raise ConfigError(f"checkpoint: {value!r}: expected a file name")
            policy = checkpoint_policy(value, cfg)
    return policy
