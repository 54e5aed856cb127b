"""Observation encoders: SlotView -> float32 vectors (N, D) for a learning agent.

paper: the state of section III-A, (Q_I, Q_O, I(t), O(t), Lambda_I(t+1), Lambda_O(t+1),
       busy flag of each robot): 6 + K values.
rich:  the paper state, then per robot (busy, speed / fastest speed, remaining service / 100 s,
       row / P, col / Q), then the age of each queue's head task in minutes: 8 + 6 K values.
per_robot: for agents that share weights over robots (PPOConfig.network "per_robot"), so
       one model serves any fleet size: G = 9 global values (Q_I, Q_O, I(t), O(t),
       Lambda_I(t+1), Lambda_O(t+1), the age of each queue's head task in minutes, the
       number of free robots), then K blocks of F = 9 values, one per robot in fleet order
       (busy, speed / fastest speed, remaining service / 100 s, row / P, col / Q, the
       service time of each queue's head task were this robot to take it / 100 s, and that
       time minus the quickest free robot's / 100 s; 0 where the queue is empty): G + F K.
       The head-task times are what `nearest` decides by and the paper's state cannot see.
Values are raw counts and scaled times; normalisation belongs to the agent (it is saved
with it; for per_robot it runs per global value and per robot feature, over robots).
"""

from __future__ import annotations

import numpy as np

from sim_warehouse import layout as travel
from sim_warehouse.config import Layout
from sim_warehouse.kinds import RETRIEVAL, STORAGE
from sim_warehouse.view import SlotView

OBSERVATIONS = ("paper", "rich", "per_robot")

#: per_robot: values before the robot blocks, and values per robot
PER_ROBOT_GLOBAL = 9
PER_ROBOT_FEATURES = 9


def observation_size(name: str, n_robots: int) -> int:
    if name == "paper":
        return 6 + n_robots
    if name == "rich":
        return 8 + 6 * n_robots
    if name == "per_robot":
        return PER_ROBOT_GLOBAL + PER_ROBOT_FEATURES * n_robots
    raise ValueError(f"observation: {name!r}: expected one of {', '.join(OBSERVATIONS)}")


def encode(name: str, view: SlotView, layout: Layout) -> np.ndarray:
    robots = view.robots
    busy = (~robots.free).astype(np.float32)
    paper = np.concatenate([view.queue_len, view.dispatched, view.arrivals, busy], axis=1)
    if name == "paper":
        return paper.astype(np.float32)
    if name not in OBSERVATIONS:
        observation_size(name, view.n_robots)  # raises with the known names
    fastest = robots.speed_mps.max(axis=1, keepdims=True)
    head_age = np.where(view.head_valid[:, :, 0], view.now_s - view.head_arrival_s[:, :, 0], 0.0)
    if name == "per_robot":
        return _per_robot(view, layout, busy, fastest, head_age)
    per_robot = np.stack([busy, robots.speed_mps / fastest, robots.remaining_s / 100.0,
                          robots.row / layout.P, robots.col / layout.Q],
                         axis=2).reshape(view.n, -1)
    return np.concatenate([paper, per_robot, head_age / 60.0], axis=1).astype(np.float32)


def _per_robot(view: SlotView, layout: Layout, busy: np.ndarray, fastest: np.ndarray,
               head_age: np.ndarray) -> np.ndarray:
    robots = view.robots
    n_free = robots.free.sum(axis=1, keepdims=True)
    glob = np.concatenate([view.queue_len, view.dispatched, view.arrivals, head_age / 60.0,
                           n_free], axis=1)
    # each robot's service time for each queue's head task (the engine's route model);
    # a busy robot's from where its task ends
    times, gaps = [], []
    for q, kind in enumerate((STORAGE, RETRIEVAL)):
        valid = view.head_valid[:, q, :1]
        length, _, _ = travel.route_m(layout, kind, robots.row, robots.col,
                                      view.head_row[:, q, :1], view.head_col[:, q, :1])
        t = np.where(valid, length / robots.speed_mps + robots.pick_place_s, 0.0)
        best = np.where(robots.free, t, np.inf).min(axis=1, keepdims=True)
        times.append(t)
        gaps.append(np.where(valid & np.isfinite(best), t - best, 0.0))
    blocks = np.stack([busy, robots.speed_mps / fastest, robots.remaining_s / 100.0,
                       robots.row / layout.P, robots.col / layout.Q, times[0] / 100.0,
                       times[1] / 100.0, gaps[0] / 100.0, gaps[1] / 100.0], axis=2)
    return np.concatenate([glob, blocks.reshape(view.n, -1)], axis=1).astype(np.float32)
