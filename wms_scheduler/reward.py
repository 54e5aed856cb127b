"""Per-slot reward of the WMS agent.

paper (eq 11):  r = k1 (I + O) + k2 / Q, with I, O the tasks dispatched this slot and Q the
                tasks still waiting after the decision. Eq 11 is undefined at Q = 0; we clip
                Q at 1/2 there, so the empty queue earns 2 k2: twice the Q = 1 reward, and r
                stays strictly decreasing in Q.
neg_queue:      r = -Q, the objective (eq 9a) itself.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from sim_warehouse.config import ConfigError

REWARD_KINDS = ("paper", "neg_queue")
Q_ZERO_CLIP = 0.5


@dataclass(frozen=True)
class RewardConfig:
    kind: str = "paper"
    k1: float = 1.0
    """weight of the dispatched tasks (kappa_1 > 0)"""
    k2: float = 1.0
    """weight of the inverse queue (kappa_2 > 0)"""

    def __post_init__(self):
        if self.kind not in REWARD_KINDS:
            raise ValueError(f"reward.kind: {self.kind!r}: "
                             f"expected one of {', '.join(REWARD_KINDS)}")
        for key in ("k1", "k2"):
            if not getattr(self, key) > 0:
                raise ValueError(f"reward.{key}: {getattr(self, key)!r}: must be > 0")

    @classmethod
    def from_params(cls, params: dict) -> RewardConfig:
        """From node parameters (reward.kind, reward.k1, reward.k2; defaults for the rest);
        ConfigError naming a bad value."""
        d = cls()
        try:
            return cls(params.get("reward.kind", d.kind), float(params.get("reward.k1", d.k1)),
                       float(params.get("reward.k2", d.k2)))
        except (ValueError, TypeError) as e:
            raise ConfigError(str(e)) from None


def reward(cfg: RewardConfig, dispatched: np.ndarray, queue_after: np.ndarray) -> np.ndarray:
    """dispatched: (N, 2) I and O; queue_after: (N, 2) waiting after the decision -> (N,)."""
    q = np.asarray(queue_after).sum(-1).astype(np.float64)
    if cfg.kind == "neg_queue":
        return -q
    done = np.asarray(dispatched).sum(-1)
    return cfg.k1 * done + cfg.k2 / np.maximum(q, Q_ZERO_CLIP)
