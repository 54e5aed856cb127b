"""The reproduction's outputs from its results: results.json, Figs 4-8 and RESULTS.md, the
verdicts on the paper's claims included. Everything here reads the results dict that
:func:`wms_tools.experiments.reproduce.run` returns; nothing is measured again."""

from __future__ import annotations

import json
from pathlib import Path

from wms_tools.experiments import plots

FIGURES = {
    "fig4_reward.png": "Fig 4: episode reward (eq 11) over all {episodes}+ training episodes per "
                       "warehouse (moving average over {curve_window} episodes), FL vs DL, "
                       "mean and 95% band over {seeds} seeds; '{profile}' training profile",
    "fig5_queue.png": "Fig 5: mean tasks waiting after each decision per training episode "
                      "(moving average over {curve_window} episodes), FL vs DL, mean and 95% "
                      "band over {seeds} seeds",
    "fig6_bounds.png": "Fig 6: time-average tasks waiting of the trained FL and DL policies "
                       "(sampled actions, {eval_episodes} held-out episodes per seed, 95% CI "
                       "over seeds) beside fcfs_fastest, nearest (95% CI over episodes), the "
                       "eq 7 bound, the exact M/M/K value, eq 1 and the pooled lower bound "
                       "(time averages too)",
    "fig7_fl_grid.png": "Fig 7: mean queue of the FL policies over lambda_I x lambda_O in 1..6 "
                        "per minute ({grid_episodes} episodes per point and seed, mean over "
                        "seeds); x: rho >= 1",
    "fig8_dl_grid.png": "Fig 8: the same for the DL policies, on the same colour scale",
}


def write_outputs(results: dict, out: Path) -> None:
    plan = results["plan"]
    results["figures"] = {f: c.format(**plan) for f, c in FIGURES.items()}
    results["verdict"] = verdict(results)
    (out / "results.json").write_text(json.dumps(results, indent=2) + "\n")
    title = f"preset {results['preset']}, {plan['seeds']} seeds, commit {results['commit']}"
    plots.band_curves(results["curves"], "reward", "episode reward", out / "fig4_reward.png",
                      f"Fig 4: reward, {title}")
    plots.band_curves(results["curves"], "queue", "mean tasks waiting", out / "fig5_queue.png",
                      f"Fig 5: queue, {title}")
    plots.policies_and_bounds(results["evaluation"], results["theory"], out / "fig6_bounds.png",
                              f"Fig 6: trained policies, heuristics and bounds, {title}")
    grid = results["grid"]
    vmax = max(max(max(row) for row in g) for mode in ("fl", "dl") for g in grid[mode].values())
    plots.rate_grids(grid, "fl", vmax, out / "fig7_fl_grid.png", f"Fig 7: FL, {title}")
    plots.rate_grids(grid, "dl", vmax, out / "fig8_dl_grid.png", f"Fig 8: DL, {title}")
    (out / "RESULTS.md").write_text(markdown(results))


def _compared(a: dict, b: dict) -> str:
    if not (half_width(a) or half_width(b)):
        return "one seed each: no interval"
    return "intervals overlap" if _overlap(a, b) else "intervals apart"


def _overlap(a: dict, b: dict) -> bool:
    return abs(a["mean"] - b["mean"]) <= half_width(a) + half_width(b)


def half_width(x: dict) -> float:
    """A {mean, ci95} entry's half-width, 0 where it has none (one seed: NaN)."""
    h = x.get("ci95")
    return 0.0 if h is None or h != h else h   # NaN (one seed): no interval


def verdict(results: dict) -> list[str]:
    """Plain sentences, computed from the numbers."""
    ev = results["evaluation"]
    lines = []
    for name in results["warehouses"]:
        fl, dl = ev["fl"][name], ev["dl"][name]
        q = results["quality"][name]
        best = q["best_heuristic"]
        pr = results["paired"][name]
        paired = _reading(pr["reward"]["fl_minus_dl"], pr["queue"]["fl_minus_dl"])
        no_worse = [label for key, label in (("fl", "FL"), ("fl_greedy", "FL greedy"),
                                             ("dl", "DL"), ("dl_greedy", "DL greedy"))
                    if q[key]["no_worse"]]
        lines.append(
            f"{name}: evaluation FL {_pm(fl)} vs DL {_pm(dl)} "
            f"({_compared(fl, dl)}); paired "
            f"over seeds, end of training: {paired}"
            f"; best heuristic {best} {q['best_heuristic_mean']:.3f}: no worse than it: "
            f"{', '.join(no_worse) or 'none of the trained policies'}.")
    grid = results["grid"]
    wins = sum(f < d for name in results["warehouses"]
               for rf, rd in zip(grid["fl"][name], grid["dl"][name]) for f, d in zip(rf, rd))
    total = len(results["warehouses"]) * len(grid["rates_per_min"]) ** 2
    lines.append(f"Off the training rates (Figs 7-8): FL's queue below DL's at {wins} of "
                 f"{total} grid points.")
    o = results["optimum"]
    b = o["best_heuristic"]
    lines.append(f"Small instance: PPO {o['ppo']['gap']:+.2%} from the optimum "
                 f"({o['ppo']['mean']:.4f} +- {o['ppo']['ci95']:.4f} vs {o['optimal']:.4f}); "
                 f"best heuristic {b['name']} {b['gap']:+.2%}.")
    mixed = results["per_robot"]["mixed_fleets"]["evaluation"]
    for name in mixed["fl"]:
        fl, dl = mixed["fl"][name], mixed["dl"][name]
        lines.append(f"Mixed fleets, {name}: per-robot FL {_pm(fl)} vs DL {_pm(dl)} "
                     f"({_compared(fl, dl)}); nearest {_pm(mixed['nearest'][name])}.")
    return lines


def _paired_section(results: dict) -> list[str]:
    pr = results.get("paired")
    if not pr:
        return []
    out = ["## The paper's claims, paired over seeds", "",
           f"Seed s's FL run against seed s's DL run (same initial model, same training "
           f"seeds); {pr['tail']}; FL - DL, mean +- 95% CI over {len(pr['seeds'])} seeds. "
           "Figs 4-5 claim FL converges to a higher reward and a lower queue.", "",
           "| warehouse | reward FL - DL | queue FL - DL | reading |", "|---|---|---|---|"]
    for name in results["warehouses"]:
        r, q = pr[name]["reward"]["fl_minus_dl"], pr[name]["queue"]["fl_minus_dl"]
        out.append(f"| {name} | {_pm(r)} | {_pm(q)} | {_reading(r, q)} |")
    ev, th = results["evaluation"], results["theory"]
    out += ["", "Fig 6 claims the trained policies stay below the eq 7 bound (time averages):",
            "", "| warehouse | eq 7 bound | FL time average | DL time average |",
            "|---|---|---|---|"]
    for name in results["warehouses"]:
        cells = []
        for mode in ("fl", "dl"):
            t = ev[mode][name].get("time_avg_queue")
            below = t is not None and t["mean"] + half_width(t) < th[name]["eq7_lq"]
            cells.append("-" if t is None else
                         f"{_pm(t)} ({'below' if below else 'not below'})")
        out.append(f"| {name} | {th[name]['eq7_lq']:.3f} | {cells[0]} | {cells[1]} |")
    return out + [""]


def _reading(r: dict, q: dict) -> str:
    def side(x, better_high):
        if half_width(x) == 0 or abs(x["mean"]) <= half_width(x):
            return "no difference shown"
        return "FL better" if (x["mean"] > 0) == better_high else "DL better"
    return f"reward: {side(r, True)}; queue: {side(q, False)}"


def _quality_section(results: dict) -> list[str]:
    qual = results.get("quality")
    if not qual:
        return []
    out = ["## Against the best heuristic, and the headroom", "",
           "Trained policy minus the best heuristic (after decision, the same held-out "
           "episodes), mean +- 95% CI over seeds; 'no worse' if the interval reaches 0 or "
           "below. Gap closed: (best heuristic - policy) / (best heuristic - rollout "
           "reference); 1 = as good as the reference, 0 = the heuristic, < 0 worse; '-' "
           "where the reference is not below the heuristic by more than its CI (no gap "
           "to close).", "",
           "| warehouse | best heuristic | policy | minus best | no worse | gap closed |",
           "|---|---|---|---|---|---|"]
    for name in results["warehouses"]:
        row = qual[name]
        for key, label in POLICY_ROWS[:4]:
            r = row[key]
            gap = r.get("gap_closed")
            out.append(f"| {name} | {row['best_heuristic']} {row['best_heuristic_mean']:.3f} | "
                       f"{label} | {_pm(r['minus_best'])} | "
                       f"{'yes' if r['no_worse'] else 'no'} | "
                       f"{'-' if gap is None else f'{gap:.2f}'} |")
    return out + [""]


def _pm(x: dict) -> str:
    h = x.get("ci95")
    return f"{x['mean']:.3f}" + ("" if h is None or h != h else f" +- {h:.3f}")


POLICY_ROWS = (("fl", "FL, sampled actions"), ("fl_greedy", "FL, most probable action"),
               ("dl", "DL, sampled actions"), ("dl_greedy", "DL, most probable action"),
               ("fcfs_fastest", "fcfs_fastest"), ("nearest", "nearest"),
               ("rollout", "rollout reference (not learned)"))


def _cell(x: dict | None) -> str:
    return "-" if x is None else _pm(x)


def markdown(results: dict) -> str:
    plan, ev, th = results["plan"], results["evaluation"], results["theory"]
    tr = results.get("training", {})
    out = [f"# Results: preset {results['preset']}", "",
           f"Generated by `./wms reproduce` from results.json. Commit {results['commit']}; "
           f"{plan['seeds']} seeds; {tr.get('main_episodes', '?')} training episodes of "
           f"720 slots per warehouse, FL and DL ({tr.get('main_updates', '?')} PPO updates of "
           f"{plan['envs']} parallel copies x {plan['rollout_steps']} steps, profile "
           f"'{plan['profile']}'); FL with Omega = {plan['omega']}, M-bar = {plan['m_bar']}; "
           f"{tr.get('env_steps', 0) / 1e6:.0f}M env steps in all; training "
           f"{results['train_wall_s']:.0f} s, all {results['wall_s']:.0f} s."
           + (f" Tables and figures rewritten from results.json by commit "
              f"{results['report_commit']} (`./wms reproduce --report-only`)."
              if results.get("report_commit") else ""), "",
           "Held-out episodes. Three measures: *after decision*, tasks waiting right after "
           "each slot's decision (eq 10's Q, what the reward sees); *time average*, tasks "
           "waiting averaged over time (what Little's law, eq 1, eq 7 and the CTMC describe: "
           "the bounds are compared with this column only); *wait*, seconds from arrival to "
           "dispatch. FL and DL: mean over seeds +- 95% CI over seeds (each seed's policy over "
           f"{plan['eval_episodes']} episodes); heuristics and the rollout reference: +- 95% "
           "CI over episodes.", ""]
    for name in results["warehouses"]:
        out += [f"## {name} (rho {th[name]['rho']:.3f})", "",
                "| policy or bound | after decision | time average | wait [s] |",
                "|---|---|---|---|"]
        for key, label in POLICY_ROWS:
            if key in ev:
                e = ev[key][name]
                out.append(f"| {label} | {_pm(e)} | {_cell(e.get('time_avg_queue'))} | "
                           f"{_cell(e.get('mean_wait_s'))} |")
        for key, label in (("eq7_lq", "eq 7 bound"), ("ctmc_lq", "exact M/M/K (CTMC)"),
                           ("eq1_lq", "eq 1 approximation"),
                           ("pooled_lq_lower", "pooled-server lower bound")):
            out.append(f"| {label} | - | {th[name][key]:.3f} | - |")
        out.append("")
    out += _paired_section(results) + _quality_section(results)
    out += ["## Ablation: Omega (local epochs) and M-bar (warehouses per round)", "",
            f"Trained on {plan['ablation_episodes']} episodes per warehouse (the main "
            "setting's row too), mean queue after decision, sampled actions.", "",
            "| Omega | M-bar | seeds | " + " | ".join(results["warehouses"]) + " |",
            "|---|---|---|" + "---|" * len(results["warehouses"])]
    for row in results["ablation"]:
        out.append(f"| {row['omega']} | {row['m_bar']} | {row['seeds']} | "
                   + " | ".join(_pm(row["queue"][n]) for n in results["warehouses"]) + " |")
    pr = results["per_robot"]
    mixed = pr["mixed_fleets"]
    out += ["", "## Past the paper: one model for any fleet size", "",
            "A per-robot agent (`--network per_robot --observation per_robot`: weights shared "
            "over robots, so its shapes do not depend on the fleet size) on "
            "config/mixed_fleets.yaml, whose warehouses federate although their fleets differ; "
            f"{plan['per_robot_seeds']} seed(s), {plan['per_robot_episodes']} training "
            "episodes per warehouse (less than a tenth of the main budget: its network "
            "costs about 8x the MLP's per step).", "",
            "| warehouse | robots | rho | FL per-robot | DL per-robot | fcfs_fastest | nearest |",
            "|---|---|---|---|---|---|---|"]
    for name, k in mixed["fleets"].items():
        e = mixed["evaluation"]
        out.append(f"| {name} | {k} | {mixed['theory'][name]['rho']:.3f} | {_pm(e['fl'][name])} "
                   f"| {_pm(e['dl'][name])} | {_pm(e['fcfs_fastest'][name])} "
                   f"| {_pm(e['nearest'][name])} |")
    out += ["", "On the paper's warehouses, the per-robot model federated beside the paper's "
            "fixed-size model (FL):", "",
            "| warehouse | FL per-robot | FL fixed-size (MLP) |", "|---|---|---|"]
    for name in results["warehouses"]:
        out.append(f"| {name} | {_pm(pr['paper_fl']['fl'][name])} | {_pm(ev['fl'][name])} |")
    o = results["optimum"]
    out += ["", "## PPO against the optimum (config/small.yaml, exponential service)", "",
            "| policy | mean queue | gap to the optimum |", "|---|---|---|",
            f"| optimal (`./wms optimal`, exact) | {o['optimal']:.4f} | - |"]
    for name, q in o["heuristics"].items():
        if q is not None:
            out.append(f"| {name} (exact) | {q:.4f} | {q / o['optimal'] - 1:+.2%} |")
    out += [f"| PPO, {o['ppo']['updates']} updates (simulated, 95% CI) | {_pm(o['ppo'])} | "
            f"{o['ppo']['gap']:+.2%} |", "", "## What the evidence says", "",
            *(f"- {v}" for v in results["verdict"]), "",
            "## Figures", "", *(f"- `{f}`: {c}" for f, c in results["figures"].items()), ""]
    return "\n".join(out)
