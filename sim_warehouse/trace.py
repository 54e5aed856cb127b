"""Recorded arrivals: a warehouse's tasks as they came, replayed instead of Poisson draws.

What-if on real logs (`./wms evaluate --trace BAG`): the engine takes slot t's arrivals
from an ArrivalTrace rather than its random stream, so another policy meets exactly the
recorded day. The trace holds, for each task, the slot it arrived in, its kind, its block
and its time within the slot, in the engine's own order (kind, then time, within a slot),
so the replayed tasks get the recorded ids.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

from .config import WarehouseConfig
from .kinds import RETRIEVAL, STORAGE


class ArrivalTrace(NamedTuple):
    slot: np.ndarray        # (n,) int64, non-decreasing
    kind: np.ndarray        # (n,) int8, STORAGE or RETRIEVAL
    row: np.ndarray         # (n,) int16, 1..P
    col: np.ndarray         # (n,) int16, 1..Q
    offset_s: np.ndarray    # (n,) float64, time within the slot, [0, slot_s)
    slots: int              # slots the trace covers (no arrivals after it)

    @classmethod
    def of(cls, slot, kind, row, col, offset_s, slots: int) -> ArrivalTrace:
        """A trace in the engine's order (slot, kind, time within the slot)."""
        slot, kind = np.asarray(slot, np.int64), np.asarray(kind, np.int8)
        row, col = np.asarray(row, np.int16), np.asarray(col, np.int16)
        offset_s = np.asarray(offset_s, np.float64)
        order = np.lexsort((offset_s, kind, slot))
        return cls(slot[order], kind[order], row[order], col[order], offset_s[order],
                   int(slots))

    def check(self, cfg: WarehouseConfig) -> None:
        """ValueError of one line if the trace cannot be this warehouse's."""
        lay = cfg.layout
        bad = [(name, ok) for name, ok in (
            ("slot", bool(np.all((self.slot >= 0) & (self.slot < self.slots)))),
            ("kind", bool(np.all(np.isin(self.kind, (STORAGE, RETRIEVAL))))),
            ("block row", bool(np.all((self.row >= 1) & (self.row <= lay.P)))),
            ("block column", bool(np.all((self.col >= 1) & (self.col <= lay.Q)))),
            ("time within the slot", bool(np.all((self.offset_s >= 0)
                                                 & (self.offset_s < cfg.slot_s)))),
        ) if not ok]
        if bad:
            raise ValueError(f"arrival trace for {cfg.name}: {bad[0][0]} out of range for "
                             f"its layout ({lay.P} x {lay.Q} blocks, slot {cfg.slot_s} s)")

    def at(self, t: int) -> slice:
        """The tasks that arrive during slot t."""
        lo, hi = np.searchsorted(self.slot, [t, t + 1])
        return slice(int(lo), int(hi))
