"""Heuristic scheduling policies: pure functions (view, mask) -> actions, batched over N.

A policy returns, for every robot, IDLE, STORAGE or RETRIEVAL (the paper's per-robot
action); the queues then hand each robot the next task of its kind, in fleet order.
The same functions run in the WMS node and in the in-process runner.

  random             uniform over each robot's allowed actions, idle included
  random_never_idle  uniform over the allowed kinds; idle only when nothing waits
  fcfs_fastest       the oldest waiting task (of either kind) to the fastest free robot
  nearest            each free robot, in fleet order, takes the head task with the shortest route
  longest_queue      each free robot takes from the longer queue
All but `random` never leave a robot idle while a task waits.

REFERENCES are non-learning policies that need the whole configuration, not only the
layout, and are too slow for every use of a heuristic (the exact optimum's policy
evaluation, the invariant tests): `rollout` (wms_scheduler/rollout.py) plans each decision
by simulating the heuristics forward. evaluate, reproduce and the WMS node take them by
name beside HEURISTICS.

fcfs_fastest gives the oldest tasks to the fastest robots by kind; within one kind the
queue hands tasks out in fleet order, so the presets list fleets fastest first.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from sim_warehouse import layout as travel
from sim_warehouse.config import Layout
from sim_warehouse.kinds import IDLE, RETRIEVAL, STORAGE
from sim_warehouse.view import SlotView

Policy = Callable[[SlotView, np.ndarray], np.ndarray]


def random_policy(rng: np.random.Generator, never_idle: bool = False) -> Policy:
    def act(view: SlotView, mask: np.ndarray) -> np.ndarray:
        if not never_idle:
            # uniform among allowed actions: argmax of masked uniform noise
            noise = rng.random(mask.shape)
            return np.where(mask, noise, -1.0).argmax(-1).astype(np.int8)
        # robot by robot in fleet order (the order the queues serve requests in), a uniform
        # pick among the kinds that still have a task nobody took, so none is refused
        n, k = view.n, view.n_robots
        rows = np.arange(n)
        left = view.queue_len.astype(np.int64)                     # (N, 2) untaken, per kind
        noise = rng.random((n, k, 2))
        actions = np.full((n, k), IDLE, np.int8)
        for robot in range(k):
            can = (left > 0) & mask[:, robot, [STORAGE, RETRIEVAL]]
            pick = np.where(can, noise[:, robot], -1.0).argmax(-1)
            takes = can.any(-1)
            actions[:, robot] = np.where(takes, np.where(pick == 0, STORAGE, RETRIEVAL), IDLE)
            left[rows, pick] -= takes
        return actions

    return act


def fcfs_fastest(view: SlotView, mask: np.ndarray) -> np.ndarray:
    n, k = view.n, view.n_robots
    # merge both queues' heads by arrival time; the r-th oldest goes to the r-th fastest
    arrival = view.head_arrival_s.reshape(n, 2 * k)
    kind_of = np.repeat([STORAGE, RETRIEVAL], k)
    oldest = np.argsort(arrival, axis=1, kind="stable")[:, :k]
    task_kind = np.where(np.isfinite(np.take_along_axis(arrival, oldest, 1)), kind_of[oldest], IDLE)
    free = view.robots.free
    # rank of each free robot by speed (fastest 0, ties in fleet order); busy robots last
    key = np.where(free, -view.robots.speed_mps, np.inf)
    by_speed = np.argsort(key, axis=1, kind="stable")
    rank = np.empty_like(by_speed)
    np.put_along_axis(rank, by_speed, np.arange(k)[None, :].repeat(n, 0), axis=1)
    actions = np.take_along_axis(task_kind, rank, axis=1)
    return np.where(free, actions, IDLE).astype(np.int8)


def nearest(layout: Layout) -> Policy:
    kinds = np.array([STORAGE, RETRIEVAL])

    def act(view: SlotView, mask: np.ndarray) -> np.ndarray:
        n, k = view.n, view.n_robots
        robots = view.robots
        rows = np.arange(n)[:, None]
        queues = np.arange(2)[None, :]
        taken = np.zeros((n, 2), np.int64)  # head tasks already given this slot, per kind
        actions = np.zeros((n, k), np.int8)
        for robot in range(k):
            # the next untaken head of both queues, one route call for both (N, 2)
            idx = np.minimum(taken, k - 1)
            length, _, _ = travel.route_m(layout, kinds, robots.row[:, robot : robot + 1],
                                          robots.col[:, robot : robot + 1],
                                          view.head_row[rows, queues, idx],
                                          view.head_col[rows, queues, idx])
            valid = (view.head_valid[rows, queues, idx] & (taken < k)
                     & robots.free[:, robot : robot + 1])
            length = np.where(valid, length, np.inf)
            q = length.argmin(1)                # storage on a tie
            takes = valid.any(1)
            actions[:, robot] = np.where(takes, STORAGE + q, IDLE)
            taken[rows[:, 0], q] += takes
        return actions

    return act


def longest_queue(view: SlotView, mask: np.ndarray) -> np.ndarray:
    n, k = view.n, view.n_robots
    left = view.queue_len.astype(np.int64).copy()
    actions = np.zeros((n, k), np.int8)
    for robot in range(k):
        free = view.robots.free[:, robot]
        pick_storage = left[:, 0] >= left[:, 1]
        kind = np.where(pick_storage, STORAGE, RETRIEVAL)
        has = np.where(pick_storage, left[:, 0], left[:, 1]) > 0
        choose = free & has
        actions[:, robot] = np.where(choose, kind, IDLE)
        left[:, 0] -= choose & pick_storage
        left[:, 1] -= choose & ~pick_storage
    return actions


HEURISTICS = ("random", "random_never_idle", "fcfs_fastest", "nearest", "longest_queue")
REFERENCES = ("rollout",)


def make_policy(name: str, layout: Layout, seed: int = 0) -> Policy:
    """A heuristic by name; `seed` feeds the random ones."""
    if name == "random":
        return random_policy(np.random.default_rng(seed))
    if name == "random_never_idle":
        return random_policy(np.random.default_rng(seed), never_idle=True)
    if name == "fcfs_fastest":
        return fcfs_fastest
    if name == "nearest":
        return nearest(layout)
    if name == "longest_queue":
        return longest_queue
    raise ValueError(f"policy: {name!r}: unknown (known: {', '.join(HEURISTICS)})")
