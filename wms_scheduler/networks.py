"""The actor-critic networks PPO trains (PPOConfig.network), by name in NETWORKS.

Each network owns everything that depends on its shapes: which observations and fleets
it fits, how many action dimensions (robots) an observation has, its architecture id
(what two agents must share to average their weights) and the observation normaliser
that matches it. So PPO never asks which network it holds.

"mlp" is Table I: the whole observation in, K x 3 logits out, so its shapes are those of
one fleet size. "per_robot" shares its weights over robots (a Deep Sets / PointNet-style
layer): the observation is G global values then K blocks of F values, one per robot;
each robot's logits come from its own block, the global values and a mean and max pooled
summary of the fleet, the value from the global values and the pooled summary. No shape
depends on K, so one model acts on any fleet size and warehouses of different fleets can
average their weights (FedAvg).

Both compute tanh as 2 sigmoid(2x) - 1 (_TanhFn: the same values within 2e-7, faster on
CPU). The widths and epochs we recommend for "per_robot" are a profile's
(wms_scheduler.trainer.PROFILES["per_robot"]).

Masking as sb3-contrib's MaskablePPO: a forbidden choice gets a logit of -1e9. A robot
that is busy has only "idle" allowed, so its log-probability is 0 and its entropy 0:
log-probs and entropy sum over the robots that can act.
"""

from __future__ import annotations

from typing import cast

import numpy as np
import torch
from torch import nn

from .normalize import BlockNormalizer, RunningMeanStd


class _TanhFn(torch.autograd.Function):
    """tanh(x) computed as 2 sigmoid(2x) - 1: the same function (within 2e-7 in float32),
    with tanh's own backward, 1 - tanh^2. torch's CPU tanh costs about three sigmoids, and
    the tanh layers are a quarter of a per-robot update (measured: the whole training
    step 16% faster for per_robot 32x32, 10% for the Table I MLP)."""

    @staticmethod
    def forward(ctx, x: torch.Tensor) -> torch.Tensor:
        y = torch.sigmoid(x * 2).mul_(2).sub_(1)
        ctx.save_for_backward(y)
        return y

    @staticmethod
    def backward(ctx, grad: torch.Tensor) -> torch.Tensor:
        (y,) = ctx.saved_tensors
        return torch.ops.aten.tanh_backward(grad, y)


def tanh(x: torch.Tensor) -> torch.Tensor:
    return cast(torch.Tensor, _TanhFn.apply(x))


class Tanh(nn.Module):
    """nn.Tanh by _TanhFn (no parameters: the state dict is nn.Tanh's)."""

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return tanh(x)


def _mlp(sizes: list[int], out: int, out_gain: float) -> nn.Sequential:
    layers: list[nn.Module] = []
    for a, b in zip(sizes[:-1], sizes[1:]):
        layers += [_init(nn.Linear(a, b), np.sqrt(2)), Tanh()]
    layers.append(_init(nn.Linear(sizes[-1], out), out_gain))
    return nn.Sequential(*layers)


def _init(layer: nn.Linear, gain: float) -> nn.Linear:
    nn.init.orthogonal_(layer.weight, gain)
    nn.init.constant_(layer.bias, 0.0)
    return layer


def _hidden_id(hidden: tuple[int, ...]) -> str:
    return "x".join(map(str, hidden))


class ActorCritic(nn.Module):
    """What PPO uses of a network. A subclass builds the modules `policy` and `value`
    (obs -> V(s) of shape (B, 1)), the bool buffer `valid` (the choices that exist, per
    action dimension, broadcast against the mask) and `width` (choices per dimension,
    padded to the widest), and says what fits it."""

    policy: nn.Module
    value: nn.Module
    width: int
    valid: torch.Tensor

    @classmethod
    def build(cls, obs_dim: int, nvec: list[int], *, hidden: tuple[int, ...],
              robot_features: int) -> ActorCritic:
        """The network for observations of obs_dim values and actions nvec; ValueError
        with the reason if it cannot act on them."""
        raise NotImplementedError

    @property
    def architecture_id(self) -> str:
        """What two agents must share to average their weights."""
        raise NotImplementedError

    def make_normalizer(self) -> RunningMeanStd | BlockNormalizer:
        """Running observation statistics of the shape this network reads."""
        raise NotImplementedError

    def check_observation(self, shape: tuple[int, ...]) -> None:
        """ValueError unless observations of this shape (N, D) fit the network."""
        raise NotImplementedError

    def dims(self, obs_dim: int) -> int:
        """Action dimensions (robots) of an observation of obs_dim values."""
        raise NotImplementedError

    def fits(self, obs_dim: int, dims: int) -> bool:
        """Whether the network acts on observations of obs_dim values with `dims` action
        dimensions (robots)."""
        raise NotImplementedError

    def logits(self, obs: torch.Tensor) -> torch.Tensor:
        """Unmasked logits (B, dims, width)."""
        raise NotImplementedError

    def full_mask(self, n: int, dims: int) -> np.ndarray:
        """Everything allowed, (n, dims, width)."""
        return np.broadcast_to(self.valid.numpy(), (n, dims, self.width)).copy()

    def dist(self, obs: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
        """Masked log-probabilities (B, dims, width)."""
        logits = self.logits(obs)
        return torch.log_softmax(logits.masked_fill(~(mask & self.valid), -1e9), dim=-1)

    def evaluate(self, obs, mask, action):
        """log pi(a|s) summed over dimensions, entropy summed likewise, V(s)."""
        logp_all = self.dist(obs, mask)
        logp = logp_all.gather(-1, action.unsqueeze(-1)).squeeze(-1).sum(-1)
        entropy = -(logp_all.exp() * logp_all).sum(-1).sum(-1)
        return logp, entropy, self.value(obs).squeeze(-1)


class MlpActorCritic(ActorCritic):
    """"mlp", Table I: policy obs -> 128 tanh x3 -> logits; value obs -> 128 tanh x3 ->
    linear 1. Fits only the observation size and fleet it was built for."""

    def __init__(self, obs_dim: int, nvec: list[int], hidden: tuple[int, ...]):
        super().__init__()
        self.obs_dim, self.nvec, self.hidden = obs_dim, list(nvec), tuple(hidden)
        self.width = max(self.nvec)
        self.policy = _mlp([obs_dim, *hidden], len(self.nvec) * self.width, 0.01)
        self.value = _mlp([obs_dim, *hidden], 1, 1.0)
        # padding of dimensions with fewer choices than the widest one is never allowed
        pad = torch.zeros(len(self.nvec), self.width, dtype=torch.bool)
        for i, n in enumerate(self.nvec):
            pad[i, :n] = True
        self.register_buffer("valid", pad)

    @classmethod
    def build(cls, obs_dim: int, nvec: list[int], *, hidden: tuple[int, ...],
              robot_features: int) -> MlpActorCritic:
        return cls(obs_dim, nvec, hidden)   # robot_features: per_robot's only

    @property
    def architecture_id(self) -> str:
        nvec = ",".join(map(str, self.nvec))
        return f"ppo-mlp-v1:obs={self.obs_dim}:nvec={nvec}:h={_hidden_id(self.hidden)}"

    def make_normalizer(self) -> RunningMeanStd:
        return RunningMeanStd((self.obs_dim,))

    def check_observation(self, shape: tuple[int, ...]) -> None:
        if len(shape) != 2 or shape[1] != self.obs_dim:
            raise ValueError(f"observation shape {shape}: expected (N, {self.obs_dim})")

    def dims(self, obs_dim: int) -> int:
        return len(self.nvec)

    def fits(self, obs_dim: int, dims: int) -> bool:
        return obs_dim == self.obs_dim and dims == len(self.nvec)

    def logits(self, obs: torch.Tensor) -> torch.Tensor:
        return self.policy(obs).view(-1, len(self.nvec), self.width)


class _PooledRobots(nn.Module):
    """Shared over robots: embed [global, robot k] with one tanh layer, pool the embeddings
    (mean and max over robots), then an MLP, per robot (`per_robot_out`: on [embedding k,
    mean, max], (B, K, out)) or for the fleet (on [global, mean, max], (B, out))."""

    def __init__(self, n_global: int, n_robot: int, hidden: tuple[int, ...], out: int,
                 out_gain: float, per_robot_out: bool):
        super().__init__()
        self.n_global, self.n_robot, self.per_robot_out = n_global, n_robot, per_robot_out
        self.embed = _init(nn.Linear(n_global + n_robot, hidden[0]), np.sqrt(2))
        width = 3 * hidden[0] if per_robot_out else n_global + 2 * hidden[0]
        self.head = _mlp([width, *hidden[1:]], out, out_gain)

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        g = obs[:, :self.n_global]
        robots = obs[:, self.n_global:].reshape(len(obs), -1, self.n_robot)
        # a layer on [x, y_k] is W_x x + W_y y_k: x's part once per sample, not per robot
        # (the same weights and outputs as concatenating; K times less of the arithmetic)
        w, ng = self.embed.weight, self.n_global
        per_sample = nn.functional.linear(g, w[:, :ng], self.embed.bias).unsqueeze(1)
        e = tanh(nn.functional.linear(robots, w[:, ng:]) + per_sample)
        mean, top = e.mean(1), e.amax(1)
        if self.per_robot_out:
            first, h = cast(nn.Linear, self.head[0]), e.shape[-1]
            fleet = nn.functional.linear(torch.cat([mean, top], -1), first.weight[:, h:],
                                         first.bias).unsqueeze(1)
            return self.head[1:](nn.functional.linear(e, first.weight[:, :h]) + fleet)
        return self.head(torch.cat([g, mean, top], -1))


class PerRobotActorCritic(ActorCritic):
    """"per_robot": policy and value are separate (as in Table I), each a _PooledRobots;
    K is read from the observation, so it fits any fleet size."""

    def __init__(self, n_global: int, n_robot: int, choices: int, hidden: tuple[int, ...]):
        super().__init__()
        self.n_global, self.n_robot, self.width = n_global, n_robot, choices
        self.hidden = tuple(hidden)
        self.policy = _PooledRobots(n_global, n_robot, hidden, choices, 0.01, True)
        self.value = _PooledRobots(n_global, n_robot, hidden, 1, 1.0, False)
        # every robot has all choices; (1, width) broadcasts over any K
        self.register_buffer("valid", torch.ones(1, choices, dtype=torch.bool))

    @classmethod
    def build(cls, obs_dim: int, nvec: list[int], *, hidden: tuple[int, ...],
              robot_features: int) -> PerRobotActorCritic:
        k, f = len(nvec), robot_features
        if len(set(nvec)) != 1:
            raise ValueError(f"nvec {nvec}: the per_robot network needs one choice count for "
                             "every robot (its weights are shared)")
        if obs_dim - f * k < 0:
            raise ValueError(f"observation of {obs_dim} values: too few for {k} robots of "
                             f"{f} features (ppo.robot_features) for the per_robot network")
        return cls(obs_dim - f * k, f, nvec[0], hidden)

    @property
    def architecture_id(self) -> str:
        """Not K: agents of any fleet size share it."""
        return (f"ppo-per-robot-v1:global={self.n_global}:robot={self.n_robot}:"
                f"choices={self.width}:h={_hidden_id(self.hidden)}")

    def make_normalizer(self) -> BlockNormalizer:
        return BlockNormalizer(self.n_global, self.n_robot)

    def check_observation(self, shape: tuple[int, ...]) -> None:
        g, f = self.n_global, self.n_robot
        if len(shape) != 2 or shape[1] < g + f or (shape[1] - g) % f:
            raise ValueError(f"observation shape {shape}: expected (N, {g} + {f} K) "
                             "for K >= 1 robots")

    def dims(self, obs_dim: int) -> int:
        return (obs_dim - self.n_global) // self.n_robot

    def fits(self, obs_dim: int, dims: int) -> bool:
        return obs_dim == self.n_global + self.n_robot * dims

    def logits(self, obs: torch.Tensor) -> torch.Tensor:
        return self.policy(obs)


#: PPOConfig.network -> the network class
NETWORKS: dict[str, type[ActorCritic]] = {"mlp": MlpActorCritic,
                                          "per_robot": PerRobotActorCritic}
