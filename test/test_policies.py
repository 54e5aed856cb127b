"""Heuristics, reward (eq 11) and observations on hand-built SlotViews."""

from __future__ import annotations

import math

import numpy as np
import pytest

from sim_warehouse import layout as travel
from sim_warehouse.config import Layout
from sim_warehouse.kinds import IDLE, RETRIEVAL, STORAGE
from sim_warehouse.queues import TaskQueues
from sim_warehouse.view import RobotArrays, action_mask, build_view
from wms_scheduler.observation import OBSERVATIONS, encode, observation_size
from wms_scheduler.policies import (
    HEURISTICS,
    fcfs_fastest,
    longest_queue,
    make_policy,
    nearest,
    random_policy,
)
from wms_scheduler.reward import Q_ZERO_CLIP, RewardConfig, reward

LAYOUT = Layout(P=4, Q=5)


def _view(tasks, free, speed, row=None, col=None, now_s=100.0, n=None):
    """A SlotView of N warehouses. tasks[e] = list of (kind, arrival_s, item_row, item_col),
    pushed per kind in arrival order; free and speed (N, K); robots at (row, col)."""
    free = np.asarray(free, bool)
    n = free.shape[0] if n is None else n
    queues = TaskQueues(n, capacity=2)
    env, ids, kind, r, c, at = [], [], [], [], [], []
    for e, tl in enumerate(tasks):
        for i, (kd, t, ir, ic) in enumerate(sorted(tl, key=lambda x: (x[0], x[1]))):
            env.append(e)
            ids.append(100 * (e + 1) + i)
            kind.append(kd)
            r.append(ir)
            c.append(ic)
            at.append(t)
    queues.push(np.array(env, np.int64), np.array(ids, np.int64), np.array(kind),
                np.array(r, np.int16), np.array(c, np.int16), np.array(at, float))
    shape = free.shape
    robots = RobotArrays(free, np.asarray(speed, float), np.zeros(shape),
                         np.where(free, 0.0, 7.0),
                         np.zeros(shape, np.int16) if row is None else np.asarray(row, np.int16),
                         np.zeros(shape, np.int16) if col is None else np.asarray(col, np.int16))
    return build_view(3, now_s, queues, robots, np.zeros((n, 2), np.int64),
                      np.zeros((n, 2), np.int64)), queues


# fcfs_fastest -----------------------------------------------------------------------------
def test_fcfs_fastest_gives_the_oldest_task_across_kinds_to_the_fastest_free_robot():
    # storage tasks at 5 s and 30 s, a retrieval at 10 s; robot speeds 1, 3, 2, 2.5 with
    # robot 2 busy. Oldest (storage, 5 s) -> fastest free (robot 1, 3 m/s); next (retrieval,
    # 10 s) -> robot 3 (2.5 m/s); next (storage, 30 s) -> robot 0; busy robot 2 idle.
    tasks = [[(STORAGE, 5.0, 1, 1), (STORAGE, 30.0, 2, 2), (RETRIEVAL, 10.0, 3, 3)]]
    view, _ = _view(tasks, [[True, True, False, True]], [[1.0, 3.0, 2.0, 2.5]])
    actions = fcfs_fastest(view, action_mask(view))
    assert actions.tolist() == [[STORAGE, STORAGE, IDLE, RETRIEVAL]]


def test_fcfs_fastest_batched_fewer_tasks_than_robots_and_empty_queues():
    tasks = [
        [(RETRIEVAL, 1.0, 1, 1)],                          # one task: the fastest takes it
        [],                                                # nothing waits: all idle
        [(STORAGE, 9.0, 1, 1), (RETRIEVAL, 2.0, 1, 1)],    # retrieval is older
    ]
    free = [[True, True, True], [True, True, True], [True, False, True]]
    speed = [[1.0, 2.0, 1.5], [1.0, 2.0, 1.5], [1.0, 2.0, 1.5]]
    view, _ = _view(tasks, free, speed)
    actions = fcfs_fastest(view, action_mask(view))
    assert actions.tolist() == [[IDLE, RETRIEVAL, IDLE], [IDLE, IDLE, IDLE],
                              [STORAGE, IDLE, RETRIEVAL]]


def test_fcfs_fastest_through_the_queue_on_a_fastest_first_fleet():
    # with the fleet listed fastest first (as the presets are), the queue's fleet-order
    # hand-out gives each robot exactly the task the policy meant: r-th oldest to r-th fastest
    tasks = [[(STORAGE, 5.0, 1, 1), (STORAGE, 6.0, 2, 2), (RETRIEVAL, 7.0, 3, 3),
              (STORAGE, 8.0, 4, 4)]]
    view, queues = _view(tasks, [[True, True, True]], [[3.0, 2.0, 1.0]])
    d = queues.dispatch(fcfs_fastest(view, action_mask(view)), view.robots.free)
    arrival = d.arrival_s[0].tolist()
    assert arrival == [5.0, 6.0, 7.0]
    # ties in speed: fleet order decides
    view, queues = _view([[(RETRIEVAL, 1.0, 1, 1), (STORAGE, 2.0, 1, 1)]],
                         [[True, True]], [[2.0, 2.0]])
    assert fcfs_fastest(view, action_mask(view)).tolist() == [[RETRIEVAL, STORAGE]]


def test_fcfs_fastest_on_an_unsorted_fleet_hands_out_one_kind_in_fleet_order():
    # documented in policies.py: the policy chooses kinds; within one kind the queue hands
    # tasks out in fleet order, so with a slow robot listed first the oldest storage task
    # goes to it. This pins that documented behaviour (presets list fleets fastest first).
    view, queues = _view([[(STORAGE, 5.0, 1, 1), (STORAGE, 6.0, 2, 2)]],
                         [[True, True]], [[1.0, 3.0]])
    actions = fcfs_fastest(view, action_mask(view))
    assert actions.tolist() == [[STORAGE, STORAGE]]
    d = queues.dispatch(actions, view.robots.free)
    assert d.arrival_s.tolist() == [[5.0, 6.0]]


# nearest ----------------------------------------------------------------------------------
def _nearest_reference(view, layout):
    """Each free robot in fleet order takes the next untaken head task of the kind with the
    shorter route from where it stands (storage on a tie)."""
    out = np.zeros((view.n, view.n_robots), np.int8)
    for e in range(view.n):
        taken = [0, 0]
        for r in range(view.n_robots):
            if not view.robots.free[e, r]:
                continue
            best = (math.inf, IDLE)
            for q, kind in enumerate((STORAGE, RETRIEVAL)):
                i = taken[q]
                if i >= view.n_robots or not view.head_valid[e, q, i]:
                    continue
                length, _, _ = travel.route_m(layout, kind, view.robots.row[e, r],
                                              view.robots.col[e, r], view.head_row[e, q, i],
                                              view.head_col[e, q, i])
                if length < best[0]:
                    best = (float(length), kind)
            out[e, r] = best[1]
            if best[1] != IDLE:
                taken[best[1] - 1] += 1
    return out


def test_nearest_picks_the_shorter_route_per_robot():
    lay = LAYOUT
    # robot 0 at the stations: storage to (4, 5) = d2(4,5); retrieval of (1, 1) = 2 d2(1,1)
    # robot 1 at block (4, 5): storage = d2(4,5) + d2(item); retrieval of (4, 5) from there
    # is d4 = 0 plus d2(4, 5).
    d2 = lambda i, j: float(travel.station_to_block_m(lay, i, j))  # noqa: E731
    assert d2(4, 5) > 2 * d2(1, 1)
    tasks = [[(STORAGE, 1.0, 4, 5), (RETRIEVAL, 2.0, 1, 1)],
             [(STORAGE, 1.0, 1, 1), (RETRIEVAL, 2.0, 4, 5)]]
    view, _ = _view(tasks, [[True], [True]], [[1.0], [1.0]], row=[[0], [4]], col=[[0], [5]])
    actions = nearest(lay)(view, action_mask(view))
    # 0: retrieval 2 d2(1,1) < storage d2(4,5).  1: retrieval d2(4,5) < storage d2(4,5)+d2(1,1)
    assert actions.tolist() == [[RETRIEVAL], [RETRIEVAL]]
    # the robot at the stations with a near storage item and a far retrieval: storage
    view, _ = _view([[(STORAGE, 1.0, 1, 1), (RETRIEVAL, 2.0, 4, 5)]], [[True]], [[1.0]])
    assert nearest(lay)(view, action_mask(view)).tolist() == [[STORAGE]]


def test_nearest_second_robot_sees_the_next_head_task():
    # two robots at the stations, one near retrieval and one far storage: robot 0 takes the
    # retrieval, robot 1 only has storage left (the next retrieval head is empty)
    view, _ = _view([[(STORAGE, 1.0, 4, 5), (RETRIEVAL, 2.0, 1, 1)]], [[True, True]],
                    [[1.0, 1.0]])
    assert nearest(LAYOUT)(view, action_mask(view)).tolist() == [[RETRIEVAL, STORAGE]]


def test_nearest_equals_its_reference_on_random_views():
    rng = np.random.default_rng(5)
    lay = Layout(P=5, Q=6, R=1, S=2)
    n, k = 200, 4
    tasks = [[(int(rng.integers(1, 3)), float(rng.random() * 50), int(rng.integers(1, 6)),
               int(rng.integers(1, 7))) for _ in range(rng.integers(0, 7))] for _ in range(n)]
    free = rng.random((n, k)) < 0.7
    at_block = rng.random((n, k)) < 0.5
    row = np.where(at_block, rng.integers(1, 6, (n, k)), 0)
    col = np.where(at_block, rng.integers(1, 7, (n, k)), 0)
    view, _ = _view(tasks, free, np.ones((n, k)), row=row, col=col)
    actions = nearest(lay)(view, action_mask(view))
    assert np.array_equal(actions, _nearest_reference(view, lay))
    assert np.take_along_axis(action_mask(view), actions[..., None].astype(int), -1).all()


# random -----------------------------------------------------------------------------------
def _uniformity(samples: np.ndarray, allowed: list[int]) -> None:
    """Each allowed action ~ Binomial(n, 1/m): within 4.5 SE of n/m; others never."""
    n = samples.size
    m = len(allowed)
    for a in (IDLE, STORAGE, RETRIEVAL):
        count = int(np.sum(samples == a))
        if a in allowed:
            se = math.sqrt(n * (1 / m) * (1 - 1 / m))
            assert abs(count - n / m) <= 4.5 * se, (a, count, n / m)
        else:
            assert count == 0, a


def test_random_respects_the_mask_and_is_uniform():
    # 4000 identical warehouses: robot 0 free with both kinds waiting (3 actions), robot 1
    # busy (idle only); a second set with only storage waiting (idle or storage)
    n = 4000
    both = [[(STORAGE, 1.0, 1, 1), (RETRIEVAL, 2.0, 1, 1)]] * n
    view, _ = _view(both, [[True, False]] * n, [[1.0, 1.0]] * n)
    policy = random_policy(np.random.default_rng(1))
    actions = policy(view, action_mask(view))
    _uniformity(actions[:, 0], [IDLE, STORAGE, RETRIEVAL])
    assert np.all(actions[:, 1] == IDLE)
    only_storage = [[(STORAGE, 1.0, 1, 1)]] * n
    view, _ = _view(only_storage, [[True, True]] * n, [[1.0, 1.0]] * n)
    actions = policy(view, action_mask(view))
    _uniformity(actions[:, 0], [IDLE, STORAGE])
    _uniformity(actions[:, 1], [IDLE, STORAGE])
    # the mask, not the view, is what it obeys: a mask allowing only retrieval
    mask = np.zeros((n, 2, 3), bool)
    mask[..., RETRIEVAL] = True
    assert np.all(policy(view, mask) == RETRIEVAL)


def test_random_never_idle_idles_only_when_nothing_waits():
    n = 4000
    view, _ = _view([[(STORAGE, 1.0, 1, 1), (RETRIEVAL, 2.0, 1, 1)]] * n, [[True]] * n,
                    [[1.0]] * n)
    actions = random_policy(np.random.default_rng(2), never_idle=True)(view, action_mask(view))
    _uniformity(actions[:, 0], [STORAGE, RETRIEVAL])
    view, _ = _view([[]] * 10, [[True]] * 10, [[1.0]] * 10)
    actions = random_policy(np.random.default_rng(2), never_idle=True)(view, action_mask(view))
    assert np.all(actions == IDLE)


def test_random_policy_is_seeded():
    view, _ = _view([[(STORAGE, 1.0, 1, 1), (RETRIEVAL, 2.0, 1, 1)]] * 50, [[True] * 3] * 50,
                    [[1.0] * 3] * 50)
    a = make_policy("random", LAYOUT, seed=3)(view, action_mask(view))
    b = make_policy("random", LAYOUT, seed=3)(view, action_mask(view))
    c = make_policy("random", LAYOUT, seed=4)(view, action_mask(view))
    assert np.array_equal(a, b) and not np.array_equal(a, c)


# longest_queue and the registry -----------------------------------------------------------
def test_longest_queue_takes_from_the_longer_queue_as_it_shrinks():
    tasks = [[(STORAGE, 1.0, 1, 1), (STORAGE, 2.0, 1, 1), (STORAGE, 3.0, 1, 1),
              (RETRIEVAL, 4.0, 1, 1), (RETRIEVAL, 5.0, 1, 1)]]
    view, _ = _view(tasks, [[True, True, False, True, True, True, True]], [[1.0] * 7])
    # 3 vs 2: S (2 vs 2, tie -> storage) S (1 vs 2) R (1 vs 1) S (0 vs 1) R, then nothing
    actions = longest_queue(view, action_mask(view))
    assert actions.tolist() == [[STORAGE, STORAGE, IDLE, RETRIEVAL, STORAGE, RETRIEVAL, IDLE]]


@pytest.mark.parametrize("name", HEURISTICS)
def test_every_heuristic_respects_the_mask(name):
    rng = np.random.default_rng(9)
    n, k = 300, 5
    view, queues = _random_view(rng, n, k)
    mask = action_mask(view)
    actions = make_policy(name, LAYOUT, seed=1)(view, mask)
    assert actions.shape == (n, k) and actions.dtype == np.int8
    assert np.take_along_axis(mask, actions[..., None].astype(int), -1).all()
    if name == "random_never_idle":   # as many free robots act as there are tasks waiting
        asked = (actions != IDLE).sum(1)
        assert np.array_equal(asked, np.minimum(view.robots.free.sum(1), view.queue_len.sum(1)))


def _random_view(rng, n, k):
    tasks = [[(int(rng.integers(1, 3)), float(rng.random() * 50), int(rng.integers(1, 5)),
               int(rng.integers(1, 6))) for _ in range(rng.integers(0, 8))] for _ in range(n)]
    free = rng.random((n, k)) < 0.6
    return _view(tasks, free, rng.choice([1.5, 1.2, 0.75], (n, k)))


def _needless_idles(name, view, queues):
    """Per warehouse: free robots left idle (asked nothing, or refused) while tasks wait."""
    free = view.robots.free
    d = queues.dispatch(make_policy(name, LAYOUT, seed=1)(view, action_mask(view)), free)
    return np.where(queues.length.sum(1) > 0, (free & (d.kind == IDLE)).sum(1), 0), d


@pytest.mark.parametrize("name", ["fcfs_fastest", "nearest", "longest_queue"])
def test_non_idling_heuristics_leave_no_free_robot_idle_while_a_task_waits(name):
    view, queues = _random_view(np.random.default_rng(9), 300, 5)
    idle, d = _needless_idles(name, view, queues)
    assert np.all(idle == 0)
    assert np.all(d.refused == 0)         # nothing they ask for is refused


def test_random_never_idle_leaves_no_free_robot_idle_while_a_task_waits():
    n = 200
    view, queues = _view([[(STORAGE, 1.0, 1, 1), (RETRIEVAL, 2.0, 1, 1)]] * n,
                         [[True, True]] * n, [[1.0, 1.0]] * n)
    idle, _ = _needless_idles("random_never_idle", view, queues)
    assert np.all(idle == 0)


def test_unknown_policy_name():
    with pytest.raises(ValueError, match="policy: 'greedy'"):
        make_policy("greedy", LAYOUT)


# reward (eq 11) ---------------------------------------------------------------------------
def test_reward_eq11_values():
    # r = k1 (I + O) + k2 / Q; at Q = 0, Q is clipped at 1/2: r = k1 (I + O) + 2 k2
    dispatched = np.array([[2, 1], [0, 0], [1, 0], [0, 3], [0, 0]])
    queue_after = np.array([[3, 1], [0, 0], [0, 0], [5, 5], [1, 0]])
    r = reward(RewardConfig(), dispatched, queue_after)
    assert r.tolist() == pytest.approx([3 + 1 / 4, 2.0, 1 + 2.0, 3 + 1 / 10, 1.0])
    r = reward(RewardConfig(k1=0.5, k2=3.0), dispatched, queue_after)
    assert r.tolist() == pytest.approx([1.5 + 0.75, 6.0, 0.5 + 6.0, 1.5 + 0.3, 3.0])
    assert Q_ZERO_CLIP == 0.5
    # the empty queue earns twice the Q = 1 reward, and r is strictly decreasing in Q
    q = np.arange(0, 20)
    rq = reward(RewardConfig(), np.zeros((20, 2)), np.stack([q, 0 * q], 1))
    assert rq[0] == 2 * rq[1] and np.all(np.diff(rq) < 0)


def test_reward_neg_queue_and_validation():
    r = reward(RewardConfig(kind="neg_queue"), np.array([[4, 4]]), np.array([[2, 3]]))
    assert r.tolist() == [-5.0]
    for bad in ({"kind": "profit"}, {"k1": 0.0}, {"k2": -1.0}):
        with pytest.raises(ValueError) as err:
            RewardConfig(**bad)
        assert next(iter(bad)) in str(err.value) and "\n" not in str(err.value)


# observations -----------------------------------------------------------------------------
@pytest.mark.parametrize("name", [
    "paper", "rich"])
@pytest.mark.parametrize("k", [1, 3, 10])
def test_observation_sizes_match_observation_size(name, k):
    assert name in OBSERVATIONS
    view, _ = _view([[(STORAGE, 1.0, 1, 1)], []], [[True] * k, [False] * k], [[1.0] * k] * 2)
    obs = encode(name, view, LAYOUT)
    assert obs.shape == (2, observation_size(name, k)) and obs.dtype == np.float32
    assert np.all(np.isfinite(obs))


def test_paper_observation_is_the_papers_state():
    # (Q_I, Q_O, I(t-1), O(t-1), Lambda_I, Lambda_O, busy flag of each robot)
    queues = TaskQueues(1)
    queues.push(np.zeros(3, np.int64), np.arange(1, 4), np.array([1, 1, 2]),
                np.ones(3, np.int16), np.ones(3, np.int16), np.array([1.0, 2.0, 3.0]))
    robots = RobotArrays(np.array([[True, False]]), np.array([[1.5, 0.75]]), np.zeros((1, 2)),
                         np.array([[0.0, 40.0]]), np.array([[0, 2]], np.int16),
                         np.array([[0, 3]], np.int16))
    view = build_view(4, 20.0, queues, robots, np.array([[5, 6]]), np.array([[7, 8]]))
    assert encode("paper", view, LAYOUT).tolist() == [[2, 1, 7, 8, 5, 6, 0, 1]]
    rich = encode("rich", view, LAYOUT)[0]
    assert rich[:8].tolist() == [2, 1, 7, 8, 5, 6, 0, 1]
    # per robot: busy, speed / fastest, remaining / 100 s, row / P, col / Q
    assert rich[8:18].tolist() == pytest.approx([0, 1, 0, 0, 0, 1, 0.5, 0.4, 0.5, 0.6])
    # then the head task's age per queue, in minutes: (20 - 1) / 60 and (20 - 3) / 60
    assert rich[18:].tolist() == pytest.approx([19 / 60, 17 / 60])
    with pytest.raises(ValueError, match="observation"):
        observation_size("pixels", 2)
