"""Full-race plans: optimal, checked by forward simulation, better than a constant
speed, stable under grid refinement, on the embedded defaults and the real 2017 route."""

from __future__ import annotations

import json

import numpy as np
import pandas as pd
import pytest

from strategist.config import PlannerSettings
from strategist.controller.mpc import plan_race
from strategist.controller.pipeline import FORWARD_CLOCK_TOL_PCT, FORWARD_SOC_TOL
from strategist.controller.plan import Plan
from strategist.model.route import load_route


def _assert_good_plan(plan: Plan, vehicle):
    assert plan.status == "optimal", plan.message
    assert plan.solver["max_slack"] <= 1e-6
    assert 40.0 <= plan.driving_time_h <= 48.0
    f = plan.forward_check
    assert f["clock_error_pct"] <= FORWARD_CLOCK_TOL_PCT
    assert f["max_soc_error"] <= FORWARD_SOC_TOL
    # The independent simulation keeps the pack inside its bounds too (within the tolerance).
    assert f["min_soc"] >= vehicle.battery.soc_min - FORWARD_SOC_TOL
    # At least 1 % faster than the best constant cruise speed under the same constraints.
    assert plan.driving_time_h <= 0.99 * plan.baseline["driving_time_h"]
    soc = plan.node_array("soc")
    assert soc.min() >= vehicle.battery.soc_min - 1e-6 and soc.max() <= vehicle.battery.soc_max + 1e-6
    speed = plan.node_array("speed_kmh")
    assert np.all(speed <= plan.node_array("speed_limit_kmh") + 1e-6)


def test_default_plan(default_plan, defaults):
    event, vehicle, _ = defaults
    _assert_good_plan(default_plan, vehicle)
    # Stops: all nine, in order, each inside a driving window.
    stops = default_plan.control_stops
    assert [s.name for s in stops] == [s.name for s in event.control_stops]
    arrivals = pd.to_datetime([s.arrival for s in stops], format="ISO8601")
    assert arrivals.is_monotonic_increasing
    assert all(pd.Timestamp("08:00").time() <= a.time() <= pd.Timestamp("17:00").time() for a in arrivals)
    # Camps: one per night before the finish, SoC rises overnight.
    camps = default_plan.camps
    assert [c.day for c in camps] == list(range(1, len(camps) + 1))
    assert all(c.soc_morning > c.soc for c in camps)
    # Times are ISO 8601 with the event's offset.
    assert default_plan.totals["finish_time"].endswith("+09:30")
    # The race clock counts control stops; driving time does not (MODEL.md 7a).
    t = default_plan.totals
    assert t["race_clock_h"] - t["driving_time_h"] == pytest.approx(9 * 0.5, abs=1e-6)
    assert t["average_speed_kmh"] == pytest.approx(3000.0 / t["driving_time_h"], rel=1e-9)


def test_plan_json_round_trip_and_summary(default_plan, tmp_path):
    p = default_plan.save(tmp_path / "plan.json")
    back = Plan.load(p)
    assert back.to_dict() == json.loads(p.read_text())
    assert back.driving_time_h == default_plan.driving_time_h
    assert back.speed_at_km(1000.0) == default_plan.speed_at_km(1000.0)
    text = default_plan.summary()
    assert "Katherine" in text and "forward check" in text and "baseline" in text


def test_forward_check_reports_the_power_limits(default_plan):
    """The forward simulation's distances over the motor's peak power and held back by
    the pack reach the plan's JSON (the seed car on clear sky hits neither)."""
    for check in (default_plan.forward_check, default_plan.summary_json()["forward_check"],
                  json.loads(default_plan.to_json())["forward_check"]):
        assert check["power_limit_exceeded_m"] == 0.0 and check["battery_limited_m"] == 0.0


def test_plot_is_written(default_plan, tmp_path):
    from strategist.plot import plot_plan

    out = plot_plan(default_plan, tmp_path / "plan.png")
    data = out.read_bytes()
    assert data[:8] == b"\x89PNG\r\n\x1a\n" and len(data) > 50_000


def test_real_2017_route(route_2017_path, defaults):
    event, vehicle, _ = defaults
    route = load_route(route_2017_path)
    plan = plan_race(event, vehicle, route)
    _assert_good_plan(plan, vehicle)
    # The finish is the route's end (the event sets none).
    assert plan.totals["distance_km"] == pytest.approx(route.length_m / 1000.0)


@pytest.mark.slow
def test_grid_refinement_3km_vs_1km(default_plan, defaults):
    event, vehicle, route = defaults
    fine = plan_race(event, vehicle, route, settings=PlannerSettings(step_km=1.0), baseline=False)
    assert fine.status == "optimal"
    assert fine.driving_time_h == pytest.approx(default_plan.driving_time_h, rel=0.01)
    assert fine.forward_check["max_soc_error"] <= FORWARD_SOC_TOL
