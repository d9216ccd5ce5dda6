"""The sun nowcast: the car's measured array power corrects the forecast for the next hours."""

from __future__ import annotations

import math

import numpy as np
import pandas as pd
import pytest

from strategist.model.problem import prepare
from strategist.estimator.nowcast import NowcastWeather, nowcast_weather, sun_factor
from strategist.estimator.state import RaceEstimator
from strategist.model.weather import ClearSkyWeather
from strategist.simulator.forward import simulate_profile
from telemetry import TelemetryRecord


class HazyWeather:
    """Clear sky with every irradiance component times ``k`` (the truth in these tests)."""

    def __init__(self, k: float):
        self.k, self.base, self.name = k, ClearSkyWeather(), f"hazy x{k}"

    def irradiance(self, latitude, longitude, times, solar_position):
        return {n: v * self.k for n, v in self.base.irradiance(latitude, longitude, times, solar_position).items()}

    def wind(self, latitude, longitude, times):
        return None

    def air_temperature(self, latitude, longitude, times):
        return None


@pytest.fixture(scope="module")
def problem(defaults):
    event, vehicle, route = defaults
    return prepare(event, vehicle, route)


def _drive(problem, truth, hours: float, period_s: float = 10.0):
    """Telemetry of the first ``hours`` of the race at 70 km/h under ``truth``, with the
    array power the forward simulation (fine steps, its own geometry) says it delivers."""
    from strategist.simulator.car import truth_samples

    p = problem
    speeds = np.minimum(p.grid.node_limit_ms, 70 / 3.6)
    fwd = simulate_profile(p.route, p.grid, p.calendar, truth, p.vehicle, speeds, start_soc=0.95)
    out = []
    for smp in truth_samples(fwd, p.route, p.calendar, truth, p.vehicle, period_s=period_s, night_period_s=600,
                             start_clock_s=0.0):
        if smp.time > p.calendar.start + pd.Timedelta(hours=hours):
            break
        lat, lon = p.route.position_at(smp.distance_m)
        out.append(TelemetryRecord(time=smp.time.tz_convert("UTC").to_pydatetime(), lat=float(lat), lon=float(lon),
                                   speed_kmh=smp.speed_ms * 3.6, soc=min(smp.soc, 1.0), array_power_w=smp.array_power_w))
    return out


@pytest.mark.parametrize("k", [0.6, 0.85])
def test_measured_array_power_gives_the_truths_sun_factor(problem, k):
    """Telemetry from a drive under k x clear sky, through the estimator: the nowcast
    finds k against the clear-sky forecast."""
    est = RaceEstimator(problem)
    for rec in _drive(problem, HazyWeather(k), hours=3.0):
        est.ingest(rec)
    samples = est.race_state().array_samples
    # Only the nowcast window's driving records are kept.
    window = problem.settings.nowcast_window_h * 3600
    assert samples.time_s[-1] - samples.time_s[0] <= window + 1 and len(samples) > 100
    f = sun_factor(samples, problem.route, ClearSkyWeather(), problem.vehicle)
    assert f == pytest.approx(k, abs=0.01)


def test_no_array_power_means_no_nowcast(problem):
    est = RaceEstimator(problem)
    for rec in _drive(problem, HazyWeather(0.6), hours=1.0):
        est.ingest(rec.model_copy(update={"array_power_w": None}))
    state = est.race_state()
    assert state.array_samples is None
    w, f = nowcast_weather(ClearSkyWeather(), state.array_samples, problem.route, problem.vehicle, 4 * 3600, state.time)
    assert f is None and isinstance(w, ClearSkyWeather)


def test_a_window_of_zero_means_no_nowcast(defaults):
    from strategist.config import PlannerSettings

    off = prepare(*defaults, settings=PlannerSettings(nowcast_window_h=0.0))
    est = RaceEstimator(off)
    for rec in _drive(off, HazyWeather(0.6), hours=1.0):
        est.ingest(rec)
    state = est.race_state()
    assert state.array_samples is None
    w, f = nowcast_weather(ClearSkyWeather(), state.array_samples, off.route, off.vehicle, 4 * 3600, state.time)
    assert f is None and isinstance(w, ClearSkyWeather)


def test_the_nowcast_is_set_from_the_command_line_and_the_service_settings(defaults, tmp_path, monkeypatch, capsys):
    """--nowcast-window-h/--nowcast-decay-h on simulate and serve, STRATEGIST_NOWCAST_*
    for the service, down to the planner settings its MPC loop runs with."""
    from service.runtime import RaceInputs, ServiceRuntime
    from strategist.cli import build_parser, main
    from strategist.cli._inputs import load_inputs
    from strategist.cli._serve import settings_from_args

    args = build_parser().parse_args(["simulate", "--nowcast-window-h", "0", "--nowcast-decay-h", "6"])
    planner = load_inputs(args).settings
    assert (planner.nowcast_window_h, planner.nowcast_decay_h) == (0.0, 6.0)
    assert load_inputs(build_parser().parse_args(["simulate"])).settings.nowcast_window_h == 2.0
    monkeypatch.setenv("STRATEGIST_NOWCAST_DECAY_H", "8")
    served = settings_from_args(build_parser().parse_args(["serve", "--nowcast-window-h", "1.5",
                                                           "--log-dir", str(tmp_path)]))
    assert (served.nowcast_window_h, served.nowcast_decay_h) == (1.5, 8.0)
    rt = ServiceRuntime(served, inputs=RaceInputs(*defaults), require_tokens=False)
    try:
        used = rt.strategist.problem.settings
        assert (used.nowcast_window_h, used.nowcast_decay_h) == (1.5, 8.0)
    finally:
        rt.close()
    assert main(["simulate", "--nowcast-window-h", "-1", "--quiet"]) == 2
    assert "--nowcast-window-h" in capsys.readouterr().err


def test_the_factor_relaxes_to_the_forecast():
    since = pd.Timestamp("2025-08-27T04:00Z")
    w = NowcastWeather(ClearSkyWeather(), 0.6, since, decay_s=4 * 3600)
    t = pd.DatetimeIndex([since - pd.Timedelta(hours=1), since, since + pd.Timedelta(hours=4),
                          since + pd.Timedelta(hours=40)])
    np.testing.assert_allclose(w.scale(t), [0.6, 0.6, 1 - 0.4 / math.e, 1 - 0.4 * math.exp(-10)], rtol=1e-12)
    assert w.wind(np.zeros(4), np.zeros(4), t) is None


def test_yesterdays_clouds_do_not_reach_this_morning(problem):
    """A factor measured yesterday afternoon has decayed by the next morning's plan."""
    est = RaceEstimator(problem)
    for rec in _drive(problem, HazyWeather(0.6), hours=3.0):
        est.ingest(rec)
    samples = est.race_state().array_samples
    last = pd.Timestamp(samples.time_s[-1], unit="s", tz="UTC")
    args = (ClearSkyWeather(), samples, problem.route, problem.vehicle, 4 * 3600)
    soon, f = nowcast_weather(*args, last + pd.Timedelta(minutes=5))
    assert isinstance(soon, NowcastWeather) and f == pytest.approx(0.6, abs=0.01)
    tomorrow, _ = nowcast_weather(*args, last + pd.Timedelta(hours=18))
    assert isinstance(tomorrow, ClearSkyWeather)


@pytest.mark.slow
def test_a_replan_under_measured_haze_slows_the_car(defaults, problem):
    """Three hours into the race under 0.6 x clear sky: the re-plan that knows it drives
    the rest of the day slower than the one that believes the forecast, and it agrees
    with a forward simulation under the same nowcast weather (its camp lies where the
    overnight energy changes fast along the road: the test of ``night_ramp_s``)."""
    from dataclasses import replace

    from strategist.controller.mpc import Strategist

    est = RaceEstimator(problem)
    for rec in _drive(problem, HazyWeather(0.6), hours=3.0):
        est.ingest(rec)
    # The nowcast alone (the learned sun bias, which would take part of the haze for the
    # forecast's, is tests/test_learning.py's).
    state = replace(est.race_state(), model=None)
    s = Strategist(*defaults)
    blind = s.replan(replace(state, array_samples=None))
    seen = s.replan(state)
    assert blind.sun_factor is None and seen.sun_factor == pytest.approx(0.6, abs=0.01)
    assert "nowcast" in seen.plan.weather and seen.plan.status == "optimal"
    today = lambda r: [n for n, c in zip(r.plan.nodes.speed_kmh, r.plan.nodes.race_clock_h)  # noqa: E731
                       if c < problem.calendar.day_lengths_s[0] / 3600]
    assert np.mean(today(seen)) < np.mean(today(blind)) - 2.0
    assert seen.plan.driving_time_h > blind.plan.driving_time_h
    assert seen.plan.forward_check.clock_error_pct < 0.5
    assert seen.plan.forward_check.max_soc_error < 0.02


def test_the_factor_ends_when_the_next_day_opens():
    """Tomorrow is the forecast's again: the factor holds until ``until``, 1 from then on."""
    since = pd.Timestamp("2025-08-27T04:00Z")
    until = pd.Timestamp("2025-08-27T22:30Z")
    w = NowcastWeather(ClearSkyWeather(), 0.5, since, decay_s=4 * 3600, until=until)
    t = pd.DatetimeIndex([since + pd.Timedelta(hours=4), until - pd.Timedelta(seconds=1), until,
                          until + pd.Timedelta(hours=2)])
    g = w.scale(t)
    last_age_s = (until - since).total_seconds() - 1.0
    np.testing.assert_allclose(g[:2], [1 - 0.5 / math.e, 1 - 0.5 * math.exp(-last_age_s / 14400)], rtol=1e-12)
    np.testing.assert_array_equal(g[2:], [1.0, 1.0])


@pytest.mark.slow
@pytest.mark.parametrize("factor, hour", [(0.6, 12.0), (1.2, 15.5)])
def test_the_nlp_believes_a_nowcast_as_tables_of_its_own_would(defaults, factor, hour):
    """A nowcast enters the forecast's NLP as parameters (strategist.model.sun_scale): the
    same speeds driven through it give the SoC that tables built from the nowcast weather
    itself give (a day-long drive, a control stop and the night's charge in it), while the
    forecast's own differ by far more."""
    from strategist.controller.mpc import Strategist
    from strategist.model.sun_scale import sun_scale
    from strategist.model.tables import build_tables
    from strategist.nlp.ocp import InitialState, RaceOCP

    s = Strategist(*defaults)
    s._ensure_ocp()
    p, cal, ocp = s.problem, s.problem.calendar, s._ocp
    day = 1
    now = cal.opens[day].normalize() + pd.Timedelta(hours=hour)
    nowcast = NowcastWeather(p.weather, factor, now - pd.Timedelta(minutes=10), 4 * 3600.0, until=cal.opens[day + 1])
    speeds = np.minimum(p.grid.node_limit_ms, 75 / 3.6)
    clock = cal.clock_at(now)
    k = int(np.searchsorted(ocp.rollout_speeds(speeds, InitialState()).clock_s, clock))
    start = InitialState(clock_s=clock, soc=0.6, node=k, from_rest=False)
    own = RaceOCP(p.grid, build_tables(p.grid, cal, nowcast, p.vehicle, p.settings), p.vehicle, p.settings,
                  end_clock_s=cal.total_s, stop_close_clock_s=p.stop_close_clock_s)
    truth = own.rollout_speeds(speeds, start)
    forecast = ocp.rollout_speeds(speeds, start)
    ocp.sun = sun_scale(nowcast, s._tables, p.grid, cal, p.vehicle, now)
    try:
        scaled = ocp.rollout_speeds(speeds, start)
        camp_energy = ocp.night_energy_j()[:, day]
    finally:
        ocp.sun = None
    assert np.max(np.abs(forecast.soc[k:] - truth.soc[k:])) > 0.05  # what the nowcast changes
    assert np.max(np.abs(scaled.soc[k:] - truth.soc[k:])) < 2e-3
    assert np.max(np.abs(scaled.soc_departure[k:] - truth.soc_departure[k:])) < 2e-3
    np.testing.assert_allclose(camp_energy, own.tables.night_energy_j[:, day], rtol=1e-9)
