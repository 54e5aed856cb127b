"""In-process federated training (paper Alg. 2) with the federated server's own core.

The same round as over ROS (fed_server/node.py and the WMS node in learn mode):

  the server holds the initial global model (version 0, from PPOConfig(seed=init_seed))
  and every warehouse starts from it (FedAvg needs a common initialisation);
  round n: the server selects M-bar warehouses (fed_server.rounds: seeded by the round);
  every warehouse trains Omega local epochs, one epoch being one PPO update of its own
  rollout; each selected one sends its policy and value weights (fed_server.client),
  the server aggregates them (eq 18 or the configured rule) and the selected warehouses
  load the global model and train on. Observation normalisers, reward scales and
  optimizer moments stay local (DESIGN section 2).

With the per_robot network (PPOConfig.network) no weight's shape depends on the fleet
size, so warehouses of different fleets federate (config/mixed_fleets.yaml).

The in-process server needs no signatures (allow_list None: digests are still checked);
over ROS every update is signed.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

from fed_server.client import make_update
from fed_server.rounds import FedConfig, FedServerCore, RoundResult
from fed_server.weights import Architecture, agent_weights, load_weights

from .ppo import PPO
from .trainer import WarehouseLearner


def initial_weights(template: PPO, init_seed: int) -> dict:
    """The initial global model: the weights of a fresh agent of the template's
    architecture seeded with init_seed (what the fed_server node builds too)."""
    config = dataclasses.replace(template.config, seed=init_seed)
    return agent_weights(PPO(template.obs_dim, template.nvec, config))


class FederatedTrainer:
    def __init__(self, learners: list[WarehouseLearner], config: FedConfig, init_seed: int):
        self.learners = {ln.config.warehouse_id: ln for ln in learners}
        arch = Architecture.of_agent(learners[0].agent)
        for ln in learners:
            if Architecture.of_agent(ln.agent) != arch:
                raise ValueError(f"{ln.config.name}: agent {ln.agent.architecture_id} differs "
                                 f"from {arch.id}: warehouses federate only with one "
                                 "architecture (same network, observation and hidden sizes; "
                                 "the mlp network also the same fleet size)")
        init = initial_weights(learners[0].agent, init_seed)
        self.core = FedServerCore(self.learners, arch, config, initial_weights=init)
        for ln in learners:
            load_weights(ln.agent, init)

    def round(self) -> RoundResult:
        """One synchronous round: local epochs everywhere, aggregate, load."""
        ann = self.core.start_round(0.0)
        for m, ln in self.learners.items():
            steps = ln.agent.steps
            for _ in range(ann.local_epochs):
                ln.rollout_and_update()
            if m in ann.selected:
                update = make_update(ln.agent, m, ann.round, ln.agent.steps - steps, None)
                rejection = self.core.receive(update, 0.0)
                if rejection is not None:  # our own update: a bug, not untrusted input
                    raise RuntimeError(f"in-process update refused: {rejection}")
        result = self.core.finish_round(0.0)
        if result.global_weights is not None:
            arrays = result.global_weights.arrays()
            for m in ann.selected:
                load_weights(self.learners[m].agent, arrays)
        return result

    def save(self, out: Path) -> None:
        for ln in self.learners.values():
            ln.save(out / ln.config.name / "checkpoint.pt")
        self.core.save(out / "fed_server.pt")

    def load_server(self, out: Path) -> None:
        self.core.load(out / "fed_server.pt")
