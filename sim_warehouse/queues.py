"""The two FCFS task queues (storage, retrieval) of N warehouses at once, owned by the engine.

Q = Q_I + Q_O evolves by paper eq 10,
    Q(t+1) = [Q(t) - I(t) - O(t)]^+ + Lambda_I(t+1) + Lambda_O(t+1),
where we read I(t), O(t) as the storage and retrieval tasks taken from the queues at
slot t: Q counts tasks waiting for a robot, the quantity eq 7 bounds. The engine keeps
the true queues with this class and the WMS node keeps its mirror of them with it too,
so both dispatch by the same rule.

Over-assignment rule: when more free robots ask for a kind than there are waiting tasks
of that kind, requests are granted in fleet order (robot 0 first); the rest stay idle.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

from .kinds import IDLE, RETRIEVAL, STORAGE


class Dispatch(NamedTuple):
    """What one slot's decision took from the queues; arrays are (N, K), per robot."""

    kind: np.ndarray          # granted IDLE/STORAGE/RETRIEVAL
    task_id: np.ndarray       # 0 where idle
    row: np.ndarray
    col: np.ndarray
    arrival_s: np.ndarray
    refused: np.ndarray       # (N,) requests not granted: robot busy or queue empty

    @property
    def counts(self) -> np.ndarray:
        """(N, 2): I(t) and O(t), the storage and retrieval tasks dispatched."""
        return np.stack([(self.kind == STORAGE).sum(1), (self.kind == RETRIEVAL).sum(1)], axis=1)


class QueueHeads(NamedTuple):
    """The first `depth` waiting tasks of every queue; arrays are (N, 2, depth), queue 0
    storage and 1 retrieval. Entries past a queue's length are invalid: zero, arrival_s inf."""

    task_id: np.ndarray
    row: np.ndarray
    col: np.ndarray
    arrival_s: np.ndarray
    valid: np.ndarray         # bool: a waiting task at this depth


class TaskQueues:
    """Ring buffers of waiting tasks, shape (N, 2 kinds, capacity); grows when full."""

    def __init__(self, n: int, capacity: int = 64):
        self.n = n
        self._alloc(capacity)
        self.head = np.zeros((n, 2), np.int64)  # absolute positions; length = tail - head
        self.tail = np.zeros((n, 2), np.int64)

    def _alloc(self, capacity: int):
        self.capacity = capacity
        shape = (self.n, 2, capacity)
        self.task_id: np.ndarray = np.zeros(shape, np.int64)
        self.row: np.ndarray = np.zeros(shape, np.int16)
        self.col: np.ndarray = np.zeros(shape, np.int16)
        self.arrival_s: np.ndarray = np.zeros(shape, np.float64)

    @property
    def length(self) -> np.ndarray:
        """(N, 2) waiting tasks: Q_I, Q_O."""
        return self.tail - self.head

    def _grow(self, needed: int):
        capacity = self.capacity
        while capacity < needed:
            capacity *= 2
        old = (self.task_id, self.row, self.col, self.arrival_s)
        old_capacity = self.capacity
        pos = self.head[..., None] + np.arange(old_capacity)  # (N, 2, old capacity)
        self._alloc(capacity)
        for new, src in zip((self.task_id, self.row, self.col, self.arrival_s), old):
            new[..., : old_capacity] = np.take_along_axis(src, pos % old_capacity, axis=2)
        self.tail = self.tail - self.head
        self.head = np.zeros_like(self.head)

    def push(self, env, task_id, kind, row, col, arrival_s):
        """Append tasks; for one (env, kind) they must come in arrival order."""
        env = np.asarray(env, np.int64)
        if env.size == 0:
            return
        q = np.asarray(kind, np.int64) - 1
        counts = np.zeros((self.n, 2), np.int64)
        np.add.at(counts, (env, q), 1)
        needed = int((self.length + counts).max())
        if needed > self.capacity:
            self._grow(needed)
        # rank of each task among the new tasks of its own queue, in the order given
        group = env * 2 + q
        order = np.argsort(group, kind="stable")
        sorted_group = group[order]
        first = np.searchsorted(sorted_group, sorted_group, side="left")
        rank = np.empty_like(order)
        rank[order] = np.arange(order.size) - first
        slot = (self.tail[env, q] + rank) % self.capacity
        self.task_id[env, q, slot] = task_id
        self.row[env, q, slot] = row
        self.col[env, q, slot] = col
        self.arrival_s[env, q, slot] = arrival_s
        self.tail += counts

    def peek(self, depth: int) -> QueueHeads:
        """The first `depth` waiting tasks of every queue, each array (N, 2, depth)."""
        pos = self.head[..., None] + np.arange(depth)
        valid = pos < self.tail[..., None]
        idx = pos % self.capacity
        take = lambda a: np.take_along_axis(a, idx, axis=2)  # noqa: E731
        arrival = np.where(valid, take(self.arrival_s), np.inf)
        return QueueHeads(np.where(valid, take(self.task_id), 0),
                          np.where(valid, take(self.row), 0),
                          np.where(valid, take(self.col), 0), arrival, valid)

    def dispatch(self, actions: np.ndarray, free: np.ndarray) -> Dispatch:
        """Give each free robot asking for a kind the next task of that kind (FCFS).

        actions: (N, K) IDLE/STORAGE/RETRIEVAL requests; free: (N, K) bool.
        Only the granted robots are gathered (a few per slot of N x K): at N = 1024 the
        dense gathers were most of a slot's cost.
        """
        actions = np.asarray(actions)
        want = np.where(free, actions, IDLE)
        length = self.length
        # a robot asking for kind k is granted if fewer robots before it asked for k
        # than k's queue holds; its rank among them picks its task
        rank = np.zeros(want.shape, np.int64)
        granted = np.zeros(want.shape, bool)
        for i, k in enumerate((STORAGE, RETRIEVAL)):
            is_kind = want == k
            r = np.cumsum(is_kind, axis=1) - 1
            ok = is_kind & (r < length[:, i : i + 1])
            np.copyto(rank, r, where=ok)
            granted |= ok
        env, robot = np.nonzero(granted)
        kind_g = want[env, robot]
        q = kind_g.astype(np.int64) - 1
        slot = (self.head[env, q] + rank[env, robot]) % self.capacity
        kind = np.zeros(want.shape, np.int8)
        kind[env, robot] = kind_g

        def pick(a: np.ndarray, dtype) -> np.ndarray:
            out = np.zeros(want.shape, dtype)
            out[env, robot] = a[env, q, slot]
            return out

        result = Dispatch(kind=kind, task_id=pick(self.task_id, np.int64),
                          row=pick(self.row, np.int16), col=pick(self.col, np.int16),
                          arrival_s=pick(self.arrival_s, np.float64),
                          refused=((actions != IDLE) & ~granted).sum(1))
        np.add.at(self.head, (env, q), 1)
        return result
