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


MODE_STYLE = {"fl": ("FL (federated)", "tab:blue"), "dl": ("DL (independent)", "tab:orange")}


def band_curves(curves: dict, key: str, ylabel: str, path: Path, title: str,
                levels: dict[str, dict[str, float]] | None = None) -> Path:
    """Figs 4-5: per warehouse, FL and DL mean over seeds with the 95% band, by episode
    (c["episode"]: the episode each point ends its moving average at); levels: per
    warehouse, named values drawn as horizontal lines (a heuristic's level)."""
    names = list(curves["fl"])
    fig, axes = plt.subplots(1, len(names), figsize=(5 * len(names), 3.8), squeeze=False)
    for ax, name in zip(axes[0], names):
        for mode, (label, colour) in MODE_STYLE.items():
            c = curves[mode][name][key]
            m, h = np.asarray(c["mean"]), np.nan_to_num(np.asarray(c["ci95"], float))
            ep = np.asarray(c.get("episode") or np.arange(1, len(m) + 1))
            ax.plot(ep, m, color=colour, label=label)
            ax.fill_between(ep, m - h, m + h, color=colour, alpha=0.2)
        for label, value in (levels or {}).get(name, {}).items():
            ax.axhline(value, color="k", linestyle="--", linewidth=1, label=label)
        ax.set(title=name, xlabel="episode", ylabel=ylabel)
        ax.grid(alpha=0.3)
        ax.legend()
    fig.suptitle(title)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path


def policies_and_bounds(evaluation: dict, theory: dict, path: Path, title: str) -> Path:
    """Fig 6: each policy's mean queue with its 95% CI, beside the queueing values."""
    names = list(theory)
    policies = [("fl", "FL"), ("dl", "DL"), ("fcfs_fastest", "fcfs_fastest"),
                ("nearest", "nearest")]
    lines = [("eq7_lq", "eq 7 bound", "k", "-"), ("ctmc_lq", "exact M/M/K (CTMC)", "k", ":"),
             ("eq1_lq", "eq 1 approx.", "tab:gray", "--"),
             ("pooled_lq_lower", "pooled lower bound", "tab:green", "-.")]
    fig, axes = plt.subplots(1, len(names), figsize=(5 * len(names), 4), squeeze=False)
    x = np.arange(len(policies))
    for ax, name in zip(axes[0], names):
        # theory describes the time average: compare it with that where it was measured
        rows = [evaluation[k][name].get("time_avg_queue", evaluation[k][name])
                for k, _ in policies]
        means = [r["mean"] for r in rows]
        errs = [np.nan_to_num(r["ci95"]) for r in rows]
        ax.bar(x, means, yerr=errs, capsize=4,
               color=["tab:blue", "tab:orange", "tab:purple", "tab:red"])
        for key, label, colour, style in lines:
            ax.axhline(theory[name][key], color=colour, linestyle=style, label=label)
        ax.set_xticks(x, [lab for _, lab in policies])
        ax.set(title=name, ylabel="time-average tasks waiting")
        ax.legend(fontsize=7)
        ax.grid(alpha=0.3, axis="y")
    fig.suptitle(title)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path


def rate_grids(grid: dict, mode: str, vmax: float, path: Path, title: str) -> Path:
    """Figs 7-8: mean queue over lambda_I x lambda_O, one panel per warehouse, one colour
    scale for FL and DL (logarithmic: unstable corners reach hundreds); x marks rho >= 1."""
    from matplotlib.colors import LogNorm

    rates = grid["rates_per_min"]
    names = list(grid[mode])
    fig, axes = plt.subplots(1, len(names), figsize=(4.6 * len(names), 4), squeeze=False)
    norm = LogNorm(vmin=1e-3, vmax=max(vmax, 1e-2))
    for ax, name in zip(axes[0], names):
        z = np.maximum(np.asarray(grid[mode][name]), 1e-3)
        im = ax.imshow(z, origin="lower", norm=norm, cmap="viridis",
                       extent=(rates[0] - 0.5, rates[-1] + 0.5, rates[0] - 0.5, rates[-1] + 0.5))
        rho = np.asarray(grid["rho"][name])
        for i, li in enumerate(rates):
            for j, lo in enumerate(rates):
                if rho[i, j] >= 1:
                    ax.plot(lo, li, "x", color="w", markersize=6)
        ax.set(title=name, xlabel="lambda_O (tasks/min)", ylabel="lambda_I (tasks/min)")
    fig.colorbar(im, ax=axes[0].tolist(), label="mean tasks waiting")
    fig.suptitle(title)
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path
