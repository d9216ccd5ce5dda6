"""Real races (issue 9): the October season, full packs, uneven weather, honest exits.

Full-race solves (slow). A representative subset of the season sweep runs here; the whole
sweep is ``benchmarks/season_bench.py``. Every check compares the plan with an
independent forward simulation of its speeds (pvlib at every 100 m step, the car parked
where each day ends, curtailment when the pack is full), never with numbers the planner
printed.
"""

from __future__ import annotations

import json

import numpy as np
import pandas as pd
import pytest

from forecast_fixtures import cloud_field_truth, event_window, route_sites, solcast_multisite, write_json
from strategist.config import PlannerSettings, default_config, load_event
from strategist.controller.mpc import plan_race
from strategist.controller.pipeline import FORWARD_MIN_SOC_TOL, FORWARD_SOC_TOL
from strategist.model.forecast import read_forecast
from strategist.model.route import load_route

pytestmark = pytest.mark.slow

EVENTS = default_config("event").parent


def event(year: int):
    return load_event(EVENTS / f"bwsc-{year}.toml")


def assert_checked(plan, vehicle):
    """Optimal, and the forward simulation of its speeds agrees (clock, SoC, floor)."""
    fc = plan.forward_check
    assert plan.status == "optimal", plan.message
    assert fc.passed, fc.failures
    assert fc.clock_error_pct <= 0.5
    assert fc.max_soc_error <= FORWARD_SOC_TOL
    # The simulated car's lowest SoC, every 100 m (the NLP's minimum holds at its nodes
    # and at a camp inside a segment).
    assert fc.min_soc >= vehicle.battery.soc_min - FORWARD_MIN_SOC_TOL


@pytest.fixture(scope="module")
def october_clear(defaults):
    """BWSC 2023 (22-29 Oct), clear sky: the overnight and stop charge overfill the pack."""
    _, vehicle, route = defaults
    return plan_race(event(2023), vehicle, route), vehicle


def test_october_clear_sky_is_optimal_and_checked(october_clear):
    plan, vehicle = october_clear
    assert_checked(plan, vehicle)


def test_full_pack_curtails_as_the_car_does(october_clear):
    """The NLP spills what a full pack cannot take; the forward simulation (which caps the
    pack step by step) spills the same within 5 %."""
    plan, _ = october_clear
    spilled = plan.totals.energy_curtailed_j
    simulated = plan.forward_check.curtailed_j
    assert simulated > 3e5, "October clear sky should fill the pack overnight"
    assert abs(spilled - simulated) <= 0.05 * simulated
    # Per day: where the plan spills, the simulated car spills on the same date.
    assert set(plan.totals.curtailed_by_day_j) & set(plan.forward_check.curtailed_by_day_j)


def late_october(base, start: str = "2025-10-26"):
    begin = pd.Timestamp(start)
    return base.model_copy(update={"start": begin.replace(hour=8, minute=30).to_pydatetime(),
                                   "last_day": (begin + pd.Timedelta(days=7)).date()})


def test_the_minimum_at_a_camp_is_the_cars(defaults):
    """Late October a full pack spills most nights. Wherever the nodes fall around a camp
    (constant speeds put them at every offset, some inside the night's near-steps), the
    NLP's SoC minimum at the camp is the SoC the forward-simulated car has there: no false
    dip (a spill counted before the segment that holds the camp once showed 0.21 SoC too
    little) and nothing optimistic. Measured against the simulation's SoC at the camp,
    less the offset the NLP's own SoC already has at the node before it (a constant speed
    is no optimum, and its SoC drifts a little with full packs by day)."""
    from strategist.controller.mpc import Strategist
    from strategist.nlp.ocp import InitialState
    from strategist.nlp.segment import ROW
    from strategist.simulator.forward import simulate_profile

    base, vehicle, route = defaults
    st = Strategist(late_october(base), vehicle, route, settings=PlannerSettings(step_km=3.0))
    st._ensure_ocp()
    ocp, p = st._ocp, st.problem
    initial = InitialState(soc=p.start_soc)
    setup = ocp.setup(initial, camp_step=1.0)
    spilled = 0
    for kmh in (63.0, 66.0, 69.0, 72.0, 75.0):  # none runs the pack down to its floor
        v = np.minimum(p.grid.node_limit_ms, kmh / 3.6)
        rollout = ocp.rollout_speeds(v, initial)
        res = ocp.evaluate(ocp.pack(rollout), setup)[0]
        minimum = res[ROW["soc_min"]]  # the minimum's point of each segment (arrival, or at its camp)
        fwd = simulate_profile(p.route, p.grid, p.calendar, p.weather, vehicle, v, start_soc=initial.soc)
        assert fwd.min_soc > vehicle.battery.soc_min - 0.05
        for camp in fwd.camps:
            seg = int(np.searchsorted(p.grid.node_m, camp.distance_m)) - 1
            offset = rollout.soc[seg] - fwd.node_soc[seg]
            spilled += camp.soc_evening + camp.energy_j / vehicle.battery.energy_j > vehicle.battery.soc_max
            around = minimum[seg - 1: seg + 2]
            # The binding one of the segments around the camp is the camp's SoC ...
            assert around.min() <= camp.soc_evening + offset + 0.006, (kmh, camp.distance_m)
            # ... and none of them dips below what the car has in it.
            for k, value in zip(range(seg - 1, seg + 2), around):
                inside = (fwd.distance_m >= p.grid.node_m[k]) & (fwd.distance_m <= p.grid.node_m[k + 1])
                lowest = min(fwd.soc[inside].min(), camp.soc_evening) if k == seg else fwd.soc[inside].min()
                assert value >= lowest + offset - 0.006, (kmh, camp.distance_m, k)
    assert spilled >= 5, "late October should fill the pack at most camps"


@pytest.mark.parametrize("start", ["2025-08-10", "2025-09-28", "2025-10-26"])
def test_season_clear_sky_embedded_route(defaults, start):
    """More weeks of the season sweep (August, late September and the last, late October
    start: full packs every night)."""
    base, vehicle, route = defaults
    begin = pd.Timestamp(start)
    ev = base.model_copy(update={"start": begin.replace(hour=8, minute=30).to_pydatetime(),
                                 "last_day": (begin + pd.Timedelta(days=7)).date()})
    assert_checked(plan_race(ev, vehicle, route), vehicle)


def test_october_2017_on_the_surveyed_route(defaults, route_2017_path, stops_2017_path):
    """BWSC 2017 dates on the real 2017 survey with its control stops (placed by
    coordinates; its last place, Adelaide, is the timed finish)."""
    from strategist.iotools.places import read_places
    from strategist.model.matching import event_with_places

    _, vehicle, _ = defaults
    route = load_route(route_2017_path)
    ev = event_with_places(event(2017), route, read_places(stops_2017_path), str(stops_2017_path))
    assert len(ev.control_stops) == 9
    assert_checked(plan_race(ev, vehicle, route), vehicle)


@pytest.mark.parametrize("seed", [3])
def test_august_uneven_weather(defaults, tmp_path, seed):
    """A half-hourly cloud field (clearness 0.3-1 by latitude band and half hour, seeded),
    measured as a Solcast multi-site forecast: plan and forward simulation agree."""
    base, vehicle, route = defaults
    truth = cloud_field_truth(seed, "2025-08-24", 8)
    start, end = event_window("2025-08-24", "2025-08-31")
    path = write_json(tmp_path / "clouds.json", solcast_multisite(truth, route_sites(route, 150.0), start, end))
    assert_checked(plan_race(base, vehicle, route, read_forecast(path)), vehicle)


def test_a_warm_replan_keeps_the_polish(defaults, tmp_path):
    """October under clouds the car finishes with charge to spare, so its plan is
    polished (a small reward for the SoC left). A warm re-plan a third of the way in,
    the SoC 0.02 below the plan's, keeps that reward in its one solve (no second,
    polishing solve) and is checked like the first."""
    from strategist.controller.mpc import Strategist
    from strategist.estimator.state import RaceState

    _, vehicle, route = defaults
    truth = cloud_field_truth(1, "2023-10-22", 8)
    start, end = event_window("2023-10-22", "2023-10-29")
    path = write_json(tmp_path / "clouds.json", solcast_multisite(truth, route_sites(route, 150.0), start, end))
    st = Strategist(event(2023), vehicle, route, read_forecast(path), PlannerSettings(step_km=3.0))
    first = st.replan()
    assert first.plan.status == "optimal" and first.solution.soc_reward > 0, first.plan.message
    r, k = first.solution.rollout, st.problem.grid.n_segments // 3
    state = RaceState(time=st.problem.calendar.wall_time(r.clock_s[k : k + 1])[0], distance_m=float(st.problem.grid.node_m[k]),
                      soc=float(r.soc[k]) - 0.02, speed_ms=float(r.speed_ms[k]))
    again = st.replan(state)
    assert again.warm and again.solution.soc_reward == first.solution.soc_reward
    assert again.solution.iterations == again.solution.stats["iter_count"]  # one solve
    assert again.plan.status == "optimal" and again.plan.forward_check.passed, again.plan.message


def test_a_failed_forward_check_is_not_optimal(defaults, monkeypatch, tmp_path, capsys):
    """A plan whose forward check fails gets status check_failed and exit code 5 (here
    forced by a tolerance no plan can meet), with where and by how much."""
    import strategist.controller.pipeline as planner
    from strategist.cli import main

    monkeypatch.setattr(planner, "FORWARD_SOC_TOL", 1e-9)
    out = tmp_path / "plan.json"
    code = main(["plan", "--json", "--quiet", "--step-km", "6", "--out", str(out)])
    assert code == 5
    summary = json.loads(capsys.readouterr().out)
    assert summary["status"] == "check_failed"
    saved = json.loads(out.read_text())
    assert saved["status"] == "check_failed"
    assert "SoC" in saved["message"] and "km" in saved["message"]
    assert not saved["forward_check"]["passed"]



def test_never_behind_the_constant_speed(defaults, monkeypatch):
    """Where the NLP's plan is slower than the best constant speed the project finds, the
    plan is that constant speed, labelled ``baseline`` and saying why. Forced here by an
    NLP whose speeds are capped at 60 km/h (a real, optimal answer to a narrower problem)."""
    from strategist.controller.mpc import Strategist
    from strategist.nlp.ocp import RaceOCP
    from strategist.nlp.segment import E_SCALE

    event, vehicle, route = defaults
    real = RaceOCP.bounds

    def capped(self, initial, x_ref=None):
        lb, ub = real(self, initial, x_ref)
        ub[self._ix["E"]] = np.minimum(ub[self._ix["E"]], (60 / 3.6) ** 2 / 2 / E_SCALE)
        return lb, ub

    monkeypatch.setattr(RaceOCP, "bounds", capped)
    st = Strategist(event, vehicle, route, settings=PlannerSettings(step_km=6.0))
    plan = st.replan(baseline=True).plan
    base = st.baseline
    assert plan.status == "baseline", plan.message
    assert plan.solver.nlp_status in ("optimal", "check_failed")
    assert plan.solver.nlp_driving_time_h > plan.totals.driving_time_h
    assert plan.totals.driving_time_h == pytest.approx(base.driving_time_s / 3600.0, rel=5e-3)
    assert "constant speed" in plan.message
    speeds, limits = plan.nodes.speed_kmh, plan.nodes.speed_limit_kmh
    assert speeds[1:] == pytest.approx(np.minimum(base.cruise_speed_ms * 3.6, limits[1:]), abs=1e-6)


def test_a_measured_car_on_the_surveyed_route(route_2017_path, stops_2017_path, tmp_path):
    """A car unlike the seed's (5.2 kWh at 400 V and 8 ohm, floor 0.05, motor 0.9 / regen
    0.8, 20 W standing load, 3.5 kW motor) on the 2017 survey: it used to end in
    Invalid_Number_Detected, then a failed check (the hills' regen losses charged where
    the motor only eased off). Now a checked plan, not behind the constant speed."""
    from strategist.cli import main

    text = default_config("vehicle").read_text()
    for old, new in (("energy_j = 1.08e7", "energy_j = 1.872e7"), ("resistance_discharge_ohm = 3.04", "resistance_discharge_ohm = 8.0"),
                     ("resistance_charge_ohm = 7.36", "resistance_charge_ohm = 8.0"), ("soc_min = 0.15", "soc_min = 0.05"),
                     ("regen_efficiency = 1.0", "regen_efficiency = 0.8"), ("efficiency = 1.0 ", "efficiency = 0.9 "),
                     ("peak_power_w = 5000.0", "peak_power_w = 3500.0"), ("auxiliary_power_w = 0.0", "auxiliary_power_w = 20.0")):
        assert old in text, old
        text = text.replace(old, new)
    car = tmp_path / "car.toml"
    car.write_text(text)
    out = tmp_path / "plan.json"
    code = main(["plan", "--quiet", "--vehicle", str(car), "--route", str(route_2017_path), "--stops", str(stops_2017_path),
                 "--event", str(EVENTS / "bwsc-2017.toml"), "--out", str(out)])
    plan = json.loads(out.read_text())
    assert code == 0, plan["message"]
    assert plan["status"] in ("optimal", "baseline")
    assert plan["forward_check"]["passed"], plan["forward_check"]["failures"]
    assert plan["totals"]["driving_time_h"] <= plan["baseline"]["driving_time_h"] + 1e-6
