"""Exact identities of the engine and the queues, as hypothesis property tests.

Random small layouts, fleets of 1-6 robots of random types (speeds and pick/place times
random too), arrival rates from zero into heavy overload, slot lengths, both service
models, every heuristic of policies.HEURISTICS and raw random requests that ignore the
mask (to exercise busy robots asking and over-assignment), random seeds. Every slot of
every run is checked against a task ledger kept here from the public results alone
(StepResult, Events, SlotView): nothing may be lost, invented, duplicated or reordered.
"""

from __future__ import annotations

import math
from collections import deque

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from sim_warehouse.config import ROBOT_TYPES, Layout, RobotType, WarehouseConfig
from sim_warehouse.engine import BatchEngine
from sim_warehouse.kinds import IDLE, RETRIEVAL, STORAGE
from sim_warehouse.queues import TaskQueues
from sim_warehouse.view import action_mask
from wms_scheduler.policies import HEURISTICS, make_policy

SETTINGS = settings(max_examples=40, deadline=None)
ACTION_SOURCES = HEURISTICS + ("raw",)


# Strategies -------------------------------------------------------------------------------
@st.composite
def scenarios(draw):
    """(configs of one engine, action source, seed, slots)."""
    layout = Layout(P=draw(st.integers(1, 4)), Q=draw(st.integers(1, 5)),
                    R=draw(st.integers(1, 3)), S=draw(st.integers(1, 3)),
                    aisle_m=draw(st.floats(0.5, 3.0)), rack_length_m=draw(st.floats(0.5, 3.0)),
                    rack_width_m=draw(st.floats(0.3, 2.0)))
    types = {name: RobotType(name, draw(st.floats(0.2, 1.0)),
                             draw(st.sampled_from([0.0, 0.0, 3.0, 12.5])))
             for name in ROBOT_TYPES}
    k = draw(st.integers(1, 6))
    slot_s = draw(st.sampled_from([0.5, 1.0, 2.5, 5.0, 10.0]))
    configs = []
    for w in range(draw(st.integers(1, 3))):
        configs.append(WarehouseConfig(
            warehouse_id=w + 1, layout=layout, robot_types=types,
            fleet=tuple(draw(st.lists(st.sampled_from(ROBOT_TYPES), min_size=k, max_size=k))),
            max_speed_mps=draw(st.floats(0.5, 3.0)),
            # up to 40 tasks/min per kind: far beyond any fleet here (overload on purpose)
            rate_storage_per_min=draw(st.sampled_from([0.0, 0.5, 3.0, 12.0, 40.0])),
            rate_retrieval_per_min=draw(st.sampled_from([0.0, 1.0, 6.0, 25.0])),
            slot_s=slot_s,
            service_model=draw(st.sampled_from(["route", "exponential"]))))
    return (configs, draw(st.sampled_from(ACTION_SOURCES)), draw(st.integers(0, 2**32 - 1)),
            draw(st.integers(10, 40)))


# The engine's ledger ----------------------------------------------------------------------
@SETTINGS
@given(scenarios())
def test_every_task_arrives_once_is_dispatched_once_and_completes_once(scenario):
    configs, source, seed, slots = scenario
    eng = BatchEngine(configs, seed=seed)
    n, k, slot = eng.n, eng.k, eng.slot_s
    if source == "raw":
        raw = np.random.default_rng(seed)
        policy = None
    else:
        policy = make_policy(source, eng.layout, seed=seed)
    # the ledger, per warehouse: task id -> facts
    arrived = [dict() for _ in range(n)]       # id -> (slot, kind, row, col, time)
    dispatched = [dict() for _ in range(n)]    # id -> (slot, robot)
    completed = [dict() for _ in range(n)]     # id -> slot
    waiting = [{STORAGE: deque(), RETRIEVAL: deque()} for _ in range(n)]   # FCFS reference
    next_id = np.ones(n, np.int64)
    total_arrived = np.zeros(n, np.int64)
    total_done = np.zeros(n, np.int64)
    view = eng.view()
    assert np.all(view.robots.free) and np.all(view.queue_len == 0)
    for t in range(slots):
        mask = action_mask(view)
        free = view.robots.free
        if policy is None:
            actions = raw.integers(0, 3, size=(n, k)).astype(np.int8)
        else:
            actions = policy(view, mask)
            # the policy only uses allowed actions
            assert actions.shape == (n, k) and np.isin(actions, (IDLE, STORAGE, RETRIEVAL)).all()
            assert np.take_along_axis(mask, actions[..., None].astype(np.int64), -1).all()
        # the mask: idle always allowed, a kind only for a free robot with a task waiting
        assert mask[..., IDLE].all()
        for q, kind in enumerate((STORAGE, RETRIEVAL)):
            assert np.array_equal(mask[..., kind], free & (view.queue_len[:, q:q + 1] > 0))

        step = eng.step(actions)
        d, ev = step.dispatch, step.events

        # the decision ------------------------------------------------------------------
        assert np.all(d.kind[~free] == IDLE)                        # a busy robot gets nothing
        assert np.all((d.kind == IDLE) | (d.kind == actions))        # only what was asked
        assert np.all(d.counts <= view.queue_len)                  # never more than waits
        assert np.array_equal(step.queue_after, view.queue_len - d.counts)
        for e in range(n):
            refused = 0
            for kind in (STORAGE, RETRIEVAL):
                q = kind - 1
                asking = [r for r in range(k) if free[e, r] and actions[e, r] == kind]
                # over-assignment: granted in fleet order, as many as wait
                granted = asking[: view.queue_len[e, q]]
                assert [r for r in range(k) if d.kind[e, r] == kind] == granted
                refused += len(asking) - len(granted)
                for r in granted:   # FCFS: the queue's next task, in fleet order
                    task = waiting[e][kind].popleft()
                    assert d.task_id[e, r] == task
                    slot_a, kind_a, row_a, col_a, time_a = arrived[e][task]
                    assert kind_a == kind and slot_a < t          # arrived at an earlier slot
                    assert (d.row[e, r], d.col[e, r]) == (row_a, col_a)
                    assert d.arrival_s[e, r] == time_a
                    assert task not in dispatched[e]                # dispatched at most once
                    dispatched[e][task] = (t, r)
            refused += int(np.sum((actions[e] != IDLE) & ~free[e]))  # busy robots that asked
            assert d.refused[e] == refused
        assert np.all(d.task_id[d.kind == IDLE] == 0)

        # completions ---------------------------------------------------------------------
        assert np.array_equal(step.completed, np.stack(
            [np.bincount(ev.done_env[ev.done_kind == kind], minlength=n)
             for kind in (STORAGE, RETRIEVAL)], axis=1))
        for e, r, task, kind, service, wait in zip(ev.done_env, ev.done_robot, ev.done_task,
                                                   ev.done_kind, ev.done_service_s,
                                                   ev.done_wait_s):
            assert task in dispatched[e] and task not in completed[e]  # once, after dispatch
            t_d, robot = dispatched[e][task]
            assert robot == r                                          # by its own robot
            assert arrived[e][task][1] == kind
            assert math.isclose(wait, t_d * slot - arrived[e][task][4], abs_tol=1e-9)
            assert service > 0
            held = t - t_d + 1                 # a task holds its robot ceil(X / slot) slots
            assert (held - 1) * slot < service + 1e-6 and service <= held * slot + 1e-6
            completed[e][task] = t
            total_done[e] += 1

        # arrivals: ids 1..n per warehouse in order, no gaps, times inside the slot ---------
        assert np.array_equal(step.arrivals, np.stack(
            [np.bincount(ev.arrival_env[ev.arrival_kind == kind], minlength=n)
             for kind in (STORAGE, RETRIEVAL)], axis=1))
        for e in range(n):
            sel = ev.arrival_env == e
            ids = ev.arrival_task[sel]
            assert np.array_equal(ids, np.arange(next_id[e], next_id[e] + ids.size))
            next_id[e] += ids.size
            total_arrived[e] += ids.size
            times = ev.arrival_s[sel]
            assert np.all((times >= t * slot) & (times < (t + 1) * slot))
            assert np.all((ev.arrival_row[sel] >= 1) & (ev.arrival_row[sel] <= eng.layout.P))
            assert np.all((ev.arrival_col[sel] >= 1) & (ev.arrival_col[sel] <= eng.layout.Q))
            for task, kind, row, col, at in zip(ids, ev.arrival_kind[sel], ev.arrival_row[sel],
                                                ev.arrival_col[sel], times):
                assert task not in arrived[e]
                arrived[e][task] = (t, kind, row, col, at)
            for kind in (STORAGE, RETRIEVAL):   # each queue in arrival-time order
                new = [i for i, kd in zip(ids, ev.arrival_kind[sel]) if kd == kind]
                assert all(arrived[e][a][4] <= arrived[e][b][4] for a, b in zip(new, new[1:]))
                waiting[e][kind].extend(new)

        # the next decision's view: eq 10 and conservation --------------------------------
        nxt = eng.view()
        # eq 10: Q(t+1) = Q(t) - I(t) - O(t) + Lambda(t+1), per kind, never negative
        assert np.array_equal(nxt.queue_len, view.queue_len - d.counts + step.arrivals)
        assert np.all(nxt.queue_len >= 0)
        assert np.array_equal(nxt.arrivals, step.arrivals)
        assert np.array_equal(nxt.dispatched, d.counts)
        for e in range(n):
            assert [len(waiting[e][kd]) for kd in (STORAGE, RETRIEVAL)] == list(nxt.queue_len[e])
            in_service = {task for task in dispatched[e] if task not in completed[e]}
            busy = {int(r) for task in in_service for r in [dispatched[e][task][1]]}
            assert len(busy) == len(in_service)                     # one task per robot
            assert busy == set(np.flatnonzero(~nxt.robots.free[e]).tolist())
            # arrived = waiting + in service + completed
            assert total_arrived[e] == nxt.queue_len[e].sum() + len(in_service) + total_done[e]
            assert total_arrived[e] == len(arrived[e]) == next_id[e] - 1
        # the view's head tasks are the queues' first tasks
        for e in range(n):
            for q, kind in enumerate((STORAGE, RETRIEVAL)):
                head = list(waiting[e][kind])[:k]
                assert list(nxt.head_task_id[e, q, :len(head)]) == head
                assert np.all(nxt.head_valid[e, q] == (np.arange(k) < len(head)))
                assert np.all(np.isinf(nxt.head_arrival_s[e, q, len(head):]))
        assert np.all(nxt.robots.remaining_s[nxt.robots.free] == 0)
        assert np.all(nxt.robots.remaining_s[~nxt.robots.free] > 0)
        view = nxt


# TaskQueues against a reference of Python deques ------------------------------------------
@st.composite
def queue_programs(draw):
    """(N, K, initial capacity, list of operations)."""
    n = draw(st.integers(1, 3))
    k = draw(st.integers(1, 5))
    ops = draw(st.lists(st.one_of(
        st.tuples(st.just("push"), st.lists(
            st.tuples(st.integers(0, n - 1), st.sampled_from([STORAGE, RETRIEVAL])),
            min_size=0, max_size=40)),
        st.tuples(st.just("dispatch"),
                  st.lists(st.integers(0, 2), min_size=n * k, max_size=n * k),
                  st.lists(st.booleans(), min_size=n * k, max_size=n * k))),
        min_size=1, max_size=25))
    return n, k, draw(st.sampled_from([1, 2, 3, 8])), ops


@SETTINGS
@given(queue_programs())
def test_task_queues_match_deques(program):
    n, k, capacity, ops = program
    queues = TaskQueues(n, capacity=capacity)
    ref = [{STORAGE: deque(), RETRIEVAL: deque()} for _ in range(n)]
    counter = 0
    grew = False
    for op in ops:
        if op[0] == "push":
            tasks = op[1]
            if not tasks:
                queues.push([], [], [], [], [], [])
                continue
            ids, rows, cols, times = [], [], [], []
            for env, kind in tasks:      # interleaved over queues, in order within each
                counter += 1
                ids.append(counter)
                rows.append(counter % 7 + 1)
                cols.append(counter % 11 + 1)
                times.append(counter * 0.5)
                ref[env][kind].append((counter, counter % 7 + 1, counter % 11 + 1, counter * 0.5))
            before = queues.capacity
            queues.push(np.array([e for e, _ in tasks]), np.array(ids),
                        np.array([kd for _, kd in tasks]), np.array(rows, np.int16),
                        np.array(cols, np.int16), np.array(times))
            grew |= queues.capacity > before
        else:
            actions = np.array(op[1], np.int8).reshape(n, k)
            free = np.array(op[2], bool).reshape(n, k)
            d = queues.dispatch(actions, free)
            for e in range(n):
                refused = 0
                for r in range(k):
                    kind = int(actions[e, r])
                    if kind == IDLE:
                        assert d.kind[e, r] == IDLE
                        continue
                    if free[e, r] and ref[e][kind]:
                        task, row, col, at = ref[e][kind].popleft()
                        assert (d.kind[e, r], d.task_id[e, r], d.row[e, r], d.col[e, r],
                                d.arrival_s[e, r]) == (kind, task, row, col, at)
                    else:
                        assert (d.kind[e, r], d.task_id[e, r]) == (IDLE, 0)
                        refused += 1
                assert d.refused[e] == refused
        # after every operation: lengths and the first tasks of every queue
        length = queues.length
        assert np.all(length >= 0)
        depth = max(1, k)
        task_id, row, col, arrival, valid = queues.peek(depth)
        for e in range(n):
            for q, kind in enumerate((STORAGE, RETRIEVAL)):
                assert length[e, q] == len(ref[e][kind])
                head = list(ref[e][kind])[:depth]
                m = len(head)
                assert list(task_id[e, q, :m]) == [h[0] for h in head]
                assert list(row[e, q, :m]) == [h[1] for h in head]
                assert list(col[e, q, :m]) == [h[2] for h in head]
                assert list(arrival[e, q, :m]) == [h[3] for h in head]
                assert np.all(valid[e, q] == (np.arange(depth) < m))
                assert np.all(task_id[e, q, m:] == 0) and np.all(np.isinf(arrival[e, q, m:]))
    assert queues.capacity >= capacity
    if grew:
        assert queues.capacity >= int(queues.length.max())


def test_task_queues_grow_beyond_the_initial_capacity_and_keep_fcfs_order():
    # a fixed program that wraps the ring before growing: push 3, take 2, push 6 into capacity 4
    queues = TaskQueues(1, capacity=4)
    ids = iter(range(1, 100))

    def push(count):
        new = [next(ids) for _ in range(count)]
        queues.push(np.zeros(count, np.int64), np.array(new), np.full(count, STORAGE),
                    np.ones(count, np.int16), np.ones(count, np.int16),
                    np.array(new, float))
        return new

    push(3)
    d = queues.dispatch(np.array([[STORAGE, STORAGE]]), np.array([[True, True]]))
    assert d.task_id.tolist() == [[1, 2]]
    push(6)                                   # head at 2, tail at 9 > 4: wraps, then grows
    assert queues.capacity >= 7 and queues.length.tolist() == [[7, 0]]
    heads = queues.peek(8)
    assert heads.task_id[0, 0, :7].tolist() == [3, 4, 5, 6, 7, 8, 9]
    assert heads.valid[0, 0].sum() == 7
    d = queues.dispatch(np.full((1, 8), STORAGE), np.ones((1, 8), bool))
    assert d.task_id[0].tolist() == [3, 4, 5, 6, 7, 8, 9, 0] and d.refused.tolist() == [1]
