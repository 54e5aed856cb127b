"""A policy from what a person names: the one resolver of every command and the node.

A spec (``./wms evaluate --policy``, the node's ``policy``/``checkpoint``, the demo, the
reproduction) is one of

* a heuristic of :data:`~wms_scheduler.policies.HEURISTICS`: one object per layout, so an
  evaluation gives all rows of a layout to it in one call;
* a reference of :data:`~wms_scheduler.policies.REFERENCES` (``rollout``): one per
  configuration, since it simulates its own warehouse;
* a checkpoint or model file (``checkpoint.pt`` of ``./wms train``, a committed ``.npz``):
  its agent schedules every configuration, acting by `acting` (wms_scheduler.acting);
* a run directory of ``./wms train``: each warehouse its own
  :func:`~wms_scheduler.trainer.checkpoint_path`.

A checkpoint must fit the fleet it schedules (the mlp network has one observation entry
and one action per robot; per_robot fits any fleet of its features): :func:`check_fits`
is the one check, with the one error text, of every loader (this resolver, the node's act
and resume, fed_server's and the WMS's initial model). Pure: no rclpy. A heuristic or a reference
loads no torch: the checkpoint loaders are imported where a checkpoint is named.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING, NamedTuple

from sim_warehouse.config import ConfigError, WarehouseConfig

from .acting import DEFAULT_ACTING, check_acting
from .observation import observation_size
from .policies import HEURISTICS, REFERENCES, Policy, make_policy
from .rollout import reference_policy

if TYPE_CHECKING:
    from .ppo import PPO


class PolicySource(NamedTuple):
    """Where a configuration's policy came from."""

    kind: str                 # "heuristic", "reference" or "checkpoint"
    name: str                 # the heuristic's or reference's name, or the checkpoint's path
    trained_on: str | None    # the checkpoint's warehouse (WarehouseConfig.name)


def resolve(spec: str | Path, configs: Sequence[WarehouseConfig], *, seed: int = 0,
            acting: str = DEFAULT_ACTING) -> tuple[list[Policy], list[PolicySource]]:
    """A policy and its source for every configuration, from one spec (see the module).

    seed: the policies' own seed (the random heuristics' draws, reference i gets seed + i);
    an evaluation passes wms_scheduler.evaluation.evaluation_seed(seed), above every
    training seed. ConfigError (or the checkpoint loader's ValueError) of one line for a
    spec that is none of these, a file that cannot be read, or a checkpoint that does not
    fit a configuration's fleet. A Path is always a file or run directory, never a name."""
    check_acting(acting)
    configs = list(configs)
    named = isinstance(spec, str)
    if isinstance(spec, str) and spec in HEURISTICS:
        per_layout: dict[object, Policy] = {}   # one object per layout: one call per slot
        for c in configs:
            if c.layout not in per_layout:
                per_layout[c.layout] = make_policy(spec, c.layout, seed)
        return [per_layout[c.layout] for c in configs], \
            [PolicySource("heuristic", spec, None)] * len(configs)
    if isinstance(spec, str) and spec in REFERENCES:
        refs: list[Policy] = [reference_policy(spec, c, seed + i) for i, c in enumerate(configs)]
        return refs, [PolicySource("reference", spec, None)] * len(configs)
    from .trainer import agent_policy, checkpoint_path, load_agent  # torch: a checkpoint

    path = Path(spec)
    if path.is_dir():
        files = [checkpoint_path(path, c) for c in configs]
    elif not named or path.exists() or path.suffix in (".pt", ".npz") or "/" in str(spec):
        files = [path] * len(configs)
    else:
        raise ConfigError(f"policy: {spec!r}: unknown: not a heuristic (known: "
                          f"{', '.join(HEURISTICS)}), a reference ({', '.join(REFERENCES)}), "
                          "a checkpoint file or a run directory")
    loaded: dict[Path, tuple[PPO, dict]] = {}
    made: dict[tuple, Policy] = {}            # one object per (file, layout): one forward
    policies, sources = [], []
    for cfg, f in zip(configs, files):
        if f not in loaded:
            loaded[f] = load_agent(f)
        agent, state = loaded[f]
        check_fits(f, agent, state, cfg.name, cfg.n_robots)
        observation = state.get("observation", "paper")
        if (f, cfg.layout) not in made:
            made[f, cfg.layout] = agent_policy(agent, observation, cfg.layout, acting)
        policies.append(made[f, cfg.layout])
        sources.append(PolicySource("checkpoint", str(f), trained_on(state)))
    return policies, sources


def trained_on(state: dict) -> str | None:
    """The name of the warehouse a checkpoint's agent was trained on, if it says."""
    cfg = state.get("config")
    return cfg.name if isinstance(cfg, WarehouseConfig) else None


def check_fits(path: str | Path, model: PPO, state: dict, target: str, n_robots: int, *,
               observation: str | None = None, agent: PPO | None = None) -> None:
    """The one check that a checkpoint's agent fits a fleet of n_robots robots (`target`
    names it): the observation it reads must have the entries that fleet gives it, and the
    mlp network one action per robot. observation: what the fleet's WMS reads, when it is
    fixed (a model to start a learner from); agent: the agent that takes the model's
    weights, whose architecture (network, hidden layers) it must have too.
    ConfigError of one line naming the file and everything that differs."""
    theirs = state.get("observation", "paper")
    differ = []
    if observation is not None and theirs != observation:
        differ.append(f"observation {theirs}, not {observation}")
    need = observation_size(theirs, n_robots)
    if not model.fits(need, n_robots):
        differ.append(f"robots {len(model.nvec)}, not {n_robots}" if len(model.nvec) != n_robots
                      else f"inputs {model.obs_dim}, not {need}")
    if agent is not None and model.architecture_id != agent.architecture_id:
        a, b = model.config, agent.config
        differ += [f"{what} {x}, not {y}" for what, x, y in (
            ("network", a.network, b.network),
            ("hidden layers", list(a.hidden), list(b.hidden))) if x != y]
        if not differ:
            differ.append(f"architecture {model.architecture_id}, not {agent.architecture_id}")
    if differ:
        where = trained_on(state)
        raise ConfigError(f"checkpoint {str(path)!r}{f' (trained on {where})' if where else ''} "
                          f"does not fit {target}: {'; '.join(differ)}")


def load_agent_for(path: str | Path, cfg: WarehouseConfig) -> tuple[PPO, str]:
    """The agent of a checkpoint and its observation name, checked to fit cfg's fleet
    (:func:`check_fits`); ValueError of one line if the file is missing, damaged or does
    not fit."""
    from .trainer import load_agent  # torch: only for a checkpoint

    agent, state = load_agent(path)
    check_fits(path, agent, state, cfg.name, cfg.n_robots)
    return agent, state.get("observation", "paper")
