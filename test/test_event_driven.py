"""The slotted engine tends to an event-driven WMS as the slot shrinks.

A real WMS decides when a task arrives or a robot becomes free; the engine decides once per
slot, so a task waits for the next decision after it arrives and holds its robot for a
whole number of slots. Here an independent event-driven simulation of the same model (a
heap of arrival and completion events; the same layout, route model and per-robot speeds,
robots starting at the stations' corner and standing where their last task ended; the
greedy rule of ``fcfs_fastest``: a robot that becomes free takes the oldest waiting task,
an arriving task goes to the fastest free robot) is compared, over independent
replications from empty, with the engine at a short slot (they agree within the
confidence interval) and at the paper's 5 s slot (they do not, at high load).
"""

from __future__ import annotations

import heapq
import math
from collections import deque

import numpy as np
import pytest

from sim_warehouse.config import WarehouseConfig, load_preset
from sim_warehouse.kinds import RETRIEVAL, STORAGE
from sim_warehouse.layout import route_m
from sim_warehouse.stats import mean_ci
from wms_scheduler.policies import fcfs_fastest
from wms_scheduler.runner import run_policy

HEAVY_W2 = load_preset("paper_heavy")[1]   # rho 0.883 without the slot
HORIZON_S = 1800.0        # half an hour from empty: transient and all, the same in both
SHORT_SLOT_S = 0.25       # 0.4% of the fastest robot's mean service; rho 0.884 with it
REPLICATIONS = 300        # per replication sd ~1.2 x the mean: the 5 s gap is ~2.6 half-widths
SHORT_REPLICATIONS = 120  # the short slot costs 7200 engine steps

_ARRIVAL, _DONE = 0, 1   # event types; at equal times (never, in continuous time) arrivals first


def event_driven_run(cfg: WarehouseConfig, horizon_s: float,
                     rng: np.random.Generator) -> tuple[float, float]:
    """One replication from empty over [0, horizon_s]: (time-average tasks waiting, mean
    wait from arrival to dispatch of the tasks dispatched)."""
    lay = cfg.layout
    speeds, pick_place = cfg.speeds_mps, cfg.pick_place_s
    by_speed = sorted(range(cfg.n_robots), key=lambda r: (-speeds[r], r))  # ties: fleet order
    pos = [(0, 0)] * cfg.n_robots
    free = set(range(cfg.n_robots))
    waiting: deque[tuple[float, int, int, int]] = deque()   # (arrival_s, kind, row, col), FCFS
    events: list[tuple[float, int, int, int]] = []          # (time, type, sequence, kind/robot)
    seq = 0

    def push(t: float, what: int, arg: int) -> None:
        nonlocal seq
        heapq.heappush(events, (t, what, seq, arg))
        seq += 1

    rates = dict(zip((STORAGE, RETRIEVAL), cfg.rate_per_s))
    for kind, rate in rates.items():
        if rate > 0:
            push(rng.exponential(1 / rate), _ARRIVAL, kind)
    area = last = wait_sum = 0.0
    dispatched = 0

    def dispatch(robot: int, t: float, task: tuple[float, int, int, int]) -> None:
        nonlocal wait_sum, dispatched
        arrival_s, kind, row, col = task
        length, end_row, end_col = route_m(lay, kind, *pos[robot], row, col)
        pos[robot] = (int(end_row), int(end_col))
        push(t + float(length) / speeds[robot] + pick_place[robot], _DONE, robot)
        wait_sum += t - arrival_s
        dispatched += 1

    while events and events[0][0] < horizon_s:
        t, what, _, arg = heapq.heappop(events)
        area += len(waiting) * (t - last)
        last = t
        if what == _ARRIVAL:
            push(t + rng.exponential(1 / rates[arg]), _ARRIVAL, arg)
            task = (t, arg, int(rng.integers(1, lay.P + 1)), int(rng.integers(1, lay.Q + 1)))
            robot = next((r for r in by_speed if r in free), None)
            if robot is None:
                waiting.append(task)
            else:
                free.discard(robot)
                dispatch(robot, t, task)
        elif waiting:
            dispatch(arg, t, waiting.popleft())
        else:
            free.add(arg)
    area += len(waiting) * (horizon_s - last)
    return area / horizon_s, wait_sum / max(dispatched, 1)


def event_driven(cfg: WarehouseConfig, horizon_s: float, replications: int,
                 seed: int) -> dict[str, np.ndarray]:
    runs = np.array([event_driven_run(cfg, horizon_s, np.random.default_rng([seed, r]))
                     for r in range(replications)])
    return {"time_avg_queue": runs[:, 0], "mean_wait_s": runs[:, 1]}


def engine(cfg: WarehouseConfig, slot_s: float, horizon_s: float, replications: int,
           seed: int) -> dict[str, np.ndarray]:
    slots = math.ceil(horizon_s / slot_s - 1e-9)
    summary, _ = run_policy([cfg.replace(slot_s=slot_s)] * replications, fcfs_fastest, slots,
                            seed)
    return {"time_avg_queue": summary.time_avg_queue, "mean_wait_s": summary.mean_wait_s}


def _apart(a: np.ndarray, b: np.ndarray) -> tuple[float, float]:
    """(difference of the means, half-width of its 95% interval) of independent samples."""
    (ma, ha), (mb, hb) = mean_ci(a), mean_ci(b)
    return ma - mb, math.hypot(ha, hb)


@pytest.fixture(scope="module")
def reference() -> dict[str, np.ndarray]:
    return event_driven(HEAVY_W2, HORIZON_S, REPLICATIONS, seed=1)


@pytest.mark.slow
def test_a_short_slot_matches_the_event_driven_wms(reference):
    short = engine(HEAVY_W2, SHORT_SLOT_S, HORIZON_S, SHORT_REPLICATIONS, seed=2)
    for key in ("time_avg_queue", "mean_wait_s"):
        diff, half = _apart(short[key], reference[key])
        print(f"slot {SHORT_SLOT_S} s - event-driven: {key} {diff:+.3f} +- {half:.3f} "
              f"(event-driven {mean_ci(reference[key])[0]:.3f})")
        assert abs(diff) <= half, (key, diff, half)
    assert mean_ci(reference["time_avg_queue"])[0] > 1.0     # loaded: decisions matter


@pytest.mark.slow
def test_the_paper_slot_does_not_at_high_load(reference):
    # negative control: at 5 s a task waits for the next decision and holds its robot for
    # whole slots (rho 0.915 with the slot, sim_warehouse.theory.slotted_rho); at this load
    # that is far outside the interval the short slot met
    slotted = engine(HEAVY_W2, 5.0, HORIZON_S, REPLICATIONS, seed=2)
    for key in ("time_avg_queue", "mean_wait_s"):
        diff, half = _apart(slotted[key], reference[key])
        print(f"slot 5 s - event-driven: {key} {diff:+.3f} +- {half:.3f}")
        assert diff > 2 * half, (key, diff, half)        # z > 3.9
