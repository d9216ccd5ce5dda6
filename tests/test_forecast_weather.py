"""ForecastWeather: time alignment of period means, energy, blending at the edges, sites,
wind components (no plans here; see test_forecast_plans.py)."""

from __future__ import annotations

import datetime as dt

import numpy as np
import pandas as pd
import pvlib
import pytest

from forecast_fixtures import (SyntheticWeather, event_window, openmeteo_location, route_sites, set_site_wind,
                               solcast_multisite, solcast_records)
from strategist.model.forecast import ForecastData, ForecastSite, ForecastWeather, read_forecast
from strategist.model.weather import ClearSkyWeather

DARWIN = (-12.4634, 130.8456)
CLEAR = ClearSkyWeather()


def minutes(start: str, end: str, tz="UTC") -> pd.DatetimeIndex:
    """1-min sample midpoints over [start, end)."""
    t0, t1 = pd.Timestamp(start, tz=tz), pd.Timestamp(end, tz=tz)
    return pd.date_range(t0, t1, freq="1min", inclusive="left") + pd.Timedelta(seconds=30)


def sample(weather, lat, lon, times):
    la, lo = np.full(len(times), lat), np.full(len(times), lon)
    pos = pvlib.solarposition.get_solarposition(times, la, lo)
    return weather.irradiance(la, lo, times, pos), pos


def one_site(records, lat=DARWIN[0], lon=DARWIN[1], **kw) -> ForecastWeather:
    return read_forecast({"sites": [{"latitude": lat, "longitude": lon, "forecasts": records}]}, **kw)


@pytest.fixture(scope="module")
def clear_day_records():
    """Solcast 30-min records of a cloudless day at Darwin (local 21:30 to 21:30)."""
    start, end = pd.Timestamp("2025-08-23T12:00Z"), pd.Timestamp("2025-08-24T12:00Z")
    return solcast_records(SyntheticWeather(), *DARWIN, start, end, percentiles=False)


# ----------------------------------------------------------------------------- time alignment
def test_solcast_record_ending_1030_drives_1000_to_1030(clear_day_records):
    """A PT30M record ending 10:30 local (01:00Z) at 20 % of clear: the deficit is centred
    on 10:15 and carries exactly that record's missing energy."""
    recs = [dict(r) for r in clear_day_records]
    i = next(j for j, r in enumerate(recs) if r["period_end"].startswith("2025-08-24T01:00:00"))
    dip = recs[i]
    for k in ("ghi", "dni", "dhi"):
        dip[k] = round(0.2 * dip[k])
    w = one_site(recs)
    t = minutes("2025-08-23T22:00", "2025-08-24T04:00")
    irr, pos = sample(w, *DARWIN, t)
    clear, _ = sample(CLEAR, *DARWIN, t)
    deficit = clear["ghi"] - irr["ghi"]
    t_s = (t - pd.Timestamp("2025-08-24T00:45Z")).total_seconds().to_numpy()
    energy = deficit.sum() * 60.0
    expected = (clear_day_records[i]["ghi"] - dip["ghi"]) * 1800.0
    assert energy == pytest.approx(expected, rel=0.03)
    centroid_min = float((deficit * t_s).sum() / deficit.sum()) / 60.0
    assert abs(centroid_min) < 3.0  # 10:15 local; an instant at 10:30 or a period 10:30-11:00 would be 15-30 min off
    # Nothing outside the two neighbouring half-periods (09:45-10:45 local).
    outside = np.abs(t_s) > 30 * 60 + 30
    assert np.abs(deficit[outside]).max() < 2.0
    # The darkest half-hour is 10:00-10:30, darker than the half-hours either side.
    def mean_between(a, b):
        sel = (t >= pd.Timestamp(a)) & (t < pd.Timestamp(b))
        return (irr["ghi"][sel] / clear["ghi"][sel]).mean()
    k_in = mean_between("2025-08-24T00:30Z", "2025-08-24T01:00Z")
    assert k_in < mean_between("2025-08-24T00:00Z", "2025-08-24T00:30Z") - 0.1
    assert k_in < mean_between("2025-08-24T01:00Z", "2025-08-24T01:30Z") - 0.1


def test_openmeteo_hourly_label_1100_local_drives_1000_to_1100():
    """Open-Meteo hourly radiation is the mean over the *preceding* hour, in local time:
    the value labelled 11:00 in Australia/Darwin (UTC+9:30) is 00:30Z-01:30Z."""
    loc = openmeteo_location(SyntheticWeather(), *DARWIN, "2025-08-24", 1, grid_deg=1e-4)
    h = loc["hourly"]
    i = h["time"].index("2025-08-24T11:00")
    full = h["shortwave_radiation"][i]
    for k in ("shortwave_radiation", "direct_normal_irradiance", "diffuse_radiation"):
        h[k][i] = round(0.2 * h[k][i], 1)
    w = read_forecast(loc)
    t = minutes("2025-08-23T22:00", "2025-08-24T04:00")
    irr, _ = sample(w, loc["latitude"], loc["longitude"], t)
    clear, _ = sample(CLEAR, loc["latitude"], loc["longitude"], t)
    deficit = clear["ghi"] - irr["ghi"]
    t_s = (t - pd.Timestamp("2025-08-24T01:00Z")).total_seconds().to_numpy()  # 10:30 local
    assert deficit.sum() * 60.0 == pytest.approx((full - h["shortwave_radiation"][i]) * 3600.0, rel=0.03)
    assert abs(float((deficit * t_s).sum() / deficit.sum()) / 60.0) < 4.0


@pytest.mark.parametrize("kind", ["solcast", "openmeteo"])
def test_daily_energy_is_preserved(kind):
    """Random clear-sky indices per period: the day's GHI energy the weather delivers
    equals the sum of the records' means times their periods, within 1 %."""
    rng = np.random.default_rng(4)
    if kind == "solcast":
        start, end = pd.Timestamp("2025-08-23T12:00Z"), pd.Timestamp("2025-08-24T12:00Z")
        recs = solcast_records(SyntheticWeather(), *DARWIN, start, end, percentiles=False)
        for r in recs:
            k = rng.uniform(0.15, 1.0)
            for f in ("ghi", "dni", "dhi"):
                r[f] = int(round(k * r[f]))
        w = one_site(recs)
        total = sum(r["ghi"] for r in recs) * 1800.0
        lat, lon = DARWIN
        t = minutes(str(start), str(end))
    else:
        loc = openmeteo_location(SyntheticWeather(), *DARWIN, "2025-08-24", 1, block="hourly")
        h = loc["hourly"]
        for i in range(len(h["time"])):
            k = rng.uniform(0.15, 1.0)
            for f in ("shortwave_radiation", "direct_normal_irradiance", "diffuse_radiation"):
                h[f][i] = round(k * h[f][i], 1)
        w = read_forecast(loc)
        total = sum(h["shortwave_radiation"]) * 3600.0
        lat, lon = loc["latitude"], loc["longitude"]
        t = minutes("2025-08-23T14:30", "2025-08-24T14:30")  # local midnight to midnight, minus the first hour
        t = t[t >= pd.Timestamp("2025-08-23T13:30Z")]
    irr, pos = sample(w, lat, lon, t)
    assert irr["ghi"].sum() * 60.0 == pytest.approx(total, rel=0.01)
    cosz = np.clip(np.cos(np.radians(pos["apparent_zenith"].to_numpy())), 0, None)
    np.testing.assert_allclose(irr["dhi"] + irr["dni"] * cosz, irr["ghi"], atol=1e-6)  # consistent split


def test_estimated_actuals_newest_first_read_like_forecasts(clear_day_records):
    w1 = read_forecast({"forecasts": clear_day_records}, latitude=DARWIN[0], longitude=DARWIN[1])
    w2 = read_forecast({"estimated_actuals": clear_day_records[::-1]}, latitude=DARWIN[0], longitude=DARWIN[1])
    t = minutes("2025-08-23T22:00", "2025-08-24T09:00")
    np.testing.assert_allclose(sample(w1, *DARWIN, t)[0]["ghi"], sample(w2, *DARWIN, t)[0]["ghi"])


def test_p10_scenario_plans_on_ghi10():
    start, end = pd.Timestamp("2025-08-23T12:00Z"), pd.Timestamp("2025-08-24T12:00Z")
    recs = solcast_records(SyntheticWeather(), *DARWIN, start, end, percentiles=True)
    t = minutes(str(start), str(end))
    e50 = sample(one_site(recs), *DARWIN, t)[0]["ghi"].sum()
    e10 = sample(one_site(recs, scenario="p10"), *DARWIN, t)[0]["ghi"].sum()
    assert e10 / e50 == pytest.approx(sum(r["ghi10"] for r in recs) / sum(r["ghi"] for r in recs), rel=0.01)


# ----------------------------------------------------------------------------- horizon and gaps
def _halved_records(start, end):
    recs = solcast_records(SyntheticWeather(), *DARWIN, pd.Timestamp(start), pd.Timestamp(end), percentiles=False)
    for r in recs:
        for f in ("ghi", "dni", "dhi"):
            r[f] = r[f] / 2.0
    return recs


def test_clear_sky_beyond_the_horizon_without_jumps():
    recs = _halved_records("2025-08-24T00:00Z", "2025-08-24T03:00Z")  # local 09:30-12:30
    w = one_site(recs)
    t = minutes("2025-08-23T21:30", "2025-08-24T07:30")
    irr, pos = sample(w, *DARWIN, t)
    clear, _ = sample(CLEAR, *DARWIN, t)
    day = clear["ghi"] > 50
    k = irr["ghi"][day] / clear["ghi"][day]
    td = t[day]
    inside = (td > pd.Timestamp("2025-08-24T00:20Z")) & (td < pd.Timestamp("2025-08-24T02:40Z"))
    np.testing.assert_allclose(k[inside], 0.5, atol=0.01)
    far = (td < pd.Timestamp("2025-08-23T22:00Z")) | (td > pd.Timestamp("2025-08-24T05:00Z"))  # > 2 h away
    np.testing.assert_allclose(k[far], 1.0, atol=1e-9)
    np.testing.assert_allclose(irr["dni"][day][far], clear["dni"][day][far], rtol=1e-9)
    assert np.max(np.abs(np.diff(k))) < 0.01  # a jump to clear sky would be 0.5 in one minute
    # The relaxation takes the blend: an hour after the end it is half way or less.
    one_hour = np.argmin(np.abs(td - pd.Timestamp("2025-08-24T04:00Z")))
    assert 0.6 < k[one_hour] < 0.9


def test_gap_is_bridged_smoothly():
    recs = _halved_records("2025-08-23T23:00Z", "2025-08-24T05:00Z")
    recs = [r for r in recs if not ("2025-08-24T01:30" <= r["period_end"][:16] <= "2025-08-24T02:30")]  # 1 h gap
    w = one_site(recs)
    t = minutes("2025-08-23T23:30", "2025-08-24T04:30")
    irr, _ = sample(w, *DARWIN, t)
    clear, _ = sample(CLEAR, *DARWIN, t)
    k = irr["ghi"] / clear["ghi"]
    mid = np.argmin(np.abs(t - pd.Timestamp("2025-08-24T01:30Z")))  # middle of the gap 01:00Z-02:00Z
    assert 0.5 < k[mid] < 0.75  # on its way to clear sky, not there after only 30 min
    assert np.max(np.abs(np.diff(k))) < 0.01


# ----------------------------------------------------------------------------- sites
def _constant_site(lat, lon, k, wind=None):
    t_end = pd.date_range("2025-08-24T00:30Z", "2025-08-24T09:00Z", freq="30min")
    start = t_end - pd.Timedelta("30min")
    mid = start + pd.Timedelta("15min")
    la, lo = np.full(len(mid), lat), np.full(len(mid), lon)
    cs = CLEAR.irradiance(la, lo, mid, pvlib.solarposition.get_solarposition(mid, la, lo))
    kw = {}
    if wind is not None:
        kw = dict(wind_speed=np.full(len(mid), wind[0]), wind_direction=np.full(len(mid), wind[1]))
    return ForecastSite(lat, lon, start, t_end, ghi=k * cs["ghi"], dni=k * cs["dni"], dhi=k * cs["dhi"], **kw)


def test_sites_interpolate_continuously_and_fade_far_away():
    sites = [_constant_site(-14.0, 133.0, 0.4), _constant_site(-16.0, 133.0, 0.8), _constant_site(-18.0, 133.0, 0.6)]
    w = ForecastWeather(ForecastData(sites, source="test"))
    lat = np.arange(-13.0, -23.0, -0.01)
    t = pd.DatetimeIndex([pd.Timestamp("2025-08-24T03:00Z")] * len(lat))
    k, kb = w.clear_sky_index(lat, np.full(len(lat), 133.0), t)
    at = {la: k[np.argmin(np.abs(lat - la))] for la in (-14.0, -16.0, -18.0)}
    assert at[-14.0] == pytest.approx(0.4, abs=0.01)
    assert at[-16.0] == pytest.approx(0.8, abs=0.01)
    assert at[-18.0] == pytest.approx(0.6, abs=0.01)
    between = (lat < -14.0) & (lat > -16.0)
    assert np.all(np.diff(k[between]) >= -1e-9)  # monotone from 0.4 up to 0.8
    assert k[np.argmin(np.abs(lat + 15.0))] == pytest.approx(0.6, abs=0.03)  # half way
    assert np.max(np.abs(np.diff(k))) < 0.02  # 0.01 degree steps: no jumps anywhere
    # 250 km beyond the last site the forecast fades out to clear sky over 100 km.
    assert k[np.argmin(np.abs(lat + 19.5))] == pytest.approx(0.6, abs=0.01)  # 167 km from the site
    assert k[np.argmin(np.abs(lat + 22.0))] == pytest.approx(1.0, abs=1e-9)  # 445 km
    np.testing.assert_allclose(kb, k, atol=0.02)


def test_site_weights_need_the_geodesics_to_the_nearest_sites_only():
    """The weights (modified Shepard over the two nearest sites, cut at the third) and the
    distance blend (the nearest) from geodesics to each point's nearest sites only, the
    sphere picking them: the same as from the geodesics to every site, on random sites
    and points, some of them nearly equidistant from two sites."""
    from strategist.model.forecast import _site_weights
    from strategist.model.geodesy import geodesic_distance_m, geodesic_distance_nearest_m

    rng = np.random.default_rng(5)
    s_lat, s_lon = rng.uniform(-38.0, -11.0, 25), rng.uniform(125.0, 142.0, 25)
    lat, lon = rng.uniform(-40.0, -9.0, 20000), rng.uniform(123.0, 144.0, 20000)
    # Points on the perpendicular bisector of two sites: ties where the sphere and the
    # ellipsoid could disagree on which is nearer.
    f = rng.uniform(0.0, 1.0, 500)
    lat = np.concatenate([lat, (s_lat[0] + s_lat[1]) / 2 + f * (s_lon[1] - s_lon[0]) * 0.1])
    lon = np.concatenate([lon, (s_lon[0] + s_lon[1]) / 2 - f * (s_lat[1] - s_lat[0]) * 0.1])
    full = geodesic_distance_m(lat[:, None], lon[:, None], s_lat[None, :], s_lon[None, :])
    near = geodesic_distance_nearest_m(lat, lon, s_lat, s_lon, 3)
    assert np.isfinite(near).sum(axis=1).min() >= 3
    np.testing.assert_array_equal(near[np.isfinite(near)], full[np.isfinite(near)])
    np.testing.assert_array_equal(near.min(axis=1), full.min(axis=1))
    np.testing.assert_array_equal(_site_weights(near / 1000.0), _site_weights(full / 1000.0))


def test_the_p10_twin_is_the_p10_forecast_made_once():
    start, end = pd.Timestamp("2025-08-23T12:00Z"), pd.Timestamp("2025-08-24T12:00Z")
    recs = solcast_records(SyntheticWeather(), *DARWIN, start, end, percentiles=True)
    w = one_site(recs)
    t = minutes(str(start), str(end))
    twin = w.with_scenario("p10")
    assert twin is w.with_scenario("p10") and w.with_scenario("p50") is w
    np.testing.assert_array_equal(sample(twin, *DARWIN, t)[0]["ghi"], sample(one_site(recs, scenario="p10"), *DARWIN, t)[0]["ghi"])


def test_wind_is_interpolated_as_a_vector():
    """Winds from 350 and from 10 degrees average to a wind from the north (an average of
    the angles would say south), slightly weaker (10 cos 10 deg)."""
    sites = [_constant_site(-14.0, 133.0, 1.0, wind=(10.0, 350.0)), _constant_site(-16.0, 133.0, 1.0, wind=(10.0, 10.0))]
    w = ForecastWeather(ForecastData(sites, source="test"))
    t = pd.DatetimeIndex([pd.Timestamp("2025-08-24T03:00Z")])
    speed, frm = w.wind([-15.0], [133.0], t)
    assert min(frm[0], 360.0 - frm[0]) < 0.5
    assert speed[0] == pytest.approx(10.0 * np.cos(np.radians(10.0)), rel=0.01)
    # ... and in time.
    site = _constant_site(-14.0, 133.0, 1.0, wind=(10.0, 350.0))
    d = site.wind_direction.copy()
    d[len(d) // 2:] = 10.0
    one = ForecastSite(site.latitude, site.longitude, site.period_start, site.period_end, ghi=site.ghi, dni=site.dni,
                       dhi=site.dhi, wind_speed=site.wind_speed, wind_direction=d)
    w1 = ForecastWeather(ForecastData([one], source="test"))
    tm = pd.DatetimeIndex([one.met_time[len(d) // 2 - 1] + (one.met_time[len(d) // 2] - one.met_time[len(d) // 2 - 1]) / 2])
    speed, frm = w1.wind([-14.0], [133.0], tm)
    assert min(frm[0], 360.0 - frm[0]) < 0.5


def test_along_track_wind_in_the_planner_tables(defaults):
    """The planner's own tables, from a uniform 8 m/s wind from the south-east (135 deg):
    the along-track component (tailwind positive) of every segment is
    ``-8 cos(heading - 135)``: -5.66 m/s driving south (a head wind), +8 driving north-west."""
    from strategist.model.problem import prepare
    from strategist.model.tables import build_tables

    event, vehicle, route = defaults
    event = event.model_copy(update={"last_day": dt.date(2025, 8, 25)})
    start, end = event_window("2025-08-24", "2025-08-25")
    sites = route_sites(route, 1500.0)
    obj = set_site_wind(solcast_multisite(SyntheticWeather(), sites, start, end, percentiles=False),
                        [8.0] * len(sites), [135.0] * len(sites))
    w = read_forecast(obj, max_distance_km=None)
    speed, frm = w.wind([-20.0, -30.0], [133.0, 135.0], pd.DatetimeIndex(["2025-08-24T03:00Z"] * 2))
    np.testing.assert_allclose(speed, 8.0, rtol=1e-9)
    np.testing.assert_allclose(frm, 135.0, atol=1e-6)
    pb = prepare(event, vehicle, route, w)
    tb = build_tables(pb.grid, pb.calendar, w, vehicle, pb.settings)
    knots = tb.clock_knots_s
    cum = tb.values[: pb.grid.n_segments, :, tb.output_index("wind")]
    mean_wind = (cum[:, -1] - cum[:, 0]) / (knots[-1] - knots[0])
    hand = -8.0 * np.cos(np.radians(pb.grid.seg_heading_deg - 135.0))
    np.testing.assert_allclose(mean_wind, hand, atol=1e-6)
    south = np.abs(((pb.grid.seg_heading_deg - 180.0) + 180.0) % 360.0 - 180.0) < 2.0
    assert south.any()
    np.testing.assert_allclose(mean_wind[south], -8.0 * np.cos(np.radians(45.0)), atol=0.3)
