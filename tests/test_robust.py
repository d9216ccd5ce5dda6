"""Robust MPC: the plan's risk under the sun's and the wind's error, the floor backed off
to hold with a chosen confidence, and the forecast's scenarios."""

from __future__ import annotations

import numpy as np
import pytest

from strategist.config import PlannerSettings
from strategist.controller.mpc import Strategist
from strategist.model.forecast import read_forecast
from strategist.simulator.forward import simulate_profile

from forecast_fixtures import SyntheticWeather, event_window, route_sites, solcast_multisite

STEP_KM = 6.0


def _solcast(route, factor=1.0):
    """A Solcast forecast with quantiles (P10 = 0.75 of the median) of a clear-ish sky."""
    start, end = event_window()
    truth = SyntheticWeather(k=lambda lat, lon, t: np.full(np.broadcast(lat, t).shape, 0.9 * factor))
    return read_forecast(solcast_multisite(truth, route_sites(route, 150.0), start, end))


@pytest.fixture(scope="module")
def forecast(defaults):
    return _solcast(defaults[2])


@pytest.fixture(scope="module")
def plans(defaults, forecast):
    """The nominal and the robust (90 %) plan on a forecast with quantiles."""
    out = {}
    for conf in (0.0, 0.9):
        st = Strategist(*defaults, forecast, PlannerSettings(step_km=STEP_KM, risk_confidence=conf))
        out[conf] = (st, st.replan())
    return out


def test_the_risk_model_is_the_p10_forward_simulation(defaults, plans):
    """The risk's SoC under the P10 sun (its linear model) against the plan's speeds
    driven through the physics under the forecast's own P10 weather: the same within a
    small part of the sun's effect, while the pack is neither empty nor full."""
    st, res = plans[0.0]
    p, plan, risk = st.problem, res.plan, res.plan.risk
    assert risk.method == "forecast P10"
    low = read_forecast(st.problem.weather.data, scenario="p10")
    fwd = simulate_profile(p.route, p.grid, p.calendar, low, p.vehicle, res.solution.rollout.speed_ms,
                           start_soc=p.start_soc, step_m=p.settings.forward_step_m)
    from strategist.controller.risk import Z10, assess

    from dataclasses import replace

    model = assess(p, res.solution.rollout, res.initial, p.calendar.start)
    # The sun's part alone (the forward simulation has the forecast's wind, no error in it).
    # Every hour at its P10 together, as the forecast's P10 weather is.
    wind_free = PlannerSettings(step_km=STEP_KM, wind_error_ms=0.0, wind_error_forecast_ms=0.0,
                                sun_error_correlation_h=1e9)
    sun_only = assess(replace(p, settings=wind_free), res.solution.rollout, res.initial, p.calendar.start)
    predicted = plan.nodes.soc - Z10 * sun_only.sigma_soc
    sim = fwd.node_soc
    drop = plan.nodes.soc - sim  # what the P10 sun takes, per the physics
    upto = np.flatnonzero(sim < 0.05)
    n = upto[0] if len(upto) else len(sim)  # before the P10 drive runs empty
    day1 = slice(1, min(n, 80))
    assert np.max(drop[day1]) > 0.1  # the P10 sun matters
    assert np.abs(predicted[day1] - sim[day1]) == pytest.approx(0.0, abs=0.25 * np.max(drop[day1]))
    # The figures reported are the model's; hours apart partly cancel: a smaller sigma.
    # ... within [0, 1]: an SoC below an empty pack is stated as the energy short of the floor.
    assert plan.risk.p10_min_soc == pytest.approx(float(np.clip(np.min(plan.nodes.soc - Z10 * model.sigma_soc), 0, 1)))
    full = assess(replace(p, settings=PlannerSettings(step_km=STEP_KM, sun_error_correlation_h=1e9)),
                  res.solution.rollout, res.initial, p.calendar.start)
    assert np.all(model.sigma_soc <= full.sigma_soc + 1e-12) and model.sigma_soc[-1] < 0.8 * full.sigma_soc[-1]
    assert 0.0 <= plan.risk.probability_below_floor <= 1.0


def test_the_robust_plan_holds_its_backed_off_floor(defaults, plans):
    """With 90 % confidence the floor is raised by the back-off at each node, zero at the
    start; the plan keeps above it, is checked by the forward simulation, gives away a
    little time and runs a lower risk than the nominal plan."""
    from strategist.controller.risk import assess, backoff

    _, nominal = plans[0.0]
    st, robust = plans[0.9]
    n, r = nominal.plan, robust.plan
    assert r.status == "optimal" and r.forward_check.passed
    assert r.risk.confidence == pytest.approx(0.9) and r.risk.max_backoff_soc > 0.02
    assert n.driving_time_h < r.driving_time_h < 1.05 * n.driving_time_h
    assert r.totals.min_soc > n.totals.min_soc + 0.02
    assert r.risk.probability_below_floor < n.risk.probability_below_floor
    assert n.risk.confidence == 0.0 and n.risk.max_backoff_soc == 0.0
    # The back-off the plan was solved with (cut from its cold guess's errors): zero at
    # the start, the plan above the raised floor at every node.
    p = st.problem
    b = robust.solution.floor_backoff
    assert b[0] == 0.0 and b.max() == pytest.approx(r.risk.max_backoff_soc)
    assert np.all(r.nodes.soc >= p.vehicle.battery.soc_min + b - 2e-3)
    # A re-plan from a later node cuts its back-off from a plan's errors: zero behind
    # and at its start, positive ahead.
    later = backoff(assess(p, nominal.solution.rollout, nominal.initial, p.calendar.start), p.grid.n_segments + 1,
                    p.settings, start_node=200)
    assert np.all(later[:201] == 0.0) and later.max() > 0.0


def test_a_loop_that_replans_guards_only_between_its_replans(defaults, plans):
    """The back-off of a loop's plan covers the error between two of its re-plans: with
    re-plans at each control stop it restarts there (at a node just past a stop it is the
    sun's and wind's error of one segment, far below the plan's back-off without a loop);
    with deviation re-plans it is at most the deviation plus one interval's error; no
    schedule is as strict as none."""
    from strategist.controller.policy import SCHEDULES, ReplanPolicy
    from strategist.controller.risk import assess, backoff

    st, res = plans[0.0]
    p = st.problem
    s = PlannerSettings(step_km=STEP_KM, risk_confidence=0.9)
    found = assess(p, res.solution.rollout, res.initial, p.calendar.start)
    n = p.grid.n_segments + 1
    alone = backoff(found, n, s)
    fb = {name: ReplanPolicy(SCHEDULES[name], p.calendar).feedback(p.grid, found.clock_s, found.node0)
          for name in ("never", "daily", "stops", "adaptive")}
    assert len(fb["never"].replan_nodes) == 0
    np.testing.assert_array_equal(backoff(found, n, s, feedback=fb["never"]), alone)
    # Daily: one point per driving day after the first; stops adds the control stops.
    days = int(p.calendar.day_index(found.clock_s[-1], arrival=True))
    assert len(fb["daily"].replan_nodes) == days
    assert set(p.grid.stop_nodes) <= set(fb["stops"].replan_nodes.tolist())
    by = {name: backoff(found, n, s, feedback=f) for name, f in fb.items()}
    assert np.all(by["daily"] <= alone + 1e-12) and np.all(by["stops"] <= by["daily"] + 1e-12)
    assert by["stops"].mean() < 0.9 * alone.mean()
    after = [k + 1 for k in p.grid.stop_nodes if k + 1 < n]
    assert np.all(by["stops"][after] < 0.25 * alone.max())
    # Deviation re-plans: the tube is the deviation and one interval's error.
    dev = SCHEDULES["adaptive"].soc_deviation
    assert np.all(by["adaptive"] <= by["stops"] + 1e-12)
    assert dev < by["adaptive"].max() < dev + 0.5 * (alone.max() - dev)


def test_the_backoff_shrinks_with_the_horizon(defaults, forecast):
    """A re-plan on the last day guards against less of the sun's error than the plan
    from the start: the error still ahead is smaller."""
    from strategist.estimator.state import RaceState

    st = Strategist(*defaults, forecast, PlannerSettings(step_km=STEP_KM, risk_confidence=0.9))
    first = st.replan()
    p = first.plan
    cal = st.problem.calendar
    last_day = cal.day_index(p.totals.race_clock_h * 3600.0)
    i = int(np.searchsorted(p.nodes.race_clock_h * 3600.0, cal.day_starts_s[last_day] + 600.0))
    state = RaceState(time=cal.wall_time(p.nodes.race_clock_h[i] * 3600.0)[0], distance_m=p.nodes.distance_km[i] * 1000,
                      soc=float(p.nodes.soc[i]), speed_ms=float(p.nodes.speed_kmh[i]) / 3.6,
                      stops_served=sum(1 for s in p.control_stops if s.km < p.nodes.distance_km[i] - 0.01))
    late = st.replan(state)
    assert late.plan.risk is not None
    assert late.plan.risk.max_backoff_soc < p.risk.max_backoff_soc


def test_scenarios_on_the_command_line(tmp_path, defaults, capsys):
    """--scenario p10 plans on the forecast's P10 sun (slower than its median); without
    a forecast with quantiles it is exit 2 naming the option."""
    import json

    from forecast_fixtures import write_json
    from strategist.cli import main

    start, end = event_window()
    truth = SyntheticWeather(k=lambda lat, lon, t: np.full(np.broadcast(lat, t).shape, 0.9))
    f = tmp_path / "solcast.json"
    write_json(f, solcast_multisite(truth, route_sites(defaults[2], 150.0), start, end))
    hours = {}
    for scenario in ("p50", "p10"):
        assert main(["plan", "--forecast", str(f), "--scenario", scenario, "--step-km", "10", "--json", "--quiet"]) == 0
        hours[scenario] = json.loads(capsys.readouterr().out.strip().splitlines()[-1])["driving_time_h"]
    assert hours["p10"] > hours["p50"] * 1.01
    assert main(["plan", "--scenario", "p10", "--step-km", "10", "--quiet"]) == 2
    assert "--scenario" in capsys.readouterr().err


def test_plan_json_carries_the_risk(tmp_path, defaults, capsys):
    """The CLI's JSON states the plan's risk: the method, the P10 margin, the probability."""
    import json

    from strategist.cli import main

    assert main(["plan", "--step-km", "10", "--json", "--quiet", "--risk-confidence", "0.9"]) == 0
    d = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    risk = d["risk"]
    assert risk["method"] == "error model" and risk["confidence"] == pytest.approx(0.9)
    assert risk["p10_margin_soc"] == pytest.approx(risk["p10_min_soc"] - defaults[1].battery.soc_min, abs=1e-9)
    assert 0.0 <= risk["probability_below_floor"] <= 1.0


def test_the_error_calibration_learns_the_forecasts_real_spread():
    """Innovations half the stated sigma shrink the scale towards 0.5, twice it grow it
    towards 2, with the prior's pull at few observations; places off the plan or with
    no uncertainty teach nothing."""
    from strategist.controller.risk import ErrorCalibration, PlanRisk

    sigma = np.linspace(0.0, 0.2, 11)
    risk = PlanRisk(method="forecast P10", p10_min_soc=0.2, p10_margin_soc=0.05, p10_margin_km=0.0,
                    probability_below_floor=0.1, sigma_soc=sigma, node0=100)
    rng = np.random.default_rng(3)
    for true_scale, lo, hi in ((0.5, 0.4, 0.65), (2.0, 1.7, 2.0), (1.0, 0.85, 1.15)):
        cal = ErrorCalibration(prior_n=3.0)
        assert cal.scale == 1.0
        for _ in range(200):
            x = rng.uniform(1.0, 10.0)
            predicted = 0.5
            measured = predicted + true_scale * np.interp(x, np.arange(11), sigma) * rng.normal()
            assert cal.observe(risk, 100 + x, predicted, measured) is not None
        assert lo < cal.scale < hi
    cal = ErrorCalibration(prior_n=3.0)
    assert cal.observe(risk, 100.0, 0.5, 0.1) is None        # the plan's start: measured, no error
    assert cal.observe(risk, 100.02, 0.5, 0.1) is None       # too little sigma to learn from
    assert cal.observe(risk, 99.0, 0.5, 0.1) is None         # behind the plan
    assert cal.observe(risk, 111.0, 0.5, 0.1) is None        # beyond it
    cal.observe(risk, 105.0, 0.5, 0.5)                       # one perfect innovation
    assert cal.scale == pytest.approx(np.sqrt(3.0 / 4.0))
