"""``./wms analyze``: the queueing theory of every warehouse of a preset.

Prints, per warehouse, the service means under the engine's route model and under paper
eq 6, the service rates, the load rho, and the mean waiting queue by every formula we have
(paper eqs 7-8, the exact heterogeneous M/M/K, eq 1, the pooled lower bound). The numbers
come from :func:`sim_warehouse.theory.warehouse_analysis`.
"""

from __future__ import annotations

import argparse
import sys

from sim_warehouse.config import load_preset
from sim_warehouse.theory import SERVICE_MEAN_MODELS, warehouse_analysis
from wms_tools.cli.common import parse_rates, print_result, run_command

PROG = "wms analyze"

_QUEUE_KEYS = """\
    mu_per_s, mu_per_min      total service rate mu = sum mu_k
    rho                       lambda / mu
    stable                    rho < 1
    p0_eq8                    eq 8, rates sorted fastest first
    eq7_lq                    eq 7 as written, rates fastest first: exact Lq of the birth-death
                              chain whose busy robots are always the fastest ones; below the
                              exact exponential-model value
    eq7_lq_slowest_first      eq 7 with the rates slowest first: above it
    ctmc_lq                   exact Lq of heterogeneous M/M/K, oldest task to the fastest free
                              robot (CTMC over busy robots per type)
    ctmc_lq_slowest_first     the same, task to the slowest free robot
    mmk_rate_matched_lq       Erlang C Lq of K servers of rate mu/K
    eq1_lq                    eq 1 (Lee-Longton): (scv + 1)/2 * mmk_rate_matched_lq
    pooled_L                  L of the pooled M/G/1 of rate mu with the fleet's scv
                              (Pollaczek-Khinchine): a lower bound on tasks in system
    pooled_lq_lower           max(0, pooled_L - min(K, lambda / min mu_k)): lower bound on Lq
    pooled_L_exponential, pooled_lq_lower_exponential
                              the same with scv = 1: proven bounds for exponential service"""

EPILOG = f"""\
Queue values are time-average numbers of waiting tasks (not in service) of continuous-time
models: compare them with `./wms evaluate`'s time_avg_queue, not with its mean_queue (the
count right after each decision, which misses the tasks that arrive during a slot). Rates
are per second unless a key says per_min. Where rho >= 1 a queue is infinite: JSON null.

JSON (--json): one object {{"preset": NAME_OR_PATH, "rates_override": [LI, LO] or null,
"warehouses": [...]}}, one entry per warehouse with the keys
    warehouse, warehouse_id   "warehouse_<m>", m
    n_robots                  K
    lambda_I_per_min, lambda_O_per_min
                              storage and retrieval arrival rates
    lambda_per_s, lambda_per_min
                              lambda = lambda_I + lambda_O
    storage_fraction          lambda_I / lambda (0.5 without arrivals)
    robot_types               list of {{type, count, speed_mps, pick_place_s,
                              mean_service_s: {{route, eq6, eq6_exact}},
                              mu_per_s: {{route, eq6, eq6_exact}}, scv}}:
                              E[X_k] [s] and mu_k = 1/E[X_k] under the engine's route model
                              (long-run route, storage fraction as above), paper eq 6
                              ((eq 3 + eq 5)/v) and eq 6 with the exact block-to-block mean;
                              scv = route-model Var(X)/E[X]^2
    mu_k_per_s                route-model mu_k of every robot, fleet order
    slot_s                    the decision slot [s]
    slotted_mean_service_s    (in robot_types) E[ceil(X / slot_s) slot_s] [s] under the preset's
                              service model: the engine frees a robot only at a decision, so
                              a task holds it for whole slots
    mu_slotted_per_min, rho_slotted
                              sum_k 1 / slotted_mean_service_s and lambda over it: the load
                              with the slot, what the engine runs at (the queue formulas
                              below are continuous-time and use rho)
    scv                       the fleet's route-model SCV (robots' SCVs weighted by mu_k)
    route_scv                 SCV of the route length (= scv when pick/place times are 0)
    layout                    {{eq3_station_to_block_m (closed form), eq3_enumerated_m (mean of
                              eq 2 over all blocks), eq5_block_to_block_m (eq 5),
                              exact_block_to_block_m (mean of eq 4 over independent uniform
                              blocks), eq6_route_m (eq 3 + eq 5), eq6_exact_route_m,
                              route_model_mean_m, route_model_sd_m (the engine's long-run
                              route), eq6_route_scv (SCV of eq 6's block -> item -> station
                              route)}}
{_QUEUE_KEYS}
                              (all of these under the route model's mu_k)
    eq6, eq6_exact            objects with the same queue keys under eq 6's service means
                              (the SCV stays the route model's)
    warnings                  list of strings: "unstable: rho = 1.07 >= 1 (...)" when the
                              route model is overloaded (stderr: warning), "unstable under
                              eq 6's means: ..." when only eq 6 is (stderr: note)

Exit status: 0 ok, 2 bad usage, bad preset or bad configuration value.
"""


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog=PROG,
        description="Queueing theory of every warehouse of a preset: service rates, load and\n"
                    "the mean waiting queue by paper eqs 1 and 7-8, the exact heterogeneous\n"
                    "M/M/K and a pooled lower bound.",
        epilog=EPILOG,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("--preset", default="paper", metavar="NAME_OR_PATH",
                   help="preset name (config/<name>.yaml) or a YAML path (default: paper)")
    p.add_argument("--json", action="store_true", help="print one JSON object and nothing else")
    p.add_argument("--rates", metavar="LI,LO",
                   help="override every warehouse's lambda_I,lambda_O [tasks/min]")
    return p


def analyze(preset: str, rates: tuple[float, float] | None = None) -> dict:
    """The --json object for a preset (ConfigError on a bad preset or value)."""
    cfgs = load_preset(preset)
    if rates is not None:
        cfgs = [c.replace(rate_storage_per_min=rates[0], rate_retrieval_per_min=rates[1])
                for c in cfgs]
    return {
        "preset": str(preset),
        "rates_override": list(rates) if rates is not None else None,
        "warehouses": [warehouse_analysis(c) for c in cfgs],
    }


def _fmt(x, digits: int = 4) -> str:
    if x is None:
        return "inf"
    if isinstance(x, bool):
        return "yes" if x else "no"
    if isinstance(x, int):
        return str(x)
    if x == 0:
        return "0"
    return f"{x:.{digits}g}"


def _rows(w: dict) -> list[tuple[str, str | None]]:
    """(label, value) rows of one warehouse; value None starts a section."""
    lay = w["layout"]
    rows: list[tuple[str, str | None]] = [
        ("Arrivals", None),
        ("lambda_I, lambda_O [/min]",
         f"{_fmt(w['lambda_I_per_min'])}, {_fmt(w['lambda_O_per_min'])}"),
        ("lambda [/min]", _fmt(w["lambda_per_min"])),
        ("Routes [m]", None),
        ("eq 3 E[d_ij] (closed form / enumerated)",
         f"{_fmt(lay['eq3_station_to_block_m'])} / {_fmt(lay['eq3_enumerated_m'])}"),
        ("eq 5 block-to-block (paper / exact)",
         f"{_fmt(lay['eq5_block_to_block_m'])} / {_fmt(lay['exact_block_to_block_m'])}"),
        ("eq 6 route (paper / exact eq 5)",
         f"{_fmt(lay['eq6_route_m'])} / {_fmt(lay['eq6_exact_route_m'])}"),
        ("route model mean (sd), engine",
         f"{_fmt(lay['route_model_mean_m'])} ({_fmt(lay['route_model_sd_m'], 3)})"),
        ("SCV: route model / eq 6 route",
         f"{_fmt(w['scv'], 3)} / {_fmt(lay['eq6_route_scv'], 3)}"),
        ("Fleet", None),
    ]
    for t in w["robot_types"]:
        rows.append((f"{t['type']}: count, speed m/s, pick/place s",
                     f"{t['count']}, {_fmt(t['speed_mps'], 3)}, {_fmt(t['pick_place_s'], 3)}"))
    rows.append(("Service E[X_k] [s]: route / eq 6 / eq 6 exact", None))
    for t in w["robot_types"]:
        ms = t["mean_service_s"]
        rows.append((f"E[X] {t['type']}", " / ".join(_fmt(ms[m]) for m in SERVICE_MEAN_MODELS)))
    for t in w["robot_types"]:
        rows.append((f"E[X] {t['type']}, rounded up to whole slots",
                     _fmt(t["slotted_mean_service_s"])))
    rows.append(("Service rates [/min]: route / eq 6 / eq 6 exact", None))
    for t in w["robot_types"]:
        rows.append((f"mu_k {t['type']}",
                     " / ".join(_fmt(t["mu_per_s"][m] * 60, 3) for m in SERVICE_MEAN_MODELS)))
    rows.append(("mu = sum mu_k",
                 " / ".join(_fmt(w[m]["mu_per_min"]) if m != "route" else _fmt(w["mu_per_min"])
                            for m in SERVICE_MEAN_MODELS)))
    rows.append(("rho = lambda / mu",
                 " / ".join(_fmt(w[m]["rho"], 3) if m != "route" else _fmt(w["rho"], 3)
                            for m in SERVICE_MEAN_MODELS)))
    rows.append((f"rho with the {_fmt(w['slot_s'], 3)} s slot (whole slots per task)",
                 _fmt(w["rho_slotted"], 3)))
    rows.append(("Time-average waiting queue, route mu_k [tasks]", None))
    scv = _fmt(w["scv"], 2)
    rows += [
        ("p0 (eq 8, fastest first)", _fmt(w["p0_eq8"])),
        ("eq 7 bound (fastest-first, exponential model)", _fmt(w["eq7_lq"])),
        ("eq 7 slowest-first", _fmt(w["eq7_lq_slowest_first"])),
        ("exact heterogeneous M/M/K (CTMC), fastest free", _fmt(w["ctmc_lq"])),
        ("exact heterogeneous M/M/K (CTMC), slowest free", _fmt(w["ctmc_lq_slowest_first"])),
        ("rate-matched M/M/K (Erlang C)", _fmt(w["mmk_rate_matched_lq"])),
        (f"eq 1 Lee-Longton approx (SCV={scv})", _fmt(w["eq1_lq"])),
        (f"pooled single-server lower bound, L (SCV={scv})", _fmt(w["pooled_L"])),
        ("pooled single-server lower bound, Lq", _fmt(w["pooled_lq_lower"])),
        ("Time-average waiting queue, eq 6 mu_k [tasks]", None),
        ("eq 7 bound (fastest-first, exponential model)", _fmt(w["eq6"]["eq7_lq"])),
        ("exact heterogeneous M/M/K (CTMC)", _fmt(w["eq6"]["ctmc_lq"])),
        (f"eq 1 Lee-Longton approx (SCV={scv})", _fmt(w["eq6"]["eq1_lq"])),
    ]
    return rows


def _print_table(result: dict) -> None:
    from rich.console import Console
    from rich.markup import escape
    from rich.table import Table

    ws = result["warehouses"]
    title = f"wms analyze: preset {result['preset']}"
    if result["rates_override"]:
        li, lo = result["rates_override"]
        title += f" (rates overridden: lambda_I={_fmt(li)}, lambda_O={_fmt(lo)} /min)"
    per_w = [_rows(w) for w in ws]
    labels = [[label for label, _ in rows] for rows in per_w]
    # One column per warehouse where the rows line up (same robot types), else one table each.
    groups = [list(range(len(ws)))] if all(x == labels[0] for x in labels) else [
        [n] for n in range(len(ws))]
    console = Console()
    for group in groups:
        table = Table(title=title, show_lines=False)
        table.add_column("quantity", style="bold", no_wrap=True)
        for n in group:
            table.add_column(ws[n]["warehouse"], justify="right")
        for r, (label, value) in enumerate(per_w[group[0]]):
            if value is None:
                table.add_section()
                table.add_row(f"[cyan]{escape(label)}[/cyan]", *[""] * len(group))
            else:
                table.add_row(escape(label), *[escape(per_w[n][r][1]) for n in group])
        console.print(table)
    console.print("Queues are time-average numbers of waiting tasks of continuous-time "
                  "models: compare them with the time-average queue of `./wms evaluate`, not "
                  "its after-decision count. eq 7 is exact for a chain whose "
                  "busy robots are always the fastest: below the exact exponential-model value "
                  "(CTMC); both assume exponential service, the engine's routes are far less "
                  "variable (SCV above). `--help` explains every key of --json.",
                  highlight=False)


def _run(args: argparse.Namespace) -> int:
    rates = parse_rates(args.rates) if args.rates is not None else None
    result = analyze(args.preset, rates)
    for w in result["warehouses"]:
        for msg in w["warnings"]:
            level = "warning" if msg.startswith("unstable:") else "note"
            print(f"{PROG}: {level}: {w['warehouse']}: {msg}", file=sys.stderr)
    print_result(result, args.json, _print_table)
    return 0


def main(argv: list[str] | None = None) -> int:
    return run_command(PROG, _parser(), _run, argv)


if __name__ == "__main__":
    sys.exit(main())
