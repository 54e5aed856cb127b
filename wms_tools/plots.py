"""Figures from logged data (matplotlib, no display needed)."""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402


def _smooth(y: np.ndarray, window: int) -> np.ndarray:
    if len(y) < window or window < 2:
        return y
    return np.convolve(y, np.ones(window) / window, mode="valid")


def training_curves(logs: dict[str, list], path: Path, title: str) -> Path:
    """Episode reward and mean queue against episodes, one line per warehouse."""
    fig, (ax_r, ax_q) = plt.subplots(1, 2, figsize=(11, 4))
    for name, log in logs.items():
        if not log:
            continue
        ep = np.array([e.episode for e in log])
        window = max(1, len(log) // 20)
        for ax, values in ((ax_r, [e.reward for e in log]), (ax_q, [e.mean_queue for e in log])):
            y = _smooth(np.asarray(values), window)
            ax.plot(ep[len(ep) - len(y):], y, label=name)
    ax_r.set(xlabel="episode", ylabel="episode reward (eq 11)", title="reward")
    ax_q.set(xlabel="episode", ylabel="mean tasks waiting", title="queue length")
    for ax in (ax_r, ax_q):
        ax.grid(alpha=0.3)
        ax.legend()
    fig.suptitle(title + " (moving average over 5% of the episodes)")
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path
