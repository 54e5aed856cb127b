"""Observation encoders: SlotView -> float32 vectors (N, D) for a learning agent.

paper: the state of section III-A, (Q_I, Q_O, I(t), O(t), Lambda_I(t+1), Lambda_O(t+1),
       busy flag of each robot): 6 + K values.
rich:  the paper state, then per robot (busy, speed / fastest speed, remaining service / 100 s,
       row / P, col / Q), then the age of each queue's head task in minutes: 8 + 6 K values.
Values are raw counts and seconds; normalisation belongs to the agent (it is saved with it).
"""

from __future__ import annotations

import numpy as np

from sim_warehouse.config import Layout

from .view import SlotView

OBSERVATIONS = ("paper", "rich")


def observation_size(name: str, n_robots: int) -> int:
    if name == "paper":
        return 6 + n_robots
    if name == "rich":
        return 8 + 6 * n_robots
    raise ValueError(f"observation: {name!r}: expected one of {', '.join(OBSERVATIONS)}")


def encode(name: str, view: SlotView, layout: Layout) -> np.ndarray:
    r = view.robots
    busy = (~r.free).astype(np.float32)
    paper = np.concatenate([view.queue_len, view.dispatched, view.arrivals, busy], axis=1)
    if name == "paper":
        return paper.astype(np.float32)
    if name != "rich":
        observation_size(name, view.n_robots)  # raises with the known names
    fastest = r.speed_mps.max(axis=1, keepdims=True)
    head_age = np.where(view.head_valid[:, :, 0], view.now_s - view.head_arrival_s[:, :, 0], 0.0)
    per_robot = np.stack([busy, r.speed_mps / fastest, r.remaining_s / 100.0,
                          r.row / layout.P, r.col / layout.Q], axis=2).reshape(view.n, -1)
    return np.concatenate([paper, per_robot, head_age / 60.0], axis=1).astype(np.float32)
