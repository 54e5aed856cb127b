"""Which of a PPO agent's tensors travel in the federation, and loading them back.

The agent decides what it shares: the parameters of its policy and value networks (paper
Alg. 2: theta and phi), as named float32 arrays. Its mask buffer ``valid``, observation
normaliser, reward scale and optimizer moments stay local (DESIGN section 2). The
federation (:mod:`fed_server`) sees only the named arrays and the agent's architecture id.

Importing this module loads no torch (the agent brings it): :func:`model_file_weights`
reads the same arrays from a model file for a process that builds no agent, the
fed_server's version 0.
"""

from __future__ import annotations

import os
from collections.abc import Mapping
from typing import TYPE_CHECKING

import numpy as np

from fed_server.client import make_update
from fed_server.signing import SigningKey
from fed_server.weights import Architecture, ModelWeights, WeightsError

from . import checkpoint

if TYPE_CHECKING:
    import torch

SHARED_NETWORKS = ("policy", "value")
"""the agent's networks (``agent.net.<name>``) whose parameters travel, in this order"""


def _shared_parameters(agent) -> dict[str, torch.nn.Parameter]:
    """The parameters that travel, named ``policy.<i>.weight`` etc., in the networks' order."""
    net = agent.net
    return dict(item for name in SHARED_NETWORKS
                for item in getattr(net, name).named_parameters(prefix=name))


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
    import torch  # the agent's: already loaded

    with torch.no_grad():
        for name, p in params.items():
            p.copy_(torch.from_numpy(arrays[name]).to(p.dtype))


def model_file_weights(path: str | os.PathLike) -> tuple[Architecture, dict[str, np.ndarray]]:
    """The architecture and :func:`agent_weights` of the agent a model or checkpoint file
    holds (``PPO.state_dict`` or ``policy_state`` under "agent"), read without building the
    agent: the float32 arrays of its networks' parameters in the state's order, the very
    arrays the loaded agent would give. Nothing is unpickled and no torch is loaded.
    ValueError of one line naming the file when it is not such a model."""
    state = checkpoint.load(path, tensors="numpy")
    try:
        agent = state["agent"]
        arch_id, net = agent["architecture_id"], agent["net"]
        arrays = {k: np.asarray(v, dtype=np.float32).copy() for name in SHARED_NETWORKS
                  for k, v in net.items() if k.startswith(f"{name}.")}
    except (KeyError, TypeError, AttributeError, ValueError) as e:
        raise ValueError(f"{str(path)!r}: not a model (no agent networks: "
                         f"{type(e).__name__}: {e})") from None
    if not isinstance(arch_id, str) or not arrays \
            or not all(np.isfinite(a).all() for a in arrays.values()):
        raise ValueError(f"{str(path)!r}: not a model (no architecture id, no weights or "
                         "weights not finite)")
    return Architecture.of(arrays, arch_id), arrays
