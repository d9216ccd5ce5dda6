"""The loop rules the service relies on (in process, a 20 km grid: seconds): duplicates
are retries only when every reading matches, a batch that does not move the state on sets
off no SoC-deviation re-plan, and a bad measurement's infeasible re-plan does not replace
a good plan."""

from __future__ import annotations

import dataclasses
import datetime as dt

import pytest

from strategist.config import PlannerSettings, load_event, load_vehicle
from strategist.controller.loop import MPCLoop
from strategist.controller.mpc import Strategist
from strategist.estimator.state import Measurement
from strategist.model.route import load_route
from telemetry import TelemetryRecord

T0 = dt.datetime(2025, 8, 24, 0, 0, tzinfo=dt.timezone.utc)  # 09:30 ACST, day 1


def test_a_record_differing_only_in_power_is_not_a_duplicate():
    base = dict(time=T0, speed_kmh=60.0, soc=0.9, distance_km=40.0, battery_power_w=900.0, array_power_w=700.0)
    for cls in (TelemetryRecord, Measurement):
        a = cls(**base)
        assert a.key() == cls(**base).key()  # a retry
        assert a.key() != cls(**{**base, "battery_power_w": 1200.0}).key()
        assert a.key() != cls(**{**base, "array_power_w": None}).key()


@pytest.fixture(scope="module")
def loop():
    event = load_event()
    # Re-plan on every deviation of 4 %, no minimum interval: only the batch decides.
    schedule = event.replan.model_copy(update={"soc_deviation": 0.04, "min_interval_min": 0.0})
    lp = MPCLoop(Strategist(event, load_vehicle(), load_route(), None, PlannerSettings(step_km=20.0)), schedule)
    out = lp.replan(None)
    assert out.accepted and out.plan.status == "optimal"
    return lp


def _deviating(loop, t: dt.datetime, km: float, power: float = 900.0) -> Measurement:
    planned = float(loop.plan.nodes.soc_at_km(km))
    return Measurement(time=t, speed_kmh=60.0, soc=round(planned - 0.1, 4), distance_km=km,
                       battery_power_w=power, array_power_w=700.0)


def test_batches_that_do_not_move_the_state_set_off_no_deviation_replan(loop):
    batch = [_deviating(loop, T0 + dt.timedelta(seconds=10 * k), 40.0 + 0.1 * k) for k in range(3)]
    first = loop.observe(batch, T0)
    assert any(str(r).startswith("soc-deviation") for r in first.reasons)  # the check can fire
    again = loop.observe(batch, T0 + dt.timedelta(minutes=30))  # a retried batch
    assert again.duplicates == 3 and not again.fresh and again.reasons == []
    late = [dataclasses.replace(m, battery_power_w=1100.0) for m in batch]  # new readings, old times
    seen = loop.observe(late, T0 + dt.timedelta(minutes=40))
    assert len(seen.fresh) == 3 and seen.reasons == []  # kept (not duplicates), but no re-plan


def test_one_low_reading_does_not_replace_a_good_plan(loop):
    """A SoC of 0.02 in one reading: no plan keeps the floor from there, and the recovery
    it sets off is not followed (one reading may be a glitch: docs/LEARNING.md)."""
    good = loop.plan
    loop.observe([Measurement(time=T0 + dt.timedelta(hours=1), speed_kmh=60.0, soc=0.02, distance_km=60.0)])
    out = loop.replan()
    assert out.result is not None and out.result.plan.status == "recovery"
    assert not out.accepted and out.plan is None and loop.plan is good
    assert out.failure.startswith("recovery")
    # With no good plan to keep, the least bad plan is followed (its status says so).
    loop.plan = None
    out = loop.replan()
    assert out.accepted and loop.plan.status == "recovery"
    loop.plan = good
