"""Determinism: a trajectory is fixed by (configs, seed) and by nothing else.

The pinned values of a short seeded run live in their own test at the end
(`test_regression_pinned_...`): a regression check, not a theory check. If a deliberate
change of the engine's random stream moves them, re-pin them in the same commit.
"""

from __future__ import annotations

import numpy as np
import pytest

from sim_warehouse.config import load_preset
from sim_warehouse.engine import BatchEngine
from sim_warehouse.view import action_mask
from wms_scheduler.policies import HEURISTICS, fcfs_fastest, make_policy
from wms_scheduler.runner import run_policy

PAPER = load_preset("paper")
HEAVY = load_preset("paper_heavy")


def _run(name: str, seed: int, configs=HEAVY, slots: int = 100, policy_seed: int = 0):
    policy = make_policy(name, configs[0].layout, seed=policy_seed)
    return run_policy(configs, policy, slots, seed, keep_records=True)


def _same_records(a, b) -> bool:
    return len(a) == len(b) and all(
        all(np.array_equal(x, y) for x, y in zip(ra, rb)) for ra, rb in zip(a, b))


def _same_summary(a, b) -> bool:
    return all(np.array_equal(x, y) for x, y in zip(a, b))


@pytest.mark.parametrize("name", HEURISTICS)
def test_same_seed_same_trajectory(name):
    (s1, r1), (s2, r2) = _run(name, 5), _run(name, 5)
    assert len(r1) == 100
    assert _same_records(r1, r2)
    assert _same_summary(s1, s2)


@pytest.mark.parametrize("name", HEURISTICS)
def test_different_seeds_differ(name):
    (_, r1), (_, r2) = _run(name, 5, slots=30), _run(name, 6, slots=30)
    assert not _same_records(r1, r2)
    arrivals = lambda r: np.stack([x.arrivals for x in r])  # noqa: E731
    assert not np.array_equal(arrivals(r1), arrivals(r2))


def test_random_policies_depend_on_their_own_seed_too():
    # same engine seed, different policy seed: the arrivals agree, the decisions do not
    (_, r1), (_, r2) = (_run("random", 5, slots=30, policy_seed=1),
                        _run("random", 5, slots=30, policy_seed=2))
    assert not _same_records(r1, r2)
    assert np.array_equal(r1[0].arrivals, r2[0].arrivals)


def _engine_trace(configs, seed, slots=80):
    eng = BatchEngine(configs, seed=seed)
    trace = []
    view = eng.view()
    for _ in range(slots):
        step = eng.step(fcfs_fastest(view, action_mask(view)))
        trace.append(step)
        view = eng.view()
    return trace


def _flat(step):
    """Every array of a StepResult, Dispatch and Events included."""
    out = []
    for x in step:
        out.extend(_flat(x) if isinstance(x, tuple) else [np.asarray(x)])
    return out


def test_engine_of_n_warehouses_is_deterministic():
    configs = HEAVY * 4 + [HEAVY[0].replace(service_model="exponential")] * 2
    a, b = _engine_trace(configs, 3), _engine_trace(configs, 3)
    for sa, sb in zip(a, b):
        fa, fb = _flat(sa), _flat(sb)
        assert len(fa) == len(fb) and all(np.array_equal(x, y) for x, y in zip(fa, fb))
    # the copies of one warehouse in a batch draw their own arrivals: they are not clones
    arrivals = np.stack([s.arrivals for s in a])          # (slots, N, 2)
    assert not np.array_equal(arrivals[:, 0], arrivals[:, 3])
    # and the exponential copies draw their own service times
    done = np.concatenate([s.events.done_service_s[s.events.done_env == 12] for s in a])
    assert done.size > 5 and np.unique(done).size == done.size


def test_reset_keeps_the_random_stream_running():
    eng = BatchEngine(HEAVY, seed=9)

    def episode(slots=100):
        view = eng.reset()
        assert np.all(view.queue_len == 0) and np.all(view.robots.free)
        assert np.all(view.robots.row == 0) and np.all(view.robots.col == 0)
        out = []
        for _ in range(slots):
            step = eng.step(fcfs_fastest(view, action_mask(view)))
            ev = step.events
            out.append((step.arrivals, ev.arrival_s, ev.arrival_task, ev.arrival_env))
            view = eng.view()
        return out

    first, second = episode(), episode()
    assert not all(np.array_equal(a[0], b[0]) for a, b in zip(first, second))
    # slot numbers and task ids run on across episodes (engine.reset's docstring)
    assert eng.slot == 200
    for e in range(eng.n):
        ids_1 = np.concatenate([t[env == e] for _, _, t, env in first])
        ids_2 = np.concatenate([t[env == e] for _, _, t, env in second])
        assert ids_1.tolist() == list(range(1, ids_1.size + 1))
        assert ids_2.tolist() == list(range(ids_1.size + 1, ids_1.size + ids_2.size + 1))
    # a fresh engine with the same seed gives the first episode again, not the second
    fresh = BatchEngine(HEAVY, seed=9)
    view = fresh.view()
    for a in first:
        step = fresh.step(fcfs_fastest(view, action_mask(view)))
        assert np.array_equal(step.arrivals, a[0]) and np.array_equal(step.events.arrival_s, a[1])
        view = fresh.view()


def test_config_seed_field_does_not_change_an_engine_run():
    # the engine's seed argument fixes the stream; the configs' own seed fields do not enter
    other = [c.replace(seed=c.seed + 100) for c in HEAVY]
    (s1, r1) = run_policy(HEAVY, fcfs_fastest, 60, 4, keep_records=True)
    (s2, r2) = run_policy(other, fcfs_fastest, 60, 4, keep_records=True)
    assert _same_records(r1, r2)


# Regression: pinned values ----------------------------------------------------------------
def test_regression_pinned_paper_heavy_fcfs_fastest_seed_7():
    # 120 slots (10 simulated minutes) of the three paper_heavy warehouses, engine seed 7
    summary, records = run_policy(HEAVY, fcfs_fastest, 120, 7, keep_records=True)
    arrivals = np.stack([r.arrivals for r in records]).sum(0)
    completed = np.stack([r.completed for r in records]).sum(0)
    queue = np.stack([r.queue_after for r in records]).sum(0)
    assert arrivals.tolist() == PINNED["arrivals"]
    assert completed.tolist() == PINNED["completed"]
    assert queue.tolist() == PINNED["queue_sum"]
    assert summary.mean_wait_s.tolist() == pytest.approx(PINNED["mean_wait_s"], rel=1e-9)
    assert summary.mean_reward.tolist() == pytest.approx(PINNED["mean_reward"], rel=1e-9)
    assert summary.utilization.tolist() == pytest.approx(PINNED["utilization"], rel=1e-9)


PINNED = {  # measured 2026-12-13 at commit bd86e05
    "arrivals": [[19, 20], [33, 39], [47, 47]],
    "completed": [[15, 17], [32, 32], [40, 39]],
    "queue_sum": [[18, 16], [21, 35], [54, 56]],
    "mean_wait_s": [6.956141473975579, 6.291085645275882, 7.82670054380505],
    "mean_reward": [2.129166666666667, 2.275277777777778, 2.161666666666666],
    "utilization": [0.765, 0.7525, 0.8975],
}
