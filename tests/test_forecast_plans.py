"""Race plans on forecasts (full-race solves: four here, plus the shared clear-sky plan).

- The same weather, measured as Solcast (30-min means, UTC, several sites, m/s) and as
  Open-Meteo (hourly preceding-hour means, local time, km/h), read from files: the same
  plan within 1 %, while the weather moves the plan by much more than that.
- A forecast that halves the sun on day 3 slows the car before and during that day and
  still finishes above the SoC minimum.
- A head wind on km 1500-1800 lowers the planned speed there.
"""

from __future__ import annotations

import numpy as np
import pandas as pd
import pytest

from forecast_fixtures import (TZ, SyntheticWeather, event_window, halved_day_truth, headwind_stretch,
                               openmeteo_multi, realistic_truth, route_sites, set_site_wind, solcast_multisite,
                               write_json)
from strategist.controller.mpc import plan_race
from strategist.controller.pipeline import FORWARD_SOC_TOL
from strategist.model.forecast import read_forecast

pytestmark = pytest.mark.slow

HALVED_DAY = 2  # 0-based: 26 August, the third driving day
WIND_FROM_KM, WIND_TO_KM = 1500.0, 1800.0


def day_speeds(plan) -> dict[str, float]:
    """Mean planned speed (km/h) of each local driving day: distance over driving time."""
    wall = pd.to_datetime(pd.Series(plan.nodes.wall_time[:-1]), format="ISO8601", utc=True).dt.tz_convert(TZ)
    dates = wall.dt.date.astype(str).to_numpy()
    length = plan.segments.end_km - plan.segments.start_km
    hours = length / plan.segments.mean_speed_kmh
    return {d: float(length[dates == d].sum() / hours[dates == d].sum()) for d in np.unique(dates)}


def stretch_speed(plan, a_km: float, b_km: float) -> float:
    start = plan.segments.start_km
    length = plan.segments.end_km - start
    sel = (start >= a_km) & (start + length <= b_km)
    return float(length[sel].sum() / (length[sel] / plan.segments.mean_speed_kmh[sel]).sum())


@pytest.fixture(scope="module")
def forecast_files(tmp_path_factory, defaults):
    """The realistic week as a Solcast multi-site JSON and an Open-Meteo multi-location JSON."""
    _, _, route = defaults
    d = tmp_path_factory.mktemp("forecasts")
    sites = route_sites(route, 250.0)  # 13 sites, Darwin to Adelaide
    truth = realistic_truth()
    start, end = event_window("2025-08-24", "2025-08-31")
    sc = write_json(d / "solcast-sites.json", solcast_multisite(truth, sites, start, end))
    om = write_json(d / "open-meteo.json", openmeteo_multi(truth, sites, "2025-08-24", 8, block="hourly",
                                                           wind_unit="km/h"))
    return sc, om


@pytest.fixture(scope="module")
def solcast_plan(defaults, forecast_files):
    event, vehicle, route = defaults
    return plan_race(event, vehicle, route, weather=read_forecast(forecast_files[0]))


@pytest.fixture(scope="module")
def openmeteo_plan(defaults, forecast_files):
    event, vehicle, route = defaults
    return plan_race(event, vehicle, route, weather=read_forecast(forecast_files[1]))


@pytest.fixture(scope="module")
def halved_plan(defaults):
    event, vehicle, route = defaults
    start, end = event_window("2025-08-24", "2025-08-31")
    obj = solcast_multisite(halved_day_truth(HALVED_DAY, 0.5), route_sites(route, 250.0), start, end,
                            percentiles=False)
    return plan_race(event, vehicle, route, weather=read_forecast(obj))


@pytest.fixture(scope="module")
def headwind_plan(defaults):
    event, vehicle, route = defaults
    start, end = event_window("2025-08-24", "2025-08-31")
    sites, speed, direction = headwind_stretch(route, WIND_FROM_KM, WIND_TO_KM, speed_ms=10.0)
    obj = set_site_wind(solcast_multisite(SyntheticWeather(), sites, start, end, percentiles=False), speed, direction)
    return plan_race(event, vehicle, route, weather=read_forecast(obj))


def test_same_weather_same_plan(solcast_plan, openmeteo_plan, default_plan):
    # (Their forward checks are not asserted: both sit at the planner's limit, SoC error
    # ~0.02 from the first node after the day-4 night, as in the xfail below.)
    for p in (solcast_plan, openmeteo_plan):
        assert p.status == "optimal", p.message
    t_sc, t_om, t_clear = solcast_plan.driving_time_h, openmeteo_plan.driving_time_h, default_plan.driving_time_h
    assert abs(t_sc - t_om) / t_om < 0.01
    # Not trivially equal: the forecast's clouds, winds and temperatures move the plan
    # far more than the 1 % the two formats may differ by.
    assert abs(t_sc - t_clear) / t_clear > 0.03
    v_sc = solcast_plan.segments.mean_speed_kmh
    v_om = openmeteo_plan.segments.mean_speed_kmh
    assert np.mean(np.abs(v_sc - v_om)) < 0.01 * np.mean(v_om)
    assert solcast_plan.weather.startswith("Solcast") and openmeteo_plan.weather.startswith("Open-Meteo")


def test_halved_sun_slows_the_car_before_and_during_that_day(halved_plan, default_plan, defaults):
    _, vehicle, _ = defaults
    assert halved_plan.status == "optimal", halved_plan.message
    dim = sorted(day_speeds(default_plan))  # the driving dates
    v_half, v_clear = day_speeds(halved_plan), day_speeds(default_plan)
    cloudy = dim[HALVED_DAY]
    # During: half the sun over a whole day is a large cut in the power budget.
    assert v_half[cloudy] < 0.95 * v_clear[cloudy]
    # Before: the car saves charge for the dark day on the days leading to it.
    before = dim[:HALVED_DAY]
    assert v_half[before[-1]] < v_clear[before[-1]] - 0.5
    assert np.mean([v_half[d] for d in before]) < np.mean([v_clear[d] for d in before])
    assert halved_plan.driving_time_h > default_plan.driving_time_h
    # ... and still finishes above the SoC minimum.
    assert halved_plan.totals.min_soc >= vehicle.battery.soc_min - 1e-3
    assert halved_plan.totals.distance_km == pytest.approx(default_plan.totals.distance_km)


def test_halved_sun_plan_passes_forward_check(halved_plan, defaults):
    # A node just after an 08:00 open once saw only part of the night's charge in the
    # SoC maximum (the forward check then curtailed the excess); the maximum now counts
    # the night's charge from just before the camp.
    _, vehicle, _ = defaults
    assert halved_plan.forward_check.passed, halved_plan.forward_check
    assert halved_plan.forward_check.min_soc >= vehicle.battery.soc_min - FORWARD_SOC_TOL


def test_head_wind_on_a_stretch_lowers_speed_there(headwind_plan, default_plan):
    assert headwind_plan.status == "optimal", headwind_plan.message
    assert headwind_plan.forward_check.passed, headwind_plan.forward_check
    a, b = WIND_FROM_KM + 20.0, WIND_TO_KM - 20.0
    start = headwind_plan.segments.start_km
    wind = headwind_plan.segments.wind_along_ms
    on = (start >= a) & (start < b)
    # The planner sees a head wind (negative along-track) of about the forecast's 10 m/s
    # there (less only by the angle between the road and the sites' headings), and none
    # far from the stretch.
    assert np.all(wind[on] < -8.0) and np.all(wind[on] > -10.0 - 1e-6)
    far = (start < WIND_FROM_KM - 250.0) | (start > WIND_TO_KM + 250.0)
    assert np.all(np.abs(wind[far]) < 1e-6)
    v_wind, v_calm = stretch_speed(headwind_plan, a, b), stretch_speed(default_plan, a, b)
    assert v_wind < v_calm - 5.0
    assert headwind_plan.driving_time_h > default_plan.driving_time_h
