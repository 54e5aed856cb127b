"""Which of a PPO agent's tensors travel in the federation, and loading them back.

The agent decides what it shares: the parameters of its policy and value networks (paper
Alg. 2: theta and phi), as named float32 arrays. Its mask buffer ``valid``, observation
normaliser, reward scale and optimizer moments stay local (DESIGN section 2). The
federation (:mod:`fed_server`) sees only the named arrays and the agent's architecture id.
"""

from __future__ import annotations

from collections.abc import Mapping

import numpy as np
import torch

from fed_server.client import make_update
from fed_server.signing import SigningKey
from fed_server.weights import Architecture, ModelWeights, WeightsError


def _shared_parameters(agent) -> dict[str, torch.nn.Parameter]:
    """The parameters that travel, named ``policy.<i>.weight`` etc., in the networks' order."""
    net = agent.net
    return dict([*net.policy.named_parameters(prefix="policy"),
                 *net.value.named_parameters(prefix="value")])


def agent_weights(agent) -> dict[str, np.ndarray]:
    """The policy and value parameters of a ``wms_scheduler.ppo.PPO`` agent as float32
    arrays (copies), named ``policy.<i>.weight`` etc., in the networks' order."""
    return {name: p.detach().cpu().numpy().astype(np.float32, copy=True)
            for name, p in _shared_parameters(agent).items()}


def agent_architecture(agent) -> Architecture:
    """What another model must have to be averaged with this agent's."""
    return Architecture.of(agent_weights(agent), agent.architecture_id)


def agent_update(agent, warehouse_id: int, round: int, sample_count: int,
                 key: SigningKey | None) -> ModelWeights:
    """The agent's weights as warehouse ``warehouse_id``'s update for ``round``
    (:func:`fed_server.client.make_update`)."""
    return make_update(agent_weights(agent), agent.architecture_id, warehouse_id, round,
                       sample_count, key)


def load_weights(agent, weights: Mapping[str, np.ndarray]) -> None:
    """Copy named arrays into the agent's policy and value parameters, in place.

    In place keeps the parameter objects, so the agent's optimizer goes on with its own
    moments (DESIGN: they stay local). WeightsError, before anything is copied, when the
    names or shapes differ or a value is not finite.
    """
    params = _shared_parameters(agent)
    missing, extra = sorted(set(params) - set(weights)), sorted(set(weights) - set(params))
    if missing or extra:
        raise WeightsError(f"weights do not fit the agent: missing {missing}, unexpected {extra}")
    arrays = {}
    for name, p in params.items():
        a = np.asarray(weights[name], dtype=np.float32)
        if a.shape != tuple(p.shape):
            raise WeightsError(f"tensor {name!r}: shape {a.shape}, agent has {tuple(p.shape)}")
        if not np.isfinite(a).all():
            raise WeightsError(f"tensor {name!r}: not finite")
        arrays[name] = a
    with torch.no_grad():
        for name, p in params.items():
            p.copy_(torch.from_numpy(arrays[name]).to(p.dtype))
