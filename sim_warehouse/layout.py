"""Travel in the warehouse of Fig. 2: shortest paths of paper eqs 2 and 4.

A place is a (row, col) pair: a block of racks (i, j) with i in 1..P and j in 1..Q,
or the stations' corner (0, 0). The picking and the delivery station stand at that
corner side by side, so eq 2 gives the path between either station and a block and
the path between the two stations is 0.

A task's route starts where its robot stands:
  storage:   robot -> picking station -> item's block      (the robot ends at the block)
  retrieval: robot -> item's block -> delivery station     (the robot ends at the stations)
"""

from __future__ import annotations

import numpy as np

from .config import Layout
from .kinds import RETRIEVAL, STORAGE


def station_to_block_m(layout: Layout, i, j):
    """Eq 2: d_ij = i (R l_s + a) + j (S w_s + a) + a."""
    return i * layout.row_pitch_m + j * layout.col_pitch_m + layout.aisle_m


def block_to_block_m(layout: Layout, i, j, i2, j2):
    """Eq 4: |i - i'| (R l_s + a) + |j - j'| (S w_s + a)."""
    return np.abs(i - i2) * layout.row_pitch_m + np.abs(j - j2) * layout.col_pitch_m


def distance_m(layout: Layout, i, j, i2, j2):
    """Shortest path between two places (row 0 = the stations' corner); broadcasts."""
    i, j, i2, j2 = (np.asarray(x) for x in (i, j, i2, j2))
    at_station, to_station = i == 0, i2 == 0
    d = block_to_block_m(layout, i, j, i2, j2)
    d = np.where(at_station & ~to_station, station_to_block_m(layout, i2, j2), d)
    d = np.where(~at_station & to_station, station_to_block_m(layout, i, j), d)
    return np.where(at_station & to_station, 0.0, d)


def route_m(layout: Layout, kind, pos_i, pos_j, item_i, item_j):
    """Route length of a task of `kind` for a robot at (pos_i, pos_j); broadcasts.

    Returns (length_m, end_i, end_j).
    """
    kind = np.asarray(kind)
    leg_item = station_to_block_m(layout, item_i, item_j)
    storage = distance_m(layout, pos_i, pos_j, 0, 0) + leg_item
    retrieval = distance_m(layout, pos_i, pos_j, item_i, item_j) + leg_item
    is_storage = kind == STORAGE
    length = np.where(is_storage, storage, retrieval)
    end_i = np.where(is_storage, item_i, 0)
    end_j = np.where(is_storage, item_j, 0)
    return length, end_i, end_j


# Expectations over uniform item locations --------------------------------------
def blocks(layout: Layout) -> tuple[np.ndarray, np.ndarray]:
    """All P*Q blocks as flat (i, j) arrays, 1-based."""
    i, j = np.meshgrid(np.arange(1, layout.P + 1), np.arange(1, layout.Q + 1), indexing="ij")
    return i.ravel(), j.ravel()


def mean_station_to_block_m(layout: Layout) -> float:
    """Eq 3 in closed form: (P+1)/2 (R l_s + a) + (Q+1)/2 (S w_s + a) + a."""
    return ((layout.P + 1) / 2 * layout.row_pitch_m + (layout.Q + 1) / 2 * layout.col_pitch_m
            + layout.aisle_m)


def mean_block_to_block_eq5_m(layout: Layout) -> float:
    """Eq 5, the paper's approximation: P/2 (R l_s + a) + Q/2 (S w_s + a)."""
    return layout.P / 2 * layout.row_pitch_m + layout.Q / 2 * layout.col_pitch_m


def mean_block_to_block_m(layout: Layout) -> float:
    """Exact mean of eq 4 for two independent uniform blocks.

    E|i - i'| = (n^2 - 1) / (3 n) for i, i' uniform on 1..n, so eq 5's n/2 overstates it.
    """
    def mean_abs(n):
        return (n * n - 1) / (3 * n)

    return mean_abs(layout.P) * layout.row_pitch_m + mean_abs(layout.Q) * layout.col_pitch_m


def mean_route_by_start_m(layout: Layout) -> dict[tuple[str, int], float]:
    """Exact mean route per (where the robot starts, task kind), items uniform.

    Keys: ("station" | "block", STORAGE | RETRIEVAL). "block" means a uniform block
    independent of the item's, which is where a storage task leaves a robot.
    """
    d2 = mean_station_to_block_m(layout)
    d4 = mean_block_to_block_m(layout)
    return {
        ("station", STORAGE): d2,
        ("station", RETRIEVAL): 2 * d2,
        ("block", STORAGE): 2 * d2,
        ("block", RETRIEVAL): d4 + d2,
    }


def mean_route_m(layout: Layout, storage_fraction: float) -> float:
    """Long-run mean route of a robot whose tasks are storage with prob. p, i.i.d.

    After a storage task the robot stands at a uniform block, after a retrieval at
    the stations, so it starts a task at a block with probability p.
    """
    p = storage_fraction
    m = mean_route_by_start_m(layout)
    at_station = (1 - p) * (p * m["station", STORAGE] + (1 - p) * m["station", RETRIEVAL])
    at_block = p * (p * m["block", STORAGE] + (1 - p) * m["block", RETRIEVAL])
    return at_station + at_block
