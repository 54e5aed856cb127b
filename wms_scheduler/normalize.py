"""Running observation and return statistics for PPO (float64, saved with the agent).

RunningMeanStd normalises values of a fixed shape; BlockNormalizer normalises the
per_robot observation (G global values, then K blocks of F values) with statistics whose
shapes do not depend on K. A network makes the one that matches it (networks.py).
"""

from __future__ import annotations

import numpy as np


class RunningMeanStd:
    """Running mean and variance (parallel algorithm of Chan et al.), float64."""

    def __init__(self, shape: tuple[int, ...], epsilon: float = 1e-4):
        self.mean = np.zeros(shape)
        self.var = np.ones(shape)
        self.count = epsilon

    def update(self, x: np.ndarray) -> None:
        x = np.asarray(x, np.float64).reshape(-1, *self.mean.shape)
        batch_mean, batch_var, n = x.mean(0), x.var(0), x.shape[0]
        delta = batch_mean - self.mean
        total = self.count + n
        self.mean = self.mean + delta * n / total
        m2 = self.var * self.count + batch_var * n + delta**2 * self.count * n / total
        self.var = m2 / total
        self.count = total

    def normalize(self, x: np.ndarray, clip: float = 10.0) -> np.ndarray:
        return np.clip((x - self.mean) / np.sqrt(self.var + 1e-8), -clip, clip).astype(np.float32)

    def state_dict(self) -> dict:
        return {"mean": self.mean.copy(), "var": self.var.copy(), "count": self.count}

    def load_state_dict(self, d: dict) -> None:
        self.mean, self.var, self.count = np.array(d["mean"]), np.array(d["var"]), float(d["count"])


class BlockNormalizer:
    """Running statistics of observations made of G global values and K blocks of F values:
    the global values per dimension, the blocks per feature over every robot, so neither
    the statistics nor their shapes depend on K."""

    def __init__(self, n_global: int, n_block: int):
        self.n_global, self.n_block = n_global, n_block
        self.global_rms = RunningMeanStd((n_global,))
        self.block_rms = RunningMeanStd((n_block,))

    def update(self, x: np.ndarray) -> None:
        self.global_rms.update(x[:, :self.n_global])
        self.block_rms.update(x[:, self.n_global:])   # reshaped to (N K, F) rows

    def normalize(self, x: np.ndarray, clip: float = 10.0) -> np.ndarray:
        blocks = x[:, self.n_global:].reshape(len(x), -1, self.n_block)
        return np.concatenate([self.global_rms.normalize(x[:, :self.n_global], clip),
                               self.block_rms.normalize(blocks, clip).reshape(len(x), -1)], 1)

    def state_dict(self) -> dict:
        return {"global": self.global_rms.state_dict(), "block": self.block_rms.state_dict()}

    def load_state_dict(self, d: dict) -> None:
        self.global_rms.load_state_dict(d["global"])
        self.block_rms.load_state_dict(d["block"])
