"""Queueing theory of one warehouse: the paper's formulas (eqs 1, 3, 5-8) beside exact values.

Pure (numpy only, no ROS). Rates are per second, times in seconds, lengths in metres.
Every "queue" here is the mean number of tasks *waiting* (not in service), the paper's
E[Q] of eq 7 and Q_I + Q_O of eq 10.

What the formulas are, measured on the paper's layout (DESIGN section 2):

* Service means. Eq 6 takes a task's route as E[d_ij] (eq 3, 85.6 m) + E[d_ij->i'j'] (eq 5,
  78.0 m) = 163.6 m. Eq 5 approximates E|i - i'| by n/2; the exact mean for independent
  uniform blocks is (n^2 - 1)/(3n), giving 51.7 m and an exact eq-6 route of 137.3 m. The
  engine does not use eq 6's structure at all: it routes each task from where its robot
  stands (``layout.route_m``), so a task's mean route is a mixture over the four
  (start, kind) cases 85.6 (station, storage), 171.2 (station, retrieval), 171.2 (block,
  storage), 137.3 (block, retrieval) m; at half storage, half retrieval that is 141.3 m
  (``layout.mean_route_m``). Eq 6's "block -> item -> station" is only the last case.
  In closed form the route model's mean is 2 E[d2] - p (1 - p) (2 E[d2] - E[d4]) with p the
  storage fraction: symmetric in p, largest (2 E[d2] = 171.2 m) with one kind only.
* Eqs 7-8 are the exact queue of a birth-death chain in which, with n tasks in service,
  the service rate is the sum of the n *fastest* rates, i.e. the busy robots are always the
  fastest ones. A real fleet (even with exponential service and "fastest free robot first")
  cannot keep that up: when a fast robot finishes while slow ones are busy, the slow ones
  stay busy. So eq 7 is *below* the exact exponential-model value
  (:func:`hetero_exact_lq`), which lies between the fastest-first and slowest-first
  orderings of eq 7. It can be above the real (route) system only because route times vary
  little, against C^2 = 1 for the exponential model the formula comes from: C^2 = 0.17 for
  the engine's route model at 50/50 (0.07-0.14 within each (start, kind) case, the rest
  from mixing them), 0.09 for eq 6's single block -> item -> station route.
* Eq 1 (Lee and Longton) with a rate-matched homogeneous M/M/K: K servers of rate mu/K.
* Slotting. Every formula here is continuous-time. The engine decides once per slot, so a
  task holds its robot for ceil(X / slot_s) whole slots (:func:`slotted_service_means_s`):
  the load with the slot (:func:`slotted_rho`) is higher, 0.915 against 0.883 for
  paper_heavy's warehouse 2 at 5 s. The queues are time averages, what the runner's
  ``time_avg_queue`` measures, not its after-decision ``mean_queue``.
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Sequence
from functools import lru_cache
from typing import Any, NamedTuple

import numpy as np
from numpy.typing import ArrayLike

from .config import Layout, WarehouseConfig
from .layout import (
    block_to_block_m,
    blocks,
    mean_block_to_block_eq5_m,
    mean_block_to_block_m,
    mean_route_m,
    mean_station_to_block_m,
    station_to_block_m,
)

SERVICE_MEAN_MODELS = ("route", "eq6", "eq6_exact")
ORDERS = ("fastest_first", "slowest_first")


# Layout expectations -------------------------------------------------------------------
def eq3_enumerated_m(layout: Layout) -> float:
    """Eq 3 by enumeration: the mean of eq 2's d_ij over all P*Q blocks."""
    i, j = blocks(layout)
    return float(np.mean(station_to_block_m(layout, i, j)))


def block_to_block_enumerated_m(layout: Layout) -> float:
    """Mean of eq 4 over all (P*Q)^2 ordered pairs of blocks (the exact E[d_ij->i'j'])."""
    i, j = blocks(layout)
    return float(np.mean(block_to_block_m(layout, i[:, None], j[:, None], i[None, :], j[None, :])))


def storage_fraction(cfg: WarehouseConfig) -> float:
    """lambda_I / lambda: the share of storage tasks (0.5 when there are no arrivals)."""
    li, lo = (float(x) for x in cfg.rate_per_s)
    return li / (li + lo) if li + lo > 0 else 0.5


@lru_cache(maxsize=64)
def _route_distribution(layout: Layout, p: float) -> tuple[np.ndarray, np.ndarray]:
    """Every route length of the engine's long-run route model with its probability.

    A robot whose tasks are i.i.d., storage with probability p, starts a task at a uniform
    block (where its last storage left it) with probability p, else at the stations.
      station, storage:   d2(item)                    prob (1-p) p     / N
      station, retrieval: 2 d2(item)                  prob (1-p)^2     / N
      block b, storage:   d2(b) + d2(item)            prob p^2         / N^2
      block b, retrieval: d4(b, item) + d2(item)      prob p (1-p)     / N^2
    with d2 = eq 2, d4 = eq 4 and N = P Q blocks.
    """
    i, j = blocks(layout)
    n = i.size
    d2 = station_to_block_m(layout, i, j)
    d4 = block_to_block_m(layout, i[:, None], j[:, None], i[None, :], j[None, :])
    lengths = np.concatenate([
        d2,
        2 * d2,
        (d2[:, None] + d2[None, :]).ravel(),       # [start b, item]
        (d4 + d2[None, :]).ravel(),
    ])
    probs = np.concatenate([
        np.full(n, (1 - p) * p / n),
        np.full(n, (1 - p) ** 2 / n),
        np.full(n * n, p * p / n**2),
        np.full(n * n, p * (1 - p) / n**2),
    ])
    lengths.setflags(write=False)
    probs.setflags(write=False)
    return lengths, probs


def route_moments_m(layout: Layout, p: float) -> tuple[float, float]:
    """(mean [m], variance [m^2]) of the route model's task route, exact by enumeration."""
    lengths, probs = _route_distribution(layout, float(p))
    mean = float(probs @ lengths)
    var = float(probs @ (lengths - mean) ** 2)
    return mean, var


def service_scv(layout: Layout, p: float, speed_mps: float, pick_place_s: float = 0.0) -> float:
    """C^2 = Var(X) / E[X]^2 of X = route / v + pick_place_s under the route model.

    Var(X) = Var(route) / v^2 and E[X] = E[route] / v + pp, so with pp = 0 it is
    Var(route) / E[route]^2, the same for every speed.
    """
    mean, var = route_moments_m(layout, p)
    return (var / speed_mps**2) / (mean / speed_mps + pick_place_s) ** 2


def eq6_route_scv(layout: Layout) -> float:
    """C^2 of eq 6's route, d4(b, item) + d2(item) for independent uniform blocks b, item."""
    i, j = blocks(layout)
    d = (block_to_block_m(layout, i[:, None], j[:, None], i[None, :], j[None, :])
         + station_to_block_m(layout, i, j)[None, :])
    return float(d.var() / d.mean() ** 2)


def route_scv(layout: Layout, p: float) -> float:
    """C^2 of the route length itself (= of the service time when pick/place time is 0)."""
    mean, var = route_moments_m(layout, p)
    return var / mean**2


# Service means (eq 6 and the route model) ------------------------------------------------
def service_means_s(cfg: WarehouseConfig, model: str = "route") -> np.ndarray:
    """E[X_k] [s] of every robot, fleet order, plus its pick/place time.

    model:
      "route":     the engine's long-run route model, storage fraction lambda_I/lambda:
                   layout.mean_route_m / v_k (141.3 m at 50/50 on the paper layout).
      "eq6":       paper eq 6: (E[d_ij] eq 3 + E[d_ij->i'j'] eq 5) / v_k (163.6 m).
      "eq6_exact": eq 6 with the exact block-to-block mean (n^2-1)/(3n) (137.3 m).
    The route model is not eq 6 with a better constant: it averages the four (start,
    kind) cases (see the module docstring); eq 6 is its "block, retrieval" case with eq 5
    in place of the exact block-to-block mean.
    """
    lay = cfg.layout
    if model == "route":
        route = mean_route_m(lay, storage_fraction(cfg))
    elif model == "eq6":
        route = mean_station_to_block_m(lay) + mean_block_to_block_eq5_m(lay)
    elif model == "eq6_exact":
        route = mean_station_to_block_m(lay) + mean_block_to_block_m(lay)
    else:
        raise ValueError(f"model {model!r}: expected one of {', '.join(SERVICE_MEAN_MODELS)}")
    return route / cfg.speeds_mps + cfg.pick_place_s


_BOUNDARY_S = 1e-9  # the engine's tolerance: a task this close to a boundary ends on it


def slotted_service_means_s(cfg: WarehouseConfig, slot_s: float | None = None) -> np.ndarray:
    """E[ceil(X_k / slot_s) slot_s] [s] of every robot, fleet order (slot_s: the config's).

    The engine frees a robot only at a decision, so a task holds it for a whole number of
    slots (a task ending exactly on a boundary frees it there). Route model: exact over the
    long-run route distribution; exponential model: ceil(X / slot_s) is geometric, mean
    slot_s / (1 - exp(-slot_s / E[X])).
    """
    slot = cfg.slot_s if slot_s is None else float(slot_s)
    if cfg.service_model == "exponential":
        return slot / -np.expm1(-slot / service_means_s(cfg, "route"))
    lengths, probs = _route_distribution(cfg.layout, storage_fraction(cfg))
    x = lengths[None, :] / cfg.speeds_mps[:, None] + cfg.pick_place_s[:, None]
    return np.ceil((x - _BOUNDARY_S) / slot) * slot @ probs


def slotted_rho(cfg: WarehouseConfig, slot_s: float | None = None) -> float:
    """lambda / sum_k 1 / E[ceil(X_k / slot_s) slot_s]: the load with the slot."""
    lam = float(cfg.rate_per_s.sum())
    return lam / float((1.0 / slotted_service_means_s(cfg, slot_s)).sum())


def service_scvs(cfg: WarehouseConfig) -> np.ndarray:
    """Route-model C^2 of every robot's service time, fleet order."""
    p = storage_fraction(cfg)
    return np.array([service_scv(cfg.layout, p, v, pp)
                     for v, pp in zip(cfg.speeds_mps, cfg.pick_place_s)])


def fleet_scv(cfg: WarehouseConfig) -> float:
    """The fleet's C^2: the robots' C^2 weighted by their route-model rates mu_k.

    mu_k / mu is a robot's share of the tasks when all are busy. Every robot has the same
    C^2 when pick/place times are 0 (it is speed-invariant), and then this is that value.
    """
    mus = 1.0 / service_means_s(cfg, "route")
    return float(mus @ service_scvs(cfg) / mus.sum())


# Homogeneous M/M/K --------------------------------------------------------------------
def erlang_c_lq(lam: float, mu: float, k: int) -> float:
    """Mean waiting queue of M/M/K (Erlang C): Lq = C(K, a) rho / (1 - rho).

    a = lam / mu, rho = a / K, C(K, a) = B / (1 - rho (1 - B)) with the Erlang B recursion
    B(0) = 1, B(n) = a B(n-1) / (n + a B(n-1)). inf when rho >= 1.
    """
    if lam <= 0:
        return 0.0
    a = lam / mu
    rho = a / k
    if rho >= 1:
        return math.inf
    b = 1.0
    for n in range(1, k + 1):
        b = a * b / (n + a * b)
    c = b / (1 - rho * (1 - b))
    return c * rho / (1 - rho)


# Paper eqs 7-8 -----------------------------------------------------------------------
def _ordered(mus: ArrayLike, order: str) -> np.ndarray:
    if order not in ORDERS:
        raise ValueError(f"order {order!r}: expected one of {', '.join(ORDERS)}")
    m = np.sort(np.asarray(mus, dtype=float))
    return m[::-1] if order == "fastest_first" else m


def p0_eq8(lam: float, mus: ArrayLike, order: str = "fastest_first") -> float:
    """Paper eq 8, as written, with the rates sorted fastest first (or slowest first):

      p0 = [1 + sum_{k=1}^{K-1} lam^k / prod_{j=1}^k M_j + lam^K / ((1 - rho) prod_{k=1}^K M_k)]^-1

    with M_j = sum_{i=1}^j mu_i, mu = sum mu_k, rho = lam / mu. It is the probability of an
    empty system in the birth-death chain whose death rate with n tasks is M_min(n, K).
    0.0 (the limit) when rho >= 1.
    """
    m = _ordered(mus, order)
    k = m.size
    rho = lam / m.sum()
    if rho >= 1:
        return 0.0
    cum = np.cumsum(m)                      # M_1..M_K
    total, term = 1.0, 1.0
    for n in range(1, k):
        term *= lam / cum[n - 1]            # lam^n / prod_{j<=n} M_j
        total += term
    term *= lam / cum[k - 1]
    total += term / (1 - rho)
    return 1.0 / total


def queue_bound_eq7(lam: float, mus: ArrayLike, order: str = "fastest_first") -> float:
    """Paper eq 7, as written: E[Q] = p0 mu^K / prod_{k=1}^K M_k * rho^(K+1) / (1 - rho)^2.

    With the rates sorted fastest first (the default) this is the exact mean waiting queue
    of the birth-death chain with death rate M_n = sum of the n fastest rates: the busy
    robots are always the fastest ones. That is more than any real fleet can do, so for the
    exponential model the formula comes from it is a *lower* bound, below
    :func:`hetero_exact_lq`; the slowest-first ordering is an upper bound of it. The paper
    calls it an upper bound: it is above the real (route) system only because route times
    vary little (C^2 = 0.17 under the route model; eq 1 scales a queue by (C^2 + 1) / 2).
    inf when rho >= 1.
    """
    m = _ordered(mus, order)
    mu = m.sum()
    rho = lam / mu
    if rho >= 1:
        return math.inf
    if lam <= 0:
        return 0.0
    ratio = float(np.prod(mu / np.cumsum(m)))     # mu^K / prod M_k
    return p0_eq8(lam, m, order) * ratio * rho ** (m.size + 1) / (1 - rho) ** 2


# Exact heterogeneous M/M/K --------------------------------------------------------------
def hetero_exact_lq(lam: float, mus_by_type: Sequence[float], counts: Sequence[int],
                    slowest_first: bool = False) -> float:
    """Exact mean waiting queue of heterogeneous M/M/K, "oldest task to the fastest free robot".

    counts[t] robots of type t serve at rate mus_by_type[t] (exponential). A task that
    arrives to a free robot goes to one of the fastest type with a free robot (slowest
    with ``slowest_first``); otherwise it waits, FCFS. The state while some robot is free
    is the busy count per type, b in prod_t {0..counts[t]}. From "all busy, q waiting" every
    departure (total rate mu = sum_t counts[t] mu_t) frees a robot that takes the next task,
    so the all-busy states form a birth-death tail: P(all busy, q) = P(all busy, 0) rho^q.
    Censoring the chain to the states with q = 0 (dropping the arrival out of "all busy",
    which always returns there) gives a finite CTMC; with pi its stationary vector,
    Lq = pi_all rho / (1 - rho)^2 / (1 + pi_all rho / (1 - rho)). inf when rho >= 1.
    """
    rates = np.asarray(mus_by_type, dtype=float)
    counts = [int(c) for c in counts]
    if rates.size != len(counts):
        raise ValueError("mus_by_type and counts need the same length")
    mu = float(rates @ np.asarray(counts, dtype=float))
    rho = lam / mu
    if rho >= 1:
        return math.inf
    if lam <= 0:
        return 0.0
    pref = np.argsort(rates if slowest_first else -rates, kind="stable")
    states = list(itertools.product(*(range(c + 1) for c in counts)))
    index = {s: n for n, s in enumerate(states)}
    full = tuple(counts)
    gen = np.zeros((len(states), len(states)))
    for s, n in index.items():
        if s != full:
            t = next(t for t in pref if s[t] < counts[t])
            gen[n, index[s[:t] + (s[t] + 1,) + s[t + 1:]]] += lam
        for t in range(len(counts)):
            if s[t]:
                gen[n, index[s[:t] + (s[t] - 1,) + s[t + 1:]]] += s[t] * rates[t]
    np.fill_diagonal(gen, -gen.sum(axis=1))
    pi = _stationary(gen)
    p_all = pi[index[full]]
    z = 1 + p_all * rho / (1 - rho)
    return float(p_all * rho / (1 - rho) ** 2 / z)


def _stationary(gen: np.ndarray) -> np.ndarray:
    """pi with pi Q = 0, sum pi = 1, for an irreducible generator Q (Q^T with one balance
    equation replaced by the normalisation, solved directly)."""
    a = gen.T.copy()
    a[-1] = 1.0
    b = np.zeros(gen.shape[0])
    b[-1] = 1.0
    pi = np.clip(np.linalg.solve(a, b), 0.0, None)
    return pi / pi.sum()


# Eq 1 and the pooled bound ----------------------------------------------------------
def lee_longton_lq(lam: float, mus: ArrayLike, scv: float) -> float:
    """Eq 1 (Lee and Longton) with a rate-matched homogeneous M/M/K.

    Lq(M/G/K) ~ (C^2 + 1) / 2 * Lq(M/M/K), the M/M/K having K servers of rate mu / K
    (mu = sum mu_k: the same total rate, mean service time K / mu). Eq 1 is stated for the
    waiting time; Little's law (Lq = lam E[W]) carries it to the queue. inf when rho >= 1.
    """
    m = np.asarray(mus, dtype=float)
    return (scv + 1) / 2 * erlang_c_lq(lam, float(m.sum()) / m.size, m.size)


class PooledBound(NamedTuple):
    L: float
    """tasks in system of the pooled M/G/1 (lower bound on the fleet's L)"""
    lq_lower: float
    """implied lower bound on the fleet's waiting queue"""


def pooled_lower_bound(lam: float, mus: ArrayLike, scv: float) -> PooledBound:
    """Pooled single server of rate mu = sum mu_k: lower bounds on tasks in system and waiting.

    Pollaczek-Khinchine for that M/G/1 with the fleet's C^2:
      L_pooled = rho + rho^2 (1 + C^2) / (2 (1 - rho)),  rho = lam / mu.
    Waiting queue: Lq = L - (mean tasks in service); by Little's law on the robots the
    latter is lam times the mean service time of a served task, at most lam max_k E[X_k] =
    lam / min_k mu_k, and at most K. So Lq >= max(0, L_pooled - min(K, lam / min mu_k)).

    When it is a valid bound:
    * Exponential service (the engine's ``service_model: exponential``), C^2 = 1: proven,
      for any rates and any assignment policy, idling ones included. With n tasks present
      the fleet completes tasks at rate <= mu, the pooled server at exactly mu; coupling
      the two counting processes keeps the fleet's count >= the pooled count on every path.
    * General service: the same argument holds for the *workload* (remaining route metres
      over the total speed) when a task's work does not depend on its robot: the fleet drains
      work at rate <= sum of speeds. It carries over to the count when all tasks have equal
      work (C^2 = 0). With variable work a K-robot system can finish short tasks past a long
      one, and for highly variable service (heavy tails) L(M/G/K) < L_pooled does happen.
      Route times vary little (C^2 = 0.17, at most 2.24 x the mean) but a task's
      route also depends on where its robot stands: for the route model it is a
      well-founded approximation, not a theorem.
    For the paper's fleets the queue bound is 0 at every stable load: slow cobots can
    hold up to lam / mu_cobot ~ 16 rho tasks in service, more than L_pooled.
    (inf, inf) when rho >= 1.
    """
    m = np.asarray(mus, dtype=float)
    mu = float(m.sum())
    rho = lam / mu
    if rho >= 1:
        return PooledBound(math.inf, math.inf)
    big_l = rho + rho**2 * (1 + scv) / (2 * (1 - rho))
    in_service = min(float(m.size), lam / float(m.min()))
    return PooledBound(big_l, max(0.0, big_l - in_service))


# One warehouse ----------------------------------------------------------------------
def _finite(x: float) -> float | None:
    """x as a plain float, None where it is infinite or NaN (JSON has neither)."""
    x = float(x)
    return x if math.isfinite(x) else None


def _queue_block(lam: float, mus: np.ndarray, mus_by_type: list[float], counts: list[int],
                 scv: float) -> dict:
    mu = float(mus.sum())
    rho = lam / mu
    stable = rho < 1
    pooled = pooled_lower_bound(lam, mus, scv)
    pooled_exp = pooled_lower_bound(lam, mus, 1.0)

    def q(x):
        return _finite(x) if stable else None

    return {
        "mu_per_s": mu,
        "mu_per_min": mu * 60,
        "rho": rho,
        "stable": stable,
        "p0_eq8": q(p0_eq8(lam, mus)),
        "eq7_lq": q(queue_bound_eq7(lam, mus)),
        "eq7_lq_slowest_first": q(queue_bound_eq7(lam, mus, "slowest_first")),
        "ctmc_lq": q(hetero_exact_lq(lam, mus_by_type, counts)),
        "ctmc_lq_slowest_first": q(hetero_exact_lq(lam, mus_by_type, counts, True)),
        "mmk_rate_matched_lq": q(erlang_c_lq(lam, mu / mus.size, mus.size)),
        "eq1_lq": q(lee_longton_lq(lam, mus, scv)),
        "pooled_L": q(pooled.L),
        "pooled_lq_lower": q(pooled.lq_lower),
        "pooled_L_exponential": q(pooled_exp.L),
        "pooled_lq_lower_exponential": q(pooled_exp.lq_lower),
    }


def warehouse_analysis(cfg: WarehouseConfig) -> dict:
    """Everything :mod:`wms_tools.cli.analyze` shows for one warehouse, as plain JSON data.

    Rates per second unless a key says per_min. Queue values are mean numbers of waiting
    tasks, None where rho >= 1 (infinite). The top-level queue keys use the route model's
    mu_k; "eq6" and "eq6_exact" hold the same keys under eq 6's means. The eq 1 and pooled
    values use the route model's fleet C^2 under every model.
    """
    lay = cfg.layout
    li, lo = (float(x) for x in cfg.rate_per_s)
    lam = li + lo
    p = storage_fraction(cfg)
    scv = fleet_scv(cfg)
    kinds = [t for t in dict.fromkeys(cfg.fleet)]
    fleet = np.array(cfg.fleet)
    means = {m: service_means_s(cfg, m) for m in SERVICE_MEAN_MODELS}
    scvs = service_scvs(cfg)
    slotted = slotted_service_means_s(cfg)
    types: list[dict[str, Any]] = []
    for t in kinds:
        k = int(np.flatnonzero(fleet == t)[0])
        types.append({
            "type": t,
            "count": int(np.sum(fleet == t)),
            "speed_mps": float(cfg.speeds_mps[k]),
            "pick_place_s": float(cfg.pick_place_s[k]),
            "mean_service_s": {m: float(means[m][k]) for m in SERVICE_MEAN_MODELS},
            "mu_per_s": {m: float(1 / means[m][k]) for m in SERVICE_MEAN_MODELS},
            "slotted_mean_service_s": float(slotted[k]),
            "scv": float(scvs[k]),
        })
    counts = [d["count"] for d in types]
    blocks_of = {m: _queue_block(lam, 1 / means[m], [d["mu_per_s"][m] for d in types], counts,
                                 scv) for m in SERVICE_MEAN_MODELS}
    route_mean, route_var = route_moments_m(lay, p)
    out = {
        "warehouse": cfg.name,
        "warehouse_id": cfg.warehouse_id,
        "n_robots": cfg.n_robots,
        "lambda_I_per_min": cfg.rate_storage_per_min,
        "lambda_O_per_min": cfg.rate_retrieval_per_min,
        "lambda_per_s": lam,
        "lambda_per_min": lam * 60,
        "storage_fraction": p,
        "robot_types": types,
        "mu_k_per_s": [float(x) for x in 1 / means["route"]],
        "scv": scv,
        "route_scv": route_var / route_mean**2,
        "layout": {
            "eq3_station_to_block_m": mean_station_to_block_m(lay),
            "eq3_enumerated_m": eq3_enumerated_m(lay),
            "eq5_block_to_block_m": mean_block_to_block_eq5_m(lay),
            "exact_block_to_block_m": mean_block_to_block_m(lay),
            "eq6_route_m": mean_station_to_block_m(lay) + mean_block_to_block_eq5_m(lay),
            "eq6_exact_route_m": mean_station_to_block_m(lay) + mean_block_to_block_m(lay),
            "route_model_mean_m": route_mean,
            "route_model_sd_m": math.sqrt(route_var),
            "eq6_route_scv": eq6_route_scv(lay),
        },
        **blocks_of["route"],
        "slot_s": cfg.slot_s,
        "mu_slotted_per_min": float((60 / slotted).sum()),
        "rho_slotted": slotted_rho(cfg),
        "eq6": blocks_of["eq6"],
        "eq6_exact": blocks_of["eq6_exact"],
        "warnings": [],
    }
    rho = out["rho"]
    if rho >= 1:
        out["warnings"].append(
            f"unstable: rho = {rho:.2f} >= 1 (lambda={lam * 60:.3g}/min, "
            f"mu={out['mu_per_min']:.3g}/min, route model)")
    elif blocks_of["eq6"]["rho"] >= 1:
        out["warnings"].append(
            f"unstable under eq 6's means: rho = {blocks_of['eq6']['rho']:.2f} >= 1 "
            f"(lambda={lam * 60:.3g}/min, mu={blocks_of['eq6']['mu_per_min']:.3g}/min); "
            f"stable under the route model (rho = {rho:.2f})")
    return out
