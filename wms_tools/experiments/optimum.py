"""The exact optimum of a small warehouse beside the heuristics, on one slotted chain.

The numbers come from :mod:`wms_scheduler.optimal` (relative value iteration, every
heuristic's exact long-run mean queue); ``./wms optimal`` prints them and ``./wms
reproduce`` compares PPO with them.
"""

from __future__ import annotations

from sim_warehouse.config import WarehouseConfig
from wms_scheduler import optimal as opt
from wms_scheduler.policies import HEURISTICS


def optimum(cfg: WarehouseConfig, q_max: int = opt.DEFAULT_Q_MAX) -> dict:
    """The optimum of cfg's slotted MDP cut at Q = q_max, every heuristic's exact mean queue
    on the same chain and the optimal policy's thresholds, as the JSON keys of
    ``./wms optimal --json`` but preset and rates_override (ModelError on a warehouse the MDP
    cannot model)."""
    mdp = opt.SlotMDP.from_config(cfg, q_max)
    sol = opt.solve(mdp)
    best = opt.evaluate(mdp, sol.start)
    policies = []
    for name in (*HEURISTICS, "slowest_free"):
        try:
            start = (opt.slowest_free(mdp) if name == "slowest_free"
                     else opt.heuristic_start(mdp, name))
        except opt.ModelError as exc:
            policies.append({"name": name, "mean_queue": None, "gap": None,
                             "same_as_optimum": False, "at_cut": None, "note": str(exc)})
            continue
        ev = opt.evaluate(mdp, start)
        policies.append({"name": name, "mean_queue": ev.mean_queue,
                         "gap": ev.mean_queue / best.mean_queue - 1,
                         "same_as_optimum": bool((start == sol.start).all()),
                         "at_cut": ev.at_cut,
                         "note": "reference, not a heuristic" if name == "slowest_free" else ""})
    exact = [p for p in policies if p["mean_queue"] is not None and p["name"] in HEURISTICS]
    top = min(exact, key=lambda p: p["mean_queue"]) if exact else None
    tied = [p["name"] for p in exact if top and p["mean_queue"] <= top["mean_queue"] * (1 + 1e-12)]
    return {
        "warehouse": cfg.name,
        "q_max": mdp.q_max, "states": mdp.n_states, "slot_s": cfg.slot_s,
        "lambda_per_min": float(cfg.rate_per_s.sum() * 60), "load": mdp.load,
        "robots": [{"robot": mdp.robot_name(k), "type": cfg.fleet[k],
                    "speed_mps": float(cfg.speeds_mps[k]),
                    "mean_service_s": float(mdp.mean_service_s[k]),
                    "p_done": float(mdp.p_done[k])} for k in range(mdp.k)],
        "optimal": {"mean_queue": best.mean_queue, "gain_lower": sol.gain - sol.gain_error,
                    "gain_upper": sol.gain + sol.gain_error, "iterations": sol.iterations,
                    "seconds": sol.seconds, "converged": sol.converged, "at_cut": best.at_cut,
                    "dropped_per_slot": best.dropped_per_slot,
                    "idle_while_waiting": best.idle_while_waiting,
                    "utilization": best.utilization},
        "policies": policies,
        "best_heuristic": ({"name": top["name"], "tied": tied, "mean_queue": top["mean_queue"],
                            "gap": top["gap"]} if top else None),
        "thresholds": [{"busy": [mdp.robot_name(b) for b in t.busy],
                        "robot": mdp.robot_name(t.robot), "starts_from_q": t.starts_from,
                        "monotone": t.monotone} for t in opt.thresholds(mdp, sol.start)],
    }
