"""Places and GPS fixes onto the route: nearest segment, control stops, the tracker."""

from __future__ import annotations

import datetime as dt

import numpy as np
import pyproj
import pytest

from strategist.config import EventConfig
from strategist.errors import InputError
from strategist.estimator.tracker import RouteTracker
from strategist.iotools.places import Place, read_places
from strategist.model.matching import match_places, place_on_route, route_index, stops_from_places
from strategist.model.route import build_grid, load_route, route_from_points

GEOD = pyproj.Geod(ellps="WGS84")

# ROUTE-FACTS.md: km from Darwin (ranges as stated there).
FACTS_KM = {
    "Katherine": (316, 322), "Dunmarra": (631, 634), "Tennant Creek": (987, 989), "Barrow Creek": (1211, 1214),
    "Alice Springs": (1493, 1498), "Kulgera": (1766, 1771), "Coober Pedy": (2179, 2183), "Glendambo": (2432, 2436),
    "Port Augusta": (2720, 2725),
}


@pytest.fixture(scope="module")
def route_2017(route_2017_path):
    return load_route(route_2017_path)


def _line(lat0, lon0, az, length_m, step_m):
    """Points along a geodesic (pyproj, independent of the matcher)."""
    d = np.arange(0.0, length_m + 1e-9, step_m)
    lon, lat, _ = GEOD.fwd(np.full(d.size, lon0), np.full(d.size, lat0), np.full(d.size, az), d)
    return lat, lon


def _jitter(lat, lon, sigma_m, rng):
    """Gaussian east/north errors of sigma_m each, applied with pyproj."""
    e, n = rng.normal(0.0, sigma_m, len(lat)), rng.normal(0.0, sigma_m, len(lat))
    lo, la, _ = GEOD.fwd(lon, lat, np.degrees(np.arctan2(e, n)), np.hypot(e, n))
    return la, lo


# --------------------------------------------------------------------------- geometry
def test_nearest_segment_not_nearest_vertex():
    # A meridian with vertices 10 km apart; a point 100 m east of the middle of a segment.
    lat, lon = _line(-20.0, 133.0, 180.0, 50e3, 10e3)
    route = route_from_points(lat, lon, np.zeros_like(lat))
    foot_lon, foot_lat, _ = GEOD.fwd(133.0, -20.0, 180.0, 25e3)
    q_lon, q_lat, _ = GEOD.fwd(foot_lon, foot_lat, 90.0, 100.0)
    s, off = place_on_route(route, q_lat, q_lon)
    assert off == pytest.approx(100.0, abs=0.05)  # the nearest vertex is 5 km away
    assert s == pytest.approx(25e3, abs=0.5)


def test_stop_matches_agree_with_a_local_projection(route_2017, stops_2017_path):
    # Reference: an azimuthal equidistant projection centred on each place (pyproj), with
    # a brute-force 2-D distance to every segment of the route.
    for p in read_places(stops_2017_path):
        proj = pyproj.Proj(proj="aeqd", lat_0=p.lat, lon_0=p.lon, ellps="WGS84")
        x, y = proj(route_2017.lon, route_2017.lat)
        x0, y0, dx, dy = x[:-1], y[:-1], np.diff(x), np.diff(y)
        t = np.clip(-(x0 * dx + y0 * dy) / (dx * dx + dy * dy), 0, 1)
        dist = np.hypot(x0 + t * dx, y0 + t * dy)
        k = int(np.argmin(dist))
        ref_s = route_2017.distance_m[k] + t[k] * (route_2017.distance_m[k + 1] - route_2017.distance_m[k])
        s, off = place_on_route(route_2017, p.lat, p.lon)
        assert off == pytest.approx(dist[k], abs=1.0), p.name
        assert s == pytest.approx(ref_s, abs=5.0), p.name


def test_2017_control_stops_at_their_route_facts_km(route_2017, route_2017_path, stops_2017_path):
    # ROUTE-FACTS km were measured on a sphere (haversine, R = 6371 km: the data README's
    # "about 3,004 km"); the route's distances are WGS84 geodesics. Accept either
    # convention, plus 1.5 km for where a town's coordinates sit.
    raw = np.loadtxt(route_2017_path, delimiter=",")
    la, lo = np.radians(raw[:, 0]), np.radians(raw[:, 1])
    hav = 2 * 6371e3 * np.arcsin(np.sqrt(np.sin(np.diff(la) / 2) ** 2
                                         + np.cos(la[:-1]) * np.cos(la[1:]) * np.sin(np.diff(lo) / 2) ** 2))
    ratio = route_2017.length_m / hav.sum()
    assert 0.99 < ratio < 1.0
    stops = stops_from_places(route_2017, read_places(stops_2017_path))
    assert [s.name for s in stops] == list(FACTS_KM)  # Adelaide is the finish, not a stop
    found = {}
    for s in stops:
        lo_km, hi_km = FACTS_KM[s.name]
        found[s.name] = round(s.km, 2)
        assert lo_km * ratio - 1.5 <= s.km <= hi_km + 1.5, (s.name, s.km)
        assert s.duration_min == 30 and s.lat is not None
    print("stop km:", found)
    assert [s.km for s in stops] == sorted(s.km for s in stops)
    # They make a valid event and a planning grid.
    event = EventConfig(name="BWSC 2017", start=dt.datetime(2017, 10, 8, 8, 30), last_day=dt.date(2017, 10, 15),
                        control_stops=stops)
    grid = build_grid(route_2017, step_m=10e3, stops_m=[s.km * 1000 for s in event.control_stops],
                      stop_names=[s.name for s in stops], stop_duration_s=[1800.0] * len(stops), car_max_speed_ms=30.0)
    assert len(grid.stop_nodes) == 9
    roles = [m.role for m in match_places(route_2017, read_places(stops_2017_path))]
    assert roles == ["stop"] * 9 + ["finish"]


def test_places_off_the_route_are_named(route_2017):
    # Daly Waters (ROUTE-FACTS) lies ~2 km off the highway: fine at the default 3 km,
    # an error at 1 km. Uluru is ~200 km away.
    daly = Place("Daly Waters", -16.2539, 133.3722)
    (stop,) = stops_from_places(route_2017, [daly])
    assert 584 * 0.9975 - 1.5 <= stop.km <= 588 + 1.5
    with pytest.raises(InputError, match=r"'Daly Waters' is 2\.\d+ km from the route \(tolerance 1\.00 km\)"):
        stops_from_places(route_2017, [daly], max_offset_m=1000.0)
    with pytest.raises(InputError, match=r"row 4 \(Uluru\).*'Uluru' is \d{3}\.\d+ km from the route") as err:
        stops_from_places(route_2017, [Place("Katherine", -14.464216, 132.261955),
                                       Place("Uluru", -25.3444, 131.0369, row=4, source="stops.csv")])
    assert "stops.csv" in str(err.value)


def _out_and_back():
    """5 km north, a 40 m step east, 5 km south, parallel to the way out."""
    lat1, lon1 = _line(-20.0, 133.0, 0.0, 5000.0, 50.0)
    lon_e, lat_e, _ = GEOD.fwd(lon1[-1], lat1[-1], 90.0, 40.0)
    lat2, lon2 = _line(lat_e, lon_e, 180.0, 5000.0, 50.0)
    return route_from_points(np.r_[lat1, lat2], np.r_[lon1, lon2], np.zeros(lat1.size * 2))


def test_route_passing_near_itself():
    route = _out_and_back()
    idx = route_index(route)
    q_lon, q_lat, _ = GEOD.fwd(133.0, -20.0, 0.0, 2000.0)  # on the way out, 40 m from the way back
    passes = idx.passes(q_lat, q_lon, 100.0)
    assert len(passes) == 2
    assert passes[0].distance_m == pytest.approx(2000.0, abs=1.0) and passes[0].offset_m < 0.5
    assert passes[1].distance_m == pytest.approx(5040.0 + 3000.0, abs=2.0)
    assert passes[1].offset_m == pytest.approx(40.0, abs=0.5)
    # A place on the way back, listed after one near the turn: the later pass is taken.
    s, _ = place_on_route(route, q_lat, q_lon, after_m=4000.0)
    assert s == pytest.approx(8040.0, abs=2.0)


# ---------------------------------------------------------------------------- tracker
def _drive(route, s0, n, v=20.0, park_at=1500, park_s=600, a=0.8):
    """True distance and speed at 1 Hz: accelerate, cruise at v, stop, park, go again."""
    k = np.arange(n, dtype=float)
    speed = np.minimum(v, a * k)
    speed = np.minimum(speed, np.where(k < park_at, a * (park_at - k), np.inf))
    speed[(k >= park_at) & (k < park_at + park_s)] = 0.0
    after = k >= park_at + park_s
    speed[after] = np.minimum(speed[after], a * (k[after] - park_at - park_s))
    s = s0 + np.concatenate([[0.0], np.cumsum(0.5 * (speed[1:] + speed[:-1]))])
    return s, speed


@pytest.mark.parametrize("gps_speed", [False, True])
def test_tracker_on_the_2017_route_with_noise_parking_and_outliers(route_2017, gps_speed):
    rng = np.random.default_rng(2017)
    n, noise = 6000, 10.0
    s_true, v_true = _drive(route_2017, 300e3, n)  # through Katherine (km ~315), with a 10 min stop
    lat, lon = route_2017.position_at(s_true)
    lat, lon = _jitter(lat, lon, noise, rng)
    # Off-route outliers (0.3-5 km in any direction) and on-road jumps 800 m ahead (multipath).
    outliers = rng.choice(np.arange(30, n), 120, replace=False)
    lo_, la_, _ = GEOD.fwd(lon[outliers], lat[outliers], rng.uniform(0, 360, 120), rng.uniform(300, 5000, 120))
    lat[outliers], lon[outliers] = la_, lo_
    jumps = rng.choice(np.setdiff1d(np.arange(30, n), outliers), 20, replace=False)
    lat[jumps], lon[jumps] = route_2017.position_at(s_true[jumps] + 800.0)
    times = np.arange(n, dtype=float)
    tracker = RouteTracker(route_2017, noise_m=noise)
    speeds = np.abs(v_true + rng.normal(0.0, 0.3, n)) if gps_speed else None
    res = tracker.track(times, lat, lon, speeds)
    d = np.array([r.distance_m for r in res])
    good = np.setdiff1d(np.arange(n), np.r_[outliers, jumps])
    err = np.abs(d[good] - s_true[good])
    print(f"tracker ({'with' if gps_speed else 'without'} GPS speed): median error {np.median(err):.1f} m, 95th percentile {np.percentile(err, 95):.1f} m, "
          f"max {err.max():.1f} m")
    assert np.median(err) < 50.0 and np.percentile(err, 95) < 50.0
    # Progress never goes back by more than the noise.
    assert np.diff(d).min() >= -noise
    # Every outlier rejected, with a reason; (almost) every good fix accepted.
    for k in outliers:  # off the road; a few land near the road again, but far ahead or behind
        r = res[k]
        assert not r.accepted, r
        if r.code == "off_route":
            assert f"{r.offset_m:.0f} m from the route" in r.reason and r.offset_m > 100.0
        else:
            assert r.code == "jump" and abs(r.raw_distance_m - s_true[k]) > 100.0, r
    assert sum(res[k].code == "off_route" for k in outliers) > 0.8 * len(outliers)
    for k in jumps:
        assert not res[k].accepted and res[k].code == "jump" and "implausible jump" in res[k].reason, res[k]
    assert np.mean([res[k].accepted for k in good]) > 0.99
    # Parked 10 min: the estimate stays on the spot, without creeping.
    parked = np.arange(1500 + 60, 1500 + 600)
    spot = s_true[1500]
    assert np.abs(d[parked] - spot).max() < 3 * noise
    assert abs(d[parked[-1]] - d[parked[0]]) < noise


def test_tracker_parked_from_the_start_does_not_creep(route_2017):
    rng = np.random.default_rng(7)
    lat0, lon0 = route_2017.position_at(np.full(3600, 1_000_000.0))
    lat, lon = _jitter(lat0, lon0, 15.0, rng)
    for speeds in (None, np.abs(rng.normal(0.0, 0.3, 3600))):
        tr = RouteTracker(route_2017, noise_m=15.0)
        d = np.array([r.distance_m for r in tr.track(np.arange(3600.0), lat, lon, speeds)])
        assert np.abs(d - 1e6).max() < 45.0
        assert abs(d[-600:].mean() - d[60:660].mean()) < 15.0  # the first and last 10 minutes
        assert np.diff(d).min() >= -15.0


def test_tracker_follows_the_right_pass_of_an_out_and_back_route():
    route = _out_and_back()
    rng = np.random.default_rng(3)
    s_true = np.arange(0.0, route.length_m - 50.0, 15.0)  # 15 m/s at 1 Hz
    lat, lon = _jitter(*route.position_at(s_true), 8.0, rng)
    tr = RouteTracker(route, noise_m=8.0, max_offset_m=60.0)
    res = tr.track(np.arange(s_true.size, dtype=float), lat, lon)
    d = np.array([r.distance_m for r in res])
    err = np.abs(d - s_true)
    assert np.median(err) < 15.0 and err.max() < 60.0  # never on the other leg (thousands of m away)
    assert np.diff(d).min() >= -8.0
    # A first fix where both legs are near: the hint picks the way back.
    q_lon, q_lat, _ = GEOD.fwd(133.0, -20.0, 0.0, 2000.0)
    q_lon, q_lat, _ = GEOD.fwd(q_lon, q_lat, 90.0, 20.0)  # halfway between the legs
    assert RouteTracker(route, initial_distance_m=8000.0).update(0.0, q_lat, q_lon).raw_distance_m == \
        pytest.approx(8040.0, abs=5.0)


def test_tracker_reasons_and_reacquisition(route_2017):
    tr = RouteTracker(route_2017)
    # Far from any road before the first fix on the route: not acquired.
    r = tr.update(0.0, -20.0, 128.0)
    assert not r.accepted and r.code == "off_route" and "not acquired" in r.reason and np.isnan(r.distance_m)
    lat, lon = route_2017.position_at(np.array([500e3, 500.02e3, 520e3, 520.02e3, 520.04e3, 520.06e3, 520.08e3]))
    assert tr.update(1.0, lat[0], lon[0]).code == "acquired"
    assert tr.update(2.0, lat[1], lon[1]).accepted
    r = tr.update(2.0, lat[1], lon[1])
    assert not r.accepted and r.code == "time"
    assert tr.update(3.0, float("nan"), lon[1]).code == "invalid"
    # Towed 20 km ahead: rejected as a jump at first, then re-acquired after 5 agreeing fixes.
    codes = [tr.update(10.0 + k, lat[2 + k], lon[2 + k]).code for k in range(5)]
    assert codes == ["jump"] * 4 + ["acquired"]
    assert tr.distance_m == pytest.approx(520.08e3, abs=5.0)
    # Datetimes work as times.
    t0 = dt.datetime(2017, 10, 9, 8, 0, tzinfo=dt.timezone.utc)
    tr2 = RouteTracker(route_2017)
    assert tr2.update(t0, lat[0], lon[0]).accepted
    assert tr2.update(t0 + dt.timedelta(seconds=1), lat[1], lon[1]).time_s - t0.timestamp() == pytest.approx(1.0)


def test_the_distance_to_the_nearest_vertex_bounds_the_offset_from_the_route():
    """The estimator refuses a record only if the k-d tree's nearest vertex is beyond its
    tolerance, then measures the offset: sound because no place is farther from the route
    than from its nearest vertex (random places near and far from the embedded route)."""
    idx = route_index(load_route())
    rng = np.random.default_rng(2)
    lat = np.concatenate([rng.uniform(-35.0, -12.0, 300), idx.route.lat[::97] + rng.normal(0.0, 0.02, len(idx.route.lat[::97]))])
    lon = np.concatenate([rng.uniform(128.0, 140.0, 300), idx.route.lon[::97] + rng.normal(0.0, 0.02, len(idx.route.lon[::97]))])
    for la, lo in zip(lat, lon):
        assert idx.nearest(la, lo).offset_m <= idx.vertex_distance_m(la, lo) + 1e-6
