"""Recorded arrivals replayed through the engine (sim_warehouse.trace): the same tasks at
the same times, in the engine's own order and with its own ids."""

from __future__ import annotations

import numpy as np
import pytest

from sim_warehouse.config import load_preset
from sim_warehouse.engine import BatchEngine
from sim_warehouse.trace import ArrivalTrace
from sim_warehouse.view import action_mask
from wms_scheduler.policies import make_policy
from wms_scheduler.runner import run_policy

SLOTS = 400


def _poisson_trace(cfg, seed: int) -> ArrivalTrace:
    """The arrivals a Poisson engine drew, slot by slot, as a trace."""
    engine = BatchEngine([cfg], seed=seed)
    policy = make_policy("nearest", cfg.layout)
    rows = []
    view = engine.view()
    for t in range(SLOTS):
        ev = engine.step(policy(view, action_mask(view))).events
        rows += [(t, k, r, c, a - t * cfg.slot_s) for k, r, c, a in zip(
            ev.arrival_kind, ev.arrival_row, ev.arrival_col, ev.arrival_s)]
        view = engine.view()
    return ArrivalTrace.of(*zip(*rows), slots=SLOTS)


@pytest.mark.parametrize("name", ["nearest", "fcfs_fastest"])
def test_a_run_replayed_from_its_arrivals_is_the_same_run(name):
    cfg = load_preset("paper_heavy")[0]
    trace = _poisson_trace(cfg, seed=3)
    drawn, _ = run_policy([cfg], make_policy(name, cfg.layout), SLOTS, seed=3)
    # another engine seed: the arrivals come from the trace, not the stream
    replayed, _ = run_policy([cfg], make_policy(name, cfg.layout), SLOTS, seed=99, traces=[trace])
    for field in drawn._fields:
        np.testing.assert_array_equal(getattr(replayed, field), getattr(drawn, field), field)
    assert int(replayed.arrived[0]) == len(trace.slot) > 100


def test_a_trace_that_cannot_be_the_warehouses_is_refused_in_one_line():
    cfg = load_preset("paper")[0]
    good = dict(slot=[0, 1], kind=[1, 2], row=[1, 1], col=[1, 1], offset_s=[0.0, 1.0])
    for key, value, why in (("row", [1, cfg.layout.P + 1], "block row"),
                            ("kind", [1, 0], "kind"),
                            ("offset_s", [0.0, cfg.slot_s], "time within the slot")):
        trace = ArrivalTrace.of(**{**good, key: value}, slots=2)
        with pytest.raises(ValueError, match=why):
            BatchEngine([cfg], traces=[trace])
    with pytest.raises(ValueError, match="1 arrival traces for 2 warehouses"):
        BatchEngine(load_preset("paper")[:2], traces=[ArrivalTrace.of(**good, slots=2)])
