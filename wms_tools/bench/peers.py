"""One warehouse as an M/G/K queue, simulated three ways: our engine, SimPy and Ciw.

Used by ``./wms bench --only peers``. The model, the same in all three:

* Poisson storage and retrieval arrivals (lambda_I, lambda_O of the config), items uniform
  over the P x Q blocks; robots start free at the stations' corner, queues empty.
* Non-idling FCFS "oldest task to the fastest free robot": an arriving task goes to the
  fastest free robot (ties in fleet order), else waits; a robot that finishes takes the
  oldest waiting task of either kind. This is what ``wms_scheduler.policies.fcfs_fastest``
  does at each of the engine's decisions.
* Service times, one of two models:
    "route":       the task's route from where its robot stands (``layout.route_m``:
                   storage robot -> stations -> item, retrieval robot -> item -> stations)
                   over the robot's speed, plus pick/place time. The route depends on the
                   robot's position, i.e. on the robot's previous task: M/G/K with
                   server- and state-dependent service.
    "exponential": exponential with the route model's long-run mean of each robot
                   (``BatchEngine.exp_mean_s``): heterogeneous M/M/K, whose exact mean
                   queue is ``theory.hetero_exact_lq`` (a CTMC), given as a reference.

How each library models it:

* Our engine (``sim_warehouse.engine.BatchEngine`` + ``fcfs_fastest``) is slotted: a
  decision every slot_s, tasks arrive within a slot and wait for the next decision, a
  robot whose task ends within a slot is free at the next decision. Each task so gets up
  to one slot of extra wait and its robot up to one slot of extra busy time (slot_s / 2
  each on average), which at 5 s slots is a visible bias against a continuous-time model
  (about +4% on the service time, i.e. rho 0.875 -> 0.91). The comparison runs it with a
  small slot (``PEER_SLOT_S`` = 0.5 s: +0.2% on the mean service time) so the three model
  the same system up to that discretisation. The replications run as one batch of N
  warehouses: that is how the engine is meant to be used (training steps thousands).
* SimPy: an exact continuous-time model with robot positions, written with SimPy
  processes (two Poisson arrival processes; one process per robot busy period).
* Ciw (3.2.7): a single node with K servers and two customer classes (storage,
  retrieval) sharing one FIFO queue (one priority class). Ciw supports what the model
  needs: ``server_priority_functions`` (docs: Guides/Services/server_priority) ranks free
  servers, here by speed (fastest first, ties by fleet order); a custom
  ``ciw.dists.Distribution`` sees ``ind.server`` when it samples a service time, because
  Ciw attaches the server before sampling (docs: Guides/System/behaviour/
  server_dependent_dist; Ciw PR #183), so the service time uses the server's speed. The
  robot's position is kept on the Ciw server object (``srv.pos``), updated at every
  service start, so the route is the exact position-dependent one, not an i.i.d. draw
  from the route mixture. Item locations are drawn when service starts: they are
  independent of everything else, so this has the same law as drawing them at arrival.

Measurement, identical for all three: R independent replications of the same horizon
T (from empty), the first ``warmup_s`` dropped. Per replication the mean waiting queue is
the exact time average Lq = (1 / (T - warmup)) * integral of Q(t) dt over [warmup, T],
where Q(t) counts tasks that have arrived and not yet started service; it is computed
from each task's (arrival, service start) interval clipped to the window (Little's law
on the sample path: the integral is the total time tasks spent waiting inside the
window), tasks still waiting at T included. For the engine Q(t) is its continuous-time
queue (tasks wait from their arrival time within a slot until the decision that
dispatches them); ``post_decision_queue`` (the runner's ``mean_queue``: the queue right
after each decision) is given beside it, and is smaller by about lambda * slot_s / 2.
The 95% CI is Student's t over the R replication means. Replications start empty, so
with a short horizon Lq includes the start-up transient; it is the same transient in all
three, so they estimate the same number, but it is below the steady-state value.
"""

from __future__ import annotations

import math
import random
import time
from collections import deque
from dataclasses import dataclass, replace

import numpy as np

from sim_warehouse import layout as travel
from sim_warehouse.config import WarehouseConfig
from sim_warehouse.engine import BatchEngine
from sim_warehouse.kinds import IDLE, RETRIEVAL, STORAGE
from sim_warehouse.stats import mean_ci
from sim_warehouse.theory import hetero_exact_lq
from sim_warehouse.view import action_mask
from wms_scheduler.policies import fcfs_fastest

MODELS = ("route", "exponential")
SIMULATORS = ("engine", "simpy", "ciw")
PEER_SLOT_S = 0.5
"""The engine's slot in the comparison [s]: slotting adds up to a slot of delay per task
(and up to a slot of busy time per service), so a small slot makes the slotted engine
model the continuous-time system of the peers; 0.5 s is 0.2% of the mean service time."""


@dataclass(frozen=True)
class PeerSetup:
    cfg: WarehouseConfig
    model: str                  # "route" | "exponential"
    replications: int
    horizon_s: float            # simulated time per replication
    warmup_s: float             # dropped from every replication
    seed: int = 0
    slot_s: float = PEER_SLOT_S  # the engine's slot

    @property
    def window_s(self) -> float:
        return self.horizon_s - self.warmup_s

    def params(self) -> dict:
        c = self.cfg
        return {
            "warehouse": c.name, "model": self.model, "replications": self.replications,
            "horizon_s": self.horizon_s, "warmup_s": self.warmup_s, "seed": self.seed,
            "engine_slot_s": self.slot_s, "fleet": list(c.fleet),
            "speeds_mps": [float(v) for v in c.speeds_mps],
            "rate_storage_per_min": c.rate_storage_per_min,
            "rate_retrieval_per_min": c.rate_retrieval_per_min,
            "expected_tasks": self.replications * self.horizon_s * float(c.rate_per_s.sum()),
        }


def setup_for_tasks(cfg: WarehouseConfig, model: str, tasks: int, replications: int,
                    warmup_fraction: float = 0.2, seed: int = 0,
                    slot_s: float = PEER_SLOT_S) -> PeerSetup:
    """A setup whose replications together expect `tasks` arrivals; the horizon is rounded
    up to a whole number of engine slots."""
    lam = float(cfg.rate_per_s.sum())
    horizon = math.ceil(tasks / replications / lam / slot_s) * slot_s
    warmup = round(horizon * warmup_fraction / slot_s) * slot_s
    return PeerSetup(cfg, model, replications, horizon, warmup, seed, slot_s)


# The model's pieces, shared by the peers ---------------------------------------------
class _Model:
    """Route table, speeds and preference order for scalar (per-event) simulators.

    Places are indexed 0 = the stations' corner, 1 + (row - 1) * Q + (col - 1) = a block;
    ``dist[a][b]`` is ``layout.distance_m`` between them, so a storage route from place
    ``p`` to item ``b`` is dist[p][0] + dist[0][b] and a retrieval route dist[p][b] +
    dist[b][0], exactly ``layout.route_m``.
    """

    def __init__(self, cfg: WarehouseConfig, model: str):
        if model not in MODELS:
            raise ValueError(f"model {model!r}: expected one of {', '.join(MODELS)}")
        lay = cfg.layout
        i, j = travel.blocks(lay)
        rows = np.concatenate([[0], i])
        cols = np.concatenate([[0], j])
        d = travel.distance_m(lay, rows[:, None], cols[:, None], rows[None, :], cols[None, :])
        self.dist = d.tolist()
        self.n_blocks = lay.P * lay.Q
        self.speed = [float(v) for v in cfg.speeds_mps]
        self.pick = [float(v) for v in cfg.pick_place_s]
        self.k = cfg.n_robots
        # fastest first, ties in fleet order: fcfs_fastest's ranking of free robots
        self.preference = sorted(range(self.k), key=lambda r: (-self.speed[r], r))
        self.rank = {r: n for n, r in enumerate(self.preference)}
        self.rates = [float(x) for x in cfg.rate_per_s]  # storage, retrieval per s
        self.exponential = model == "exponential"
        self.exp_mean = [float(x) for x in BatchEngine([cfg]).exp_mean_s[0]]

    def service(self, rnd: random.Random, robot: int, pos: int, kind: int) -> tuple[float, int]:
        """(service time, where the robot ends) of a task of `kind` for `robot` at `pos`."""
        item = 1 + int(rnd.random() * self.n_blocks)
        if kind == STORAGE:
            length = self.dist[pos][0] + self.dist[0][item]
            end = item
        else:
            length = self.dist[pos][item] + self.dist[item][0]
            end = 0
        if self.exponential:
            return rnd.expovariate(1.0 / self.exp_mean[robot]), end
        return length / self.speed[robot] + self.pick[robot], end


class _Window:
    """Integral of the waiting count over [lo, hi] from (arrival, start) intervals."""

    def __init__(self, lo: float, hi: float):
        self.lo, self.hi = lo, hi
        self.integral = 0.0
        self.wait_sum = 0.0
        self.waits = 0       # tasks that arrived in the window and started before hi
        self.arrived = 0     # tasks that arrived in the window
        self.tasks = 0       # tasks that arrived in [0, hi]

    def add(self, arrival: float, start: float) -> None:
        a = arrival if arrival > self.lo else self.lo
        s = start if start < self.hi else self.hi
        if s > a:
            self.integral += s - a
        if self.lo <= arrival and start < self.hi:
            self.wait_sum += start - arrival
            self.waits += 1

    def result(self) -> dict:
        span = self.hi - self.lo
        lam = self.arrived / span
        w = self.wait_sum / max(self.waits, 1)
        return {"lq": self.integral / span, "mean_wait_s": w, "little_lq": lam * w,
                "tasks": self.tasks}


# SimPy --------------------------------------------------------------------------------
def simpy_replication(setup: PeerSetup, rep: int) -> dict:
    import simpy

    m = _Model(setup.cfg, setup.model)
    rnd = random.Random(setup.seed * 1_000_003 + rep)
    env = simpy.Environment()
    win = _Window(setup.warmup_s, setup.horizon_s)
    free = [True] * m.k
    pos = [0] * m.k
    queue: deque = deque()   # (arrival time, kind), oldest first

    def busy_period(robot, task):
        while task is not None:
            arrival, kind = task
            win.add(arrival, env.now)
            service, pos[robot] = m.service(rnd, robot, pos[robot], kind)
            yield env.timeout(service)
            task = queue.popleft() if queue else None
        free[robot] = True

    def arrivals(kind, rate):
        while True:
            yield env.timeout(rnd.expovariate(rate))
            now = env.now
            win.tasks += 1
            if now >= win.lo:
                win.arrived += 1
            for robot in m.preference:
                if free[robot]:
                    free[robot] = False
                    env.process(busy_period(robot, (now, kind)))
                    break
            else:
                queue.append((now, kind))

    for kind, rate in zip((STORAGE, RETRIEVAL), m.rates):
        if rate > 0:
            env.process(arrivals(kind, rate))
    env.run(until=setup.horizon_s)
    for arrival, _ in queue:           # still waiting at T
        win.add(arrival, setup.horizon_s)
    return win.result()


# Ciw ----------------------------------------------------------------------------------
def _ciw_network(setup: PeerSetup):
    import ciw

    m = _Model(setup.cfg, setup.model)

    class RouteService(ciw.dists.Distribution):
        """Service time of a task of one kind on the server Ciw attached to it.

        The server's position lives on the server object (Ciw deep-copies distributions
        per customer class, so it cannot live here); ciw.seed seeds `random`.
        """

        def __init__(self, kind: int):
            self.kind = kind

        def sample(self, t=None, ind=None):
            srv = ind.server
            robot = srv.id_number - 1
            service, srv.pos = m.service(random, robot, getattr(srv, "pos", 0), self.kind)
            return service

    def fastest_free(srv, ind):
        return m.rank[srv.id_number - 1]

    classes = {"storage": (STORAGE, m.rates[0]), "retrieval": (RETRIEVAL, m.rates[1])}
    arrivals = {name: [ciw.dists.Exponential(rate) if rate > 0 else ciw.dists.NoArrivals()]
                for name, (_, rate) in classes.items()}
    services = {name: [RouteService(kind)] for name, (kind, _) in classes.items()}
    return ciw.create_network(arrival_distributions=arrivals,
                              service_distributions=services,
                              number_of_servers=[m.k],
                              server_priority_functions=[fastest_free])


def ciw_replication(setup: PeerSetup, rep: int, network=None) -> dict:
    import ciw

    network = network or _ciw_network(setup)
    ciw.seed(setup.seed * 1_000_003 + rep)
    sim = ciw.Simulation(network)
    horizon = setup.horizon_s
    sim.simulate_until_max_time(horizon)
    win = _Window(setup.warmup_s, horizon)
    intervals = [(r.arrival_date, r.service_start_date) for r in sim.get_all_records()
                 if r.record_type == "service"]
    for ind in sim.nodes[1].all_individuals:    # in service or waiting at T
        start = ind.service_start_date if ind.server else horizon
        intervals.append((ind.arrival_date, start))
    for arrival, start in intervals:
        if arrival < horizon:
            win.add(arrival, start)
            win.tasks += 1
            win.arrived += arrival >= win.lo
    return win.result()


# Our engine ---------------------------------------------------------------------------
def engine_replications(setup: PeerSetup, n: int | None = None) -> list[dict]:
    """All replications as one batch of N = replications warehouses (or `n` of them)."""
    n = n or setup.replications
    cfg = setup.cfg.replace(slot_s=setup.slot_s, service_model=setup.model)
    engine = BatchEngine([cfg] * n, seed=setup.seed)
    lo, hi = setup.warmup_s, setup.horizon_s
    slots = round(hi / setup.slot_s)
    integral = np.zeros(n)
    post_q = np.zeros(n)
    wait_sum = np.zeros(n)
    waits = np.zeros(n)
    arrived = np.zeros(n)
    tasks = np.zeros(n)
    view = engine.view()
    for _ in range(slots):
        now = view.now_s
        step = engine.step(fcfs_fastest(view, action_mask(view)))
        d = step.dispatch
        go = d.kind != IDLE
        a = d.arrival_s
        integral += np.where(go, np.clip(min(now, hi) - np.maximum(a, lo), 0.0, None), 0.0).sum(1)
        in_win = go & (a >= lo)
        wait_sum += np.where(in_win, now - a, 0.0).sum(1)
        waits += in_win.sum(1)
        if now >= lo:
            post_q += step.queue_after.sum(1)
        ev = step.events
        tasks += np.bincount(ev.arrival_env, minlength=n)
        arrived += np.bincount(ev.arrival_env, weights=ev.arrival_s >= lo, minlength=n)
        view = engine.view()
    # tasks still waiting at T
    depth = int(engine.queues.length.max())
    if depth:
        heads = engine.queues.peek(depth)
        integral += np.where(heads.valid, hi - np.maximum(heads.arrival_s, lo), 0.0).sum((1, 2))
    span = hi - lo
    w = wait_sum / np.maximum(waits, 1)
    post_slots = slots - math.ceil(lo / setup.slot_s)
    return [{"lq": float(integral[e] / span), "mean_wait_s": float(w[e]),
             "little_lq": float(arrived[e] / span * w[e]), "tasks": int(tasks[e]),
             "post_decision_queue": float(post_q[e] / post_slots)} for e in range(n)]


def engine_n1_slots_per_s(setup: PeerSetup, slots: int) -> float:
    """The engine's speed at N = 1 on this setup's warehouse and slot (for a serial
    estimate: one warehouse after another, as the peers run)."""
    cfg = setup.cfg.replace(slot_s=setup.slot_s, service_model=setup.model)
    engine = BatchEngine([cfg], seed=setup.seed)
    view = engine.view()
    start = time.perf_counter()
    for _ in range(slots):
        engine.step(fcfs_fastest(view, action_mask(view)))
        view = engine.view()
    return slots / (time.perf_counter() - start)


# Statistics ---------------------------------------------------------------------------
def summarize(reps: list[dict], wall_s: float) -> dict:
    lq, half = mean_ci([r["lq"] for r in reps])
    out = {
        "wall_s": wall_s,
        "tasks": int(sum(r["tasks"] for r in reps)),
        "tasks_per_s": sum(r["tasks"] for r in reps) / wall_s,
        "lq": lq,
        "lq_ci95": [lq - half, lq + half],
        "lq_ci95_half": half,
        "mean_wait_s": float(np.mean([r["mean_wait_s"] for r in reps])),
        "little_lq": float(np.mean([r["little_lq"] for r in reps])),
    }
    if "post_decision_queue" in reps[0]:
        out["post_decision_queue"] = float(np.mean([r["post_decision_queue"] for r in reps]))
    return out


def agree(a: dict, b: dict) -> bool:
    """The two 95% CIs overlap: |mean_a - mean_b| <= half_a + half_b."""
    return abs(a["lq"] - b["lq"]) <= a["lq_ci95_half"] + b["lq_ci95_half"]


def compare(setup: PeerSetup, n1_slots: int = 0) -> dict:
    """Run the three simulators on `setup`; timings, queues, CIs and pairwise agreement."""
    results = {}
    start = time.perf_counter()
    reps = engine_replications(setup)
    results["engine"] = summarize(reps, time.perf_counter() - start)
    slots = round(setup.horizon_s / setup.slot_s)
    results["engine"]["batch_n"] = setup.replications
    results["engine"]["env_slots_per_s"] = slots * setup.replications / results["engine"]["wall_s"]

    start = time.perf_counter()
    reps = [simpy_replication(setup, r) for r in range(setup.replications)]
    results["simpy"] = summarize(reps, time.perf_counter() - start)

    start = time.perf_counter()
    network = _ciw_network(setup)
    reps = [ciw_replication(setup, r, network) for r in range(setup.replications)]
    results["ciw"] = summarize(reps, time.perf_counter() - start)

    ours = results["engine"]["wall_s"]
    for name in ("simpy", "ciw"):
        results[name]["time_ratio_vs_engine"] = results[name]["wall_s"] / ours
    if n1_slots:
        rate = engine_n1_slots_per_s(setup, n1_slots)
        results["engine"]["n1_slots_per_s"] = rate
        results["engine"]["serial_estimate_s"] = slots * setup.replications / rate
    pairs = {f"{a}~{b}": agree(results[a], results[b])
             for a, b in (("engine", "simpy"), ("engine", "ciw"), ("simpy", "ciw"))}
    out = {"params": setup.params(), "simulators": results, "agree": pairs,
           "all_agree": all(pairs.values())}
    if setup.model == "exponential":
        cfg = setup.cfg
        kinds = list(dict.fromkeys(cfg.fleet))
        m = _Model(cfg, "exponential")
        mus = [1.0 / m.exp_mean[cfg.fleet.index(t)] for t in kinds]
        counts = [cfg.fleet.count(t) for t in kinds]
        out["ctmc_steady_state_lq"] = hetero_exact_lq(float(cfg.rate_per_s.sum()), mus, counts)
    return out


def with_model(setup: PeerSetup, model: str) -> PeerSetup:
    return replace(setup, model=model)
