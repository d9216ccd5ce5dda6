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
from strategist.plan import Plan
from strategist.model.route import load_route


def _assert_good_plan(plan: Plan, vehicle):
    assert plan.status == "optimal", plan.message
    assert plan.solver.max_slack <= 1e-6
    assert 40.0 <= plan.driving_time_h <= 48.0
    f = plan.forward_check
    assert f.clock_error_pct <= FORWARD_CLOCK_TOL_PCT
    assert f.max_soc_error <= FORWARD_SOC_TOL
    # The independent simulation keeps the pack inside its bounds too (within the tolerance).
    assert f.min_soc >= vehicle.battery.soc_min - FORWARD_SOC_TOL
    # At least 1 % faster than the best constant cruise speed under the same constraints.
    assert plan.driving_time_h <= 0.99 * plan.baseline.driving_time_h
    soc = plan.nodes.soc
    assert soc.min() >= vehicle.battery.soc_min - 1e-6 and soc.max() <= vehicle.battery.soc_max + 1e-6
    speed = plan.nodes.speed_kmh
    assert np.all(speed <= plan.nodes.speed_limit_kmh + 1e-6)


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
    assert default_plan.totals.finish_time.endswith("+09:30")
    # The race clock counts control stops; driving time does not (MODEL.md 7a).
    t = default_plan.totals
    assert t.race_clock_h - t.driving_time_h == pytest.approx(9 * 0.5, abs=1e-6)
    assert t.average_speed_kmh == pytest.approx(3000.0 / t.driving_time_h, rel=1e-9)


def test_plan_json_round_trip_and_summary(default_plan, tmp_path):
    p = default_plan.save(tmp_path / "plan.json")
    back = Plan.load(p)
    assert back.to_dict() == json.loads(p.read_text())
    assert back.driving_time_h == default_plan.driving_time_h
    assert back.speed_at_km(1000.0) == default_plan.speed_at_km(1000.0)
    text = default_plan.summary()
    assert "Katherine" in text and "forward check" in text and "baseline" in text


def test_the_plan_is_typed_and_its_json_versioned(default_plan, tmp_path):
    """The plan's parts are typed (arrays by name, totals and stops as fields), its JSON
    carries a schema version: fields a newer writer added are ignored, a newer version is
    refused naming the field, and a file that is no plan is an InputError naming it."""
    from strategist.plan import PLAN_SCHEMA_VERSION, PlanNodes, PlanTotals
    from strategist.errors import InputError

    plan = default_plan
    assert isinstance(plan.nodes, PlanNodes) and isinstance(plan.totals, PlanTotals)
    assert len(plan.nodes.speed_kmh) == len(plan.nodes) == len(plan.segments) + 1
    d = plan.to_dict()
    assert d["schema_version"] == PLAN_SCHEMA_VERSION
    assert set(d["nodes"]) >= {"distance_km", "speed_kmh", "soc", "wall_time"}
    d["totals"]["added_by_a_newer_writer"] = 1.0
    d["nodes"]["another_column"] = [0.0] * len(plan.nodes)
    d["something_new"] = {"x": 1}
    back = Plan.from_dict(d)
    assert back.totals.driving_time_h == plan.totals.driving_time_h
    assert back.nodes.soc == pytest.approx(plan.nodes.soc, abs=0)
    newer = dict(d, schema_version=PLAN_SCHEMA_VERSION + 1)
    with pytest.raises(InputError, match="schema_version"):
        Plan.from_dict(newer)
    bad = tmp_path / "bad.json"
    bad.write_text(json.dumps({"status": "optimal"}))
    with pytest.raises(InputError, match="bad.json"):
        Plan.load(bad)


def test_advice_reads_the_plan_at_the_cars_place(default_plan):
    """advice(km): the speed and limit of the segment there, the plan's SoC there
    (between its nodes), the first control stop not yet behind, the camp of that date."""
    plan = default_plan
    seg, nodes = plan.segments, plan.nodes
    i = len(seg) // 3
    km = 0.5 * (seg.start_km[i] + seg.end_km[i])
    a = plan.advice(km, plan.camps[1].date)
    assert a["target_speed_kmh"] == seg.mean_speed_kmh[i] and a["speed_limit_kmh"] == seg.speed_limit_kmh[i]
    lo, hi = sorted((nodes.soc[i], nodes.soc[i + 1]))
    assert lo <= a["planned_soc"] <= hi
    ahead = [s for s in plan.control_stops if s.km >= km]
    assert a["next_stop"]["name"] == ahead[0].name and a["next_stop"]["km"] >= km
    assert a["camp_today"]["km"] == plan.camps[1].km
    assert plan.advice(km, "1999-01-01")["camp_today"] is None
    assert plan.advice()["distance_km"] == plan.start.km


def test_forward_check_reports_the_power_limits(default_plan):
    """The forward simulation's distances over the motor's peak power and held back by
    the pack reach the plan's JSON (the seed car on clear sky hits neither)."""
    f = default_plan.forward_check
    assert f.power_limit_exceeded_m == 0.0 and f.battery_limited_m == 0.0
    for check in (default_plan.summary_json()["forward_check"], json.loads(default_plan.to_json())["forward_check"]):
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
    assert plan.totals.distance_km == pytest.approx(route.length_m / 1000.0)


@pytest.mark.slow
def test_grid_refinement_3km_vs_1km(default_plan, defaults):
    event, vehicle, route = defaults
    fine = plan_race(event, vehicle, route, settings=PlannerSettings(step_km=1.0), baseline=False)
    assert fine.status == "optimal"
    assert fine.driving_time_h == pytest.approx(default_plan.driving_time_h, rel=0.01)
    assert fine.forward_check.max_soc_error <= FORWARD_SOC_TOL


def test_a_race_without_the_energy_to_finish_is_refused_before_ipopt(defaults):
    """Four days late with the same last day: the speed limits would finish in time, the
    energy cannot. Refused by the pre-check (nothing solved: IPOPT ran 1000 iterations on
    it before), naming the driving hours left and the average speed they need, each
    checked here against the calendar by hand."""
    import datetime as dt
    import re

    event, vehicle, route = defaults
    late = event.model_copy(update={"start": event.start + dt.timedelta(days=4)})
    plan = plan_race(late, vehicle, route, None, PlannerSettings(step_km=10.0), baseline=False, check=False)
    assert plan.status == "infeasible" and plan.solver.iterations is None, plan.message
    # Driving windows from the (late) start to the last day's close, by hand.
    open_h = event.driving_window.open.hour + event.driving_window.open.minute / 60.0
    close_h = event.driving_window.close.hour + event.driving_window.close.minute / 60.0
    start = late.start
    days = (late.last_day - start.date()).days
    windows_h = (close_h - (start.hour + start.minute / 60.0)) + days * (close_h - open_h)
    got = float(re.search(r"([\d.]+) h of driving windows remain", plan.message).group(1))
    assert got == pytest.approx(windows_h, abs=0.05)
    # The average it needs is at least the distance over those hours (the stops take more).
    need = float(re.search(r"needs at least ([\d.]+) km/h", plan.message).group(1))
    left_km = float(re.search(r"the (\d+) km left", plan.message).group(1))
    assert left_km > 2900.0 and need >= left_km / windows_h - 0.5
    assert "kWh short" in plan.message and "below the floor" in plan.message


def test_a_replan_on_arrival_at_a_control_stop_keeps_the_plan(defaults):
    """Bellman at a control stop: re-planned from the plan's own arrival there (a standing
    start, the stop still to serve), the plan finishes when the plan through the stop does;
    the stop's stop-and-go loss is the restart (before, a standing start on top charged
    it twice: 17-24 s later at each stop). The forward run agrees: from rest or rolling,
    a stop at the start is charged once."""
    from strategist.controller.mpc import Strategist
    from strategist.nlp.ocp import InitialState
    from strategist.simulator.forward import simulate_profile

    event, vehicle, route = defaults
    st = Strategist(event, vehicle, route, None, PlannerSettings(step_km=10.0), check=False)
    res = st.replan(None)
    ocp, sol, p = st.nlp, res.solution, st.problem
    r = sol.rollout
    for k in p.grid.stop_nodes[:2]:
        k = int(k)
        for from_rest in (True, False):
            at = InitialState(clock_s=float(r.clock_s[k]), soc=float(r.soc[k]), node=k, speed_ms=float(r.speed_ms[k]),
                              from_rest=from_rest)
            again = ocp.replan_warm(at, sol)
            assert again.status == "optimal"
            assert again.rollout.clock_s[-1] == pytest.approx(r.clock_s[-1], abs=1.0)
            assert again.rollout.soc[k + 1] == pytest.approx(r.soc[k + 1], abs=1e-3)  # a restart is ~0.005
        runs = [simulate_profile(p.route, p.grid, p.calendar, p.weather, p.vehicle, r.speed_ms, start_node=k,
                                 start_clock_s=float(r.clock_s[k]), start_soc=float(r.soc[k]), from_rest=fr)
                for fr in (True, False)]
        np.testing.assert_allclose(runs[0].soc, runs[1].soc, atol=1e-12)


def test_the_simulated_car_at_a_control_stop_shows_its_braking_and_restart(defaults):
    """The simulated car's telemetry at a stop: the braking's regeneration in its SoC on
    arrival, the restart drawn after the departure (the forward run lumps both into the
    stop): a loop that re-plans at the stop measures the one and plans the other."""
    from strategist.model.problem import prepare
    from strategist.model.vehicle import usable_energy_j
    from strategist.simulator.car import truth_samples
    from strategist.simulator.forward import simulate_profile

    event, vehicle, route = defaults
    p = prepare(event, vehicle, route, None, PlannerSettings(step_km=10.0))
    v = np.minimum(p.grid.node_limit_ms, 70.0 / 3.6)
    fwd = simulate_profile(p.route, p.grid, p.calendar, p.weather, p.vehicle, v, start_soc=p.start_soc)
    samples = list(truth_samples(fwd, p.route, p.calendar, p.weather, vehicle, period_s=10.0, night_period_s=600.0,
                                 start_clock_s=0.0))
    st = fwd.stops[0]
    at = [s for s in samples if s.phase == "stop" and s.ref == 0]
    kinetic = 0.5 * vehicle.body.mass_kg * float(fwd.speed_ms[st.point]) ** 2 / usable_energy_j(vehicle)
    assert kinetic > 0.003
    charge_per_s = (st.soc_departure - st.soc_arrival + kinetic * (1 / vehicle.motor.efficiency
                                                                    - vehicle.motor.regen_efficiency)) / 1800.0
    assert at[0].soc == pytest.approx(st.soc_arrival + kinetic * vehicle.motor.regen_efficiency, abs=12 * charge_per_s)
    assert at[-1].soc == pytest.approx(st.soc_departure + kinetic / vehicle.motor.efficiency, abs=12 * charge_per_s)
