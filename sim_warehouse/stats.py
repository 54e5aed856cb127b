"""Confidence intervals for simulation output."""

from __future__ import annotations

import numpy as np
from scipy import stats


def mean_ci(samples, confidence: float = 0.95) -> tuple[float, float]:
    """Mean and half-width of the t confidence interval of independent samples."""
    x = np.asarray(samples, dtype=np.float64)
    if x.size < 2:
        return float(x.mean()) if x.size else float("nan"), float("nan")
    half = stats.t.ppf(0.5 + confidence / 2, x.size - 1) * x.std(ddof=1) / np.sqrt(x.size)
    return float(x.mean()), float(half)


def batch_means_ci(series, batches: int = 20, confidence: float = 0.95) -> tuple[float, float]:
    """Mean and CI half-width of one long correlated series by the method of batch means:
    the series is cut into `batches` consecutive batches whose means are nearly independent."""
    x = np.asarray(series, dtype=np.float64)
    usable = x.size - x.size % batches
    if usable < batches * 2:
        return mean_ci(x, confidence)
    return mean_ci(x[:usable].reshape(batches, -1).mean(axis=1), confidence)
