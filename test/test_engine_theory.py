"""The batched engine against queueing theory, in the style of Ciw's tests.

Every test states its formula, runs N independent warehouses of one engine from a fixed
seed, cuts a warm-up, and compares with a tolerance built from the run's own standard
error (batch means: one mean per independent warehouse, SE = sd / sqrt(N)) plus any bias
the slotted model is known to have. Every comparison has a negative control: the same
statistic against a wrong value (a rate 20% off, the wrong assignment order, eq 6's route)
must fall outside the same tolerance, so no bound here is too wide to fail.

Slotting. The engine decides once per slot of delta seconds: a task waits for the next
decision after it arrives, and holds its robot for ceil(X / delta) slots. Against the
continuous M/M/K this biases the time-average waiting queue Lq upwards by, to first order,
  lam delta / 2                      (every task waits delta / 2 on average for a decision)
  + dLq/dE[X] * delta / 2            (E[ceil(X/delta) delta] = delta / (1 - exp(-delta/E[X])))
which vanishes linearly as delta -> 0. The slotted system itself is exactly a discrete-time
Markov chain (below, `_slotted_chain`): it gives the exact expected Lq of the very run we
make (slotting and the warm-up transient from an empty start included). Tests compare the
simulation (a) with the closed form, tolerance Z SE + |bias| with the bias from that chain,
and (b) with the chain itself, tolerance Z SE alone.
"""

from __future__ import annotations

import itertools
import math

import numpy as np
import pytest
import scipy.sparse as sp
import scipy.sparse.linalg as spla

from sim_warehouse import theory as T
from sim_warehouse.config import RobotType, WarehouseConfig, load_preset
from sim_warehouse.engine import BatchEngine
from sim_warehouse.kinds import IDLE
from sim_warehouse.layout import RETRIEVAL, STORAGE, mean_route_by_start_m
from sim_warehouse.view import action_mask
from wms_scheduler.policies import fcfs_fastest

Z = 4.0  # two-sided; P(|N(0,1)| > 4) = 6e-5, so a seeded pass is not luck of the draw


# The exact slotted model ------------------------------------------------------------------
def _slotted_chain(lam: float, means_s: list[float], counts: list[int], delta: float,
                   q_max: int, slowest_first: bool = False):
    """The engine's slotted queue with exponential service, as a DTMC over decision epochs.

    State before a decision: (b_1..b_T busy robots per type, x tasks waiting). The decision
    gives min(x, free) of the waiting tasks to free robots, fastest type first (what
    fcfs_fastest does; slowest first with the flag). During the slot each busy robot of type
    t finishes with p_t = 1 - exp(-delta / E[X_t]) independently (ceil(X / delta) is
    geometric: memoryless in slots), then Poisson(lam delta) arrivals join:
        b' = b_after - Bin(b_after, p),   x' = x_after + Pois(lam delta)   (x' cut at q_max).
    Returns the transition matrix P (sparse, rows sum to 1) and x_after of every state.
    The time-average number waiting over a slot is x_after + lam delta / 2: arrivals of
    the slot wait, on average, half a slot for the next decision.
    """
    a = lam * delta
    n_arr = 1
    while math.fsum(math.exp(-a) * a**j / math.factorial(j) for j in range(n_arr)) < 1 - 1e-15:
        n_arr += 1
    pois = np.array([math.exp(-a) * a**j / math.factorial(j) for j in range(n_arr)])
    p_done = [1 - math.exp(-delta / m) for m in means_s]
    order = sorted(range(len(means_s)), key=lambda t: means_s[t], reverse=slowest_first)
    busy_states = list(itertools.product(*(range(c + 1) for c in counts)))
    index = {b: n for n, b in enumerate(busy_states)}
    nq = q_max + 1
    # the decision, state by state: (busy after it, tasks left waiting)
    decided = []
    for b in busy_states:
        for x in range(nq):
            left, after = x, list(b)
            for t in order:
                take = min(left, counts[t] - after[t])
                after[t] += take
                left -= take
            decided.append((tuple(after), left))
    # the slot's completions and arrivals depend on the state only through the decision
    distinct = list(dict.fromkeys(decided))
    rows, cols, vals = [], [], []
    for r, (after, left) in enumerate(distinct):
        for d in itertools.product(*(range(n + 1) for n in after)):
            prob = math.prod(math.comb(n, k) * p_done[t] ** k * (1 - p_done[t]) ** (n - k)
                             for t, (n, k) in enumerate(zip(after, d)))
            base = index[tuple(n - k for n, k in zip(after, d))] * nq
            rows.extend([r] * n_arr)
            cols.extend(base + np.minimum(left + np.arange(n_arr), q_max))
            vals.extend(prob * pois)
    size = len(decided)
    by_decision = sp.csr_matrix((vals, (rows, cols)), shape=(len(distinct), size))
    row_of = {dec: r for r, dec in enumerate(distinct)}
    x_after = np.array([left for _, left in decided], dtype=float)
    return by_decision[[row_of[dec] for dec in decided]], x_after


def _stationary(p: sp.csr_matrix) -> np.ndarray:
    """pi P = pi, sum pi = 1: (P^T - I) with its last row replaced by ones, solved."""
    size = p.shape[0]
    a = (p.T - sp.identity(size)).tolil()
    a[size - 1, :] = np.ones(size)
    b = np.zeros(size)
    b[-1] = 1.0
    return spla.spsolve(a.tocsc(), b)


def _window_mean(p: sp.csr_matrix, x_after: np.ndarray, warmup: int, slots: int) -> float:
    """E[x_after] averaged over decisions warmup..slots-1, starting empty (state 0)."""
    v = np.zeros(p.shape[0])
    v[0] = 1.0
    pt = p.T.tocsr()
    total = 0.0
    for t in range(slots):
        if t >= warmup:
            total += x_after @ v
        v = pt @ v
    return total / (slots - warmup)


def _chain_lq(lam, means_s, counts, delta, q_max, warmup, slots, slowest_first=False):
    """(stationary Lq, expected Lq of a run's window) of the slotted chain."""
    p, x_after = _slotted_chain(lam, means_s, counts, delta, q_max, slowest_first)
    pi = _stationary(p)
    assert pi.reshape(-1, q_max + 1)[:, -1].sum() < 1e-9   # the cut at q_max loses nothing
    align = lam * delta / 2
    return pi @ x_after + align, _window_mean(p, x_after, warmup, slots) + align


# The simulation ---------------------------------------------------------------------------
def _config(fleet: tuple[str, ...], max_speed_mps: float, lam_per_s: float) -> WarehouseConfig:
    """Paper layout, exponential service with the route model's mean, slot 1 s, 50/50 kinds."""
    return WarehouseConfig(fleet=fleet, max_speed_mps=max_speed_mps, slot_s=1.0,
                           service_model="exponential", rate_storage_per_min=lam_per_s * 30,
                           rate_retrieval_per_min=lam_per_s * 30)


def _simulate_lq(cfg: WarehouseConfig, n: int, slots: int, warmup: int, seed: int):
    """Per warehouse: (Lq by Little, Lq by the waiting count) over decisions warmup..slots-1.

    Little: Lq = lam E[W] = (sum of the waits, arrival to dispatch, of the tasks dispatched in
    the window) / window length. Waiting count: its exact time integral, queue_after held for
    a slot plus each arrival's time until the next decision. The two differ only by edge
    terms (tasks waiting at either end of the window).
    """
    eng = BatchEngine([cfg] * n, seed=seed)
    slot = eng.slot_s
    waits = np.zeros(n)
    area = np.zeros(n)
    view = eng.view()
    for t in range(slots):
        step = eng.step(fcfs_fastest(view, action_mask(view)))
        if t >= warmup:
            go = step.dispatch.kind != IDLE
            waits += np.where(go, view.now_s - step.dispatch.arrival_s, 0.0).sum(1)
            ev = step.events
            area += step.queue_after.sum(1) * slot + np.bincount(
                ev.arrival_env, weights=(t + 1) * slot - ev.arrival_s, minlength=n)
        view = eng.view()
    span = (slots - warmup) * slot
    return waits / span, area / span


def _mean_se(x: np.ndarray) -> tuple[float, float]:
    return float(x.mean()), float(x.std(ddof=1) / math.sqrt(x.size))


# The reference itself: the slotted chain tends to the closed forms ------------------------
@pytest.mark.parametrize("k,rho", [(4, 0.5), (10, 0.85)])
def test_slotted_chain_tends_to_erlang_c_linearly_in_the_slot(k, rho):
    # Lq_slotted(delta) = Erlang C + c delta + o(delta); c from the first-order formula in the
    # module docstring. An independent check of the chain the simulation tests rely on.
    m = 60.0
    lam = rho * k / m
    erlang = T.erlang_c_lq(lam, 1 / m, k)
    for delta in (1.0, 0.1):
        lq, _ = _chain_lq(lam, [m], [k], delta, 150, 0, 1)
        m_eff = delta / (1 - math.exp(-delta / m))
        first_order = T.erlang_c_lq(lam, 1 / m_eff, k) + lam * delta / 2 - erlang
        assert lq - erlang == pytest.approx(first_order, rel=0.1)    # hence linear in delta
    # a wrong rate is far outside: the chain does distinguish
    assert abs(_chain_lq(lam * 0.8, [m], [k], 0.05, 150, 0, 1)[0] - erlang) > 0.3 * erlang


@pytest.mark.parametrize("slowest_first", [False, True])
def test_slotted_chain_tends_to_the_hetero_ctmc(slowest_first):
    means, counts = [50.0, 100.0], [3, 3]
    lam = 0.7 * (3 / 50 + 3 / 100)
    ctmc = T.hetero_exact_lq(lam, [1 / m for m in means], counts, slowest_first)
    lq_1, _ = _chain_lq(lam, means, counts, 1.0, 100, 0, 1, slowest_first)
    lq_01, _ = _chain_lq(lam, means, counts, 0.1, 100, 0, 1, slowest_first)
    assert lq_01 - ctmc == pytest.approx((lq_1 - ctmc) / 10, rel=0.1)
    assert abs(lq_01 - ctmc) < 0.015 * ctmc


# Homogeneous M/M/K vs Erlang C ------------------------------------------------------------
# One type, exponential service of the route model's mean on the paper layout: at 2.355 m/s,
# E[X] = 141.325 m / 2.355 m/s = 60.0 s, 60 slots of 1 s. Warm-up: the chain's transient from
# empty (relaxation ~ E[X] / (K (1 - sqrt(rho))^2): ~100 slots at rho 0.5 with K = 4, ~1000 at
# rho 0.85 with K = 10) still costs 3% of Lq in the window at 0.85; the window's exact
# expectation includes it, the stationary value does not.
MMK_CASES = [
    # K, rho, warehouses, slots, warm-up, the smallest rate error (b) must see
    pytest.param(4, 0.5, 300, 1200, 250, 0.2, id="rho0.5"),
    pytest.param(10, 0.85, 400, 2400, 1000, 0.05, id="rho0.85"),
]


@pytest.mark.parametrize("k,rho,n,slots,warmup,resolution", MMK_CASES)
@pytest.mark.slow
def test_mmk_waiting_queue_matches_erlang_c(k, rho, n, slots, warmup, resolution):
    # Erlang C: a = lam E[X], rho = a / K, B(0) = 1, B(j) = a B(j-1) / (j + a B(j-1)),
    # C = B(K) / (1 - rho (1 - B(K))), Lq = C rho / (1 - rho).
    cfg0 = _config(("AGV",) * k, 2.355, 0.0)
    m = float(T.service_means_s(cfg0)[0])
    assert m == pytest.approx(60.0, abs=0.05)
    lam = rho * k / m
    cfg = cfg0.replace(rate_storage_per_min=lam * 30, rate_retrieval_per_min=lam * 30)
    assert float(BatchEngine([cfg]).exp_mean_s[0, 0]) == pytest.approx(m)

    erlang = T.erlang_c_lq(lam, 1 / m, k)
    stationary, window = _chain_lq(lam, [m], [k], cfg.slot_s, 150, warmup, slots)
    bias = window - erlang                        # slotting (+) and warm-up (-), exact
    little, area = _simulate_lq(cfg, n, slots, warmup, seed=11)
    sim, se = _mean_se(little)
    sim_area, se_area = _mean_se(area)

    # the measurement: Little's law and the waiting count agree up to edge terms
    assert sim == pytest.approx(sim_area, abs=se)
    # (a) the closed form, within Z SE plus the slotting and warm-up bias
    tol = Z * se + abs(bias)
    assert abs(sim - erlang) <= tol, (sim, se, erlang, bias)
    # (b) the exact slotted expectation of this run, within Z SE alone
    assert abs(sim - window) <= Z * se, (sim, se, window)
    assert abs(sim_area - window) <= Z * se_area
    print(f"M/M/{k} rho={rho}: Erlang C {erlang:.4f}, slotted chain {stationary:.4f} "
          f"(window {window:.4f}), simulated {sim:.4f} +- {se:.4f}")
    # negative control: the same comparison with an arrival rate 20% low fails
    wrong = T.erlang_c_lq(0.8 * lam, 1 / m, k)
    assert abs(sim - wrong) > tol
    # and how fine the run sees: a rate `resolution` low is outside (b)'s tolerance too
    _, near_window = _chain_lq((1 - resolution) * lam, [m], [k], cfg.slot_s, 150, warmup, slots)
    assert abs(sim - near_window) > Z * se


# Heterogeneous fleet vs the exact CTMC ----------------------------------------------------
@pytest.mark.slow
def test_hetero_waiting_queue_matches_the_exact_ctmc_under_fcfs_fastest():
    # 2 AGVs (speed factor 1) and 4 slow cobots (speed factor 0.25 here) at 3.533 m/s:
    # E[X] = 141.325 m / v = 40.0 s and 160.0 s, fleet listed fastest first, rho = 0.6.
    # hetero_exact_lq: the CTMC over busy robots per type, a task to the fastest free type,
    # the all-busy states a birth-death tail: Lq = 0.283; slowest first 0.447. The 4:1 speed
    # ratio keeps the two orderings apart by ~10 SE (5 in the worst of 10 seeds tried: the
    # per-warehouse means have a heavy tail), so the test sees the assignment order.
    # Relaxation ~ 1 / (mu (1 - sqrt rho)^2) ~ 260 slots: warm-up 400.
    n, slots, warmup = 600, 1500, 400
    fleet = ("AGV",) * 2 + ("cobot",) * 4
    cfg0 = _config(fleet, 3.533, 0.0)
    cfg0 = cfg0.replace(robot_types={**cfg0.robot_types, "cobot": RobotType("cobot", 0.25)})
    service = T.service_means_s(cfg0)
    means, counts = [float(service[0]), float(service[-1])], [2, 4]
    assert means == pytest.approx([40.0, 160.0], abs=0.01)
    mus = [1 / x for x in means]
    lam = 0.6 * (counts[0] * mus[0] + counts[1] * mus[1])
    cfg = cfg0.replace(rate_storage_per_min=lam * 30, rate_retrieval_per_min=lam * 30)

    ctmc = T.hetero_exact_lq(lam, mus, counts)
    _, window = _chain_lq(lam, means, counts, cfg.slot_s, 100, warmup, slots)
    bias = window - ctmc
    little, area = _simulate_lq(cfg, n, slots, warmup, seed=12)
    sim, se = _mean_se(little)

    assert sim == pytest.approx(_mean_se(area)[0], abs=se)
    tol = Z * se + abs(bias)
    assert abs(sim - ctmc) <= tol, (sim, se, ctmc, bias)
    assert abs(sim - window) <= Z * se, (sim, se, window)
    print(f"hetero 2x40 s + 4x160 s rho=0.6: CTMC {ctmc:.4f}, slotted window {window:.4f}, "
          f"simulated {sim:.4f} +- {se:.4f}")
    # negative controls: a rate 20% low, and the wrong assignment order (slowest first)
    wrong = T.hetero_exact_lq(0.8 * lam, mus, counts)
    assert abs(sim - wrong) > tol
    _, slow_window = _chain_lq(lam, means, counts, cfg.slot_s, 100, warmup, slots, True)
    assert abs(sim - slow_window) > Z * se


# Service times and routes of the route model ----------------------------------------------
@pytest.fixture(scope="module")
def route_runs():
    """Each warehouse of a preset, 60 independent copies, one hour (720 slots of 5 s) under
    fcfs_fastest. Per completed task: copy, warehouse, robot type, kind, start, service."""
    out = {}
    for preset in ("paper", "paper_heavy"):
        cfgs = load_preset(preset)
        copies = 60
        eng = BatchEngine(cfgs * copies, seed=21)
        n, k = eng.n, eng.k
        start_block = np.zeros((n, k), bool)       # where each robot's current task began
        tasks_before = np.zeros((n, k), np.int64)  # tasks each robot had started before it
        started = np.zeros((n, k), np.int64)
        rows = []
        view = eng.view()
        for _ in range(720):
            actions = fcfs_fastest(view, action_mask(view))
            step = eng.step(actions)
            go = step.dispatch.kind != IDLE
            start_block = np.where(go, view.robots.row > 0, start_block)
            tasks_before = np.where(go, started, tasks_before)
            started += go
            ev = step.events
            e, r = ev.done_env, ev.done_robot
            rows.append(np.stack([e % len(cfgs), eng.type_index[e, r], ev.done_kind,
                                  start_block[e, r], tasks_before[e, r], e // len(cfgs),
                                  ev.done_service_s, eng.speed[e, r]], axis=1))
            view = eng.view()
        out[preset] = (cfgs, copies, np.concatenate(rows))
    return out


@pytest.mark.parametrize("preset", ["paper", "paper_heavy"])
def test_service_mean_per_robot_type_matches_the_route_model(route_runs, preset):
    # E[X_k] = mean_route_m(p) / v_k with p = lambda_I / lambda = 1/2 (141.3 m): a robot's
    # next task is storage w.p. p whatever it did before (fcfs_fastest ignores kind and
    # position), so it starts at a block (left there by a storage task) w.p. p. Warm-up cut:
    # each robot's first task, which starts at the stations for sure.
    cfgs, copies, d = route_runs[preset]
    wh, typ, service, copy = d[:, 0], d[:, 1], d[:, 6], d[:, 5]
    later = d[:, 4] > 0
    checked = 0
    for w, cfg in enumerate(cfgs):
        want = T.service_means_s(cfg, "route")
        eq6 = T.service_means_s(cfg, "eq6")
        for t in np.unique(cfg.type_index):
            robot = int(np.flatnonzero(cfg.type_index == t)[0])
            sel = (wh == w) & (typ == t) & later
            per_copy = np.array([service[sel & (copy == c)].mean()
                                 for c in range(copies) if np.any(sel & (copy == c))])
            if sel.sum() < 500 or per_copy.size < 30:
                continue   # cobots of a lightly loaded warehouse rarely work under fcfs_fastest
            mean, se = _mean_se(per_copy)
            assert abs(mean - want[robot]) <= Z * se, (cfg.name, t, mean, se, want[robot])
            # negative controls: eq 6's mean (16% longer) and the route mean 20% off fail
            assert abs(mean - eq6[robot]) > Z * se
            assert abs(mean - 0.8 * want[robot]) > Z * se
            checked += 1
    assert checked >= (6 if preset == "paper" else 9)   # AGVs and AMRs everywhere at least


def test_mean_route_by_start_and_kind_matches_layout(route_runs):
    # mean_route_by_start_m: (station, S) E[d2] = 85.6 m, (station, R) 2 E[d2] = 171.2 m,
    # (block, S) 2 E[d2], (block, R) E[d4] + E[d2] = 137.3 m, items uniform, the start block
    # uniform and independent of the item (a storage task left the robot there). The route
    # is service * speed (the presets have no pick/place time).
    assert all(np.all(cfg.pick_place_s == 0) for cfg in load_preset("paper"))
    want = mean_route_by_start_m(load_preset("paper")[0].layout)
    for preset in ("paper", "paper_heavy"):
        cfgs, copies, d = route_runs[preset]
        kind, block, copy = d[:, 2], d[:, 3] > 0, d[:, 5]
        route = d[:, 6] * d[:, 7]
        for (start, k), expected in want.items():
            sel = (kind == k) & (block == (start == "block"))
            assert sel.sum() > 2000
            per_copy = np.array([route[sel & (copy == c)].mean() for c in range(copies)])
            mean, se = _mean_se(per_copy)
            assert abs(mean - expected) <= Z * se, (preset, start, k, mean, se, expected)
            # negative control: the other start's mean of the same kind is far outside
            other = want["station" if start == "block" else "block", k]
            assert abs(mean - other) > Z * se
    assert {k for _, k in want} == {STORAGE, RETRIEVAL}
