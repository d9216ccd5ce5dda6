"""Route cleaning and the planning grid, on the embedded default and the real 2017 route."""

from __future__ import annotations

import numpy as np
import pytest

from strategist.errors import InputError
from strategist.model.geodesy import geodesic_distance_m
from strategist.model.route import build_grid, load_route


def test_embedded_default_route(defaults):
    _, vehicle, route = defaults
    assert route.length_m == pytest.approx(3000e3)
    # Known elevations at the towns (ROUTE-FACTS) survive smoothing within tens of metres.
    for name, km, elev in (("Tennant Creek", 988.0, 370.0), ("Alice Springs", 1495.5, 580.0), ("Coober Pedy", 2181.0, 220.0)):
        assert route.altitude_at(km * 1000) == pytest.approx(elev, abs=40.0), name
    assert route.elevation_report.max_grade_clean < 0.06
    # Limits: towns 60 km/h, open NT road 130, SA 110.
    assert route.speed_limit_at(1495.5e3) * 3.6 == pytest.approx(60.0)
    assert route.speed_limit_at(1100e3) * 3.6 == pytest.approx(130.0)
    assert route.speed_limit_at(2100e3) * 3.6 == pytest.approx(110.0)


def test_2017_route_is_cleaned(route_2017_path):
    route = load_route(route_2017_path)
    raw = np.loadtxt(route_2017_path, delimiter=",")
    assert len(raw) == 16818
    # Geodesic length of the raw polyline (WGS84), recomputed independently here.
    assert route.length_m == pytest.approx(geodesic_distance_m(raw[:-1, 0], raw[:-1, 1], raw[1:, 0], raw[1:, 1]).sum(), rel=1e-9)
    assert 2990e3 < route.length_m < 3010e3
    rep = route.elevation_report
    assert rep.steps_over_10pct_raw == 22 and rep.steps_over_10pct_clean <= 2
    assert rep.outliers_replaced >= 1
    # The -142 m fault is gone; the profile stays near the raw one elsewhere.
    assert route.alt_m.min() > -20.0
    i = np.argmin(raw[:, 2])
    assert raw[i, 2] < -100 and route.alt_m[np.argmin(np.abs(route.distance_m - route.distance_m[i]))] > -20.0
    assert np.median(np.abs(route.alt_m - route.alt_raw_m)) < 2.0


def test_grid_snaps_to_stops_limits_and_finish(defaults):
    event, vehicle, route = defaults
    stops = [s.km * 1000 for s in event.control_stops]
    grid = build_grid(route, step_m=3000.0, stops_m=stops, stop_names=[s.name for s in event.control_stops],
                      stop_duration_s=[1800.0] * len(stops), car_max_speed_ms=vehicle.max_speed_ms)
    for s, k in zip(stops, grid.stop_nodes):
        assert grid.node_m[k] == s
    assert grid.node_m[0] == 0 and grid.node_m[-1] == route.length_m
    assert grid.seg_length_m.max() < 3000.0 * 1.5
    # Every limit change is a node: each segment has one posted limit.
    changes = route.limit_changes_m()
    assert np.all(np.min(np.abs(changes[:, None] - grid.node_m[None, :]), axis=1) < 100.0 + 1e-6)
    assert np.all(grid.seg_limit_ms <= vehicle.max_speed_ms + 1e-12)
    # Segment slopes are the elevation differences of the cleaned profile.
    rise = np.diff(route.altitude_at(grid.node_m))
    assert np.allclose(grid.seg_slope * grid.seg_length_m, rise, atol=1e-6)


def test_grid_rejects_stops_off_the_route(defaults):
    _, vehicle, route = defaults
    with pytest.raises(InputError, match="not on the route"):
        build_grid(route, step_m=3000.0, stops_m=[3500e3], stop_names=["Nowhere"], stop_duration_s=[1800.0],
                   car_max_speed_ms=vehicle.max_speed_ms)


def test_csv_with_header_and_limits(tmp_path):
    lat = np.linspace(-12.5, -13.5, 50)
    lines = ["lat, lon, alt_m, speed_limit_kmh"] + [f"{a:.5f}, 131.0, {20 + i:.1f}, {60 if i < 10 else 110}"
                                                      for i, a in enumerate(lat)]
    p = tmp_path / "r.csv"
    p.write_text("\n".join(lines) + "\n")
    route = load_route(p)
    assert route.speed_limit_at(1000.0) * 3.6 == pytest.approx(60.0)
    assert route.speed_limit_at(route.length_m - 10.0) * 3.6 == pytest.approx(110.0)
    assert route.length_m == pytest.approx(111e3, rel=0.01)  # one degree of latitude


@pytest.mark.parametrize("text, match", [
    ("lat,lon,alt\n-12.1,131.0,10\n-12.2,abc,11\n", "row 3: 'abc' is not a number"),
    ("latitude,longitude\n-12.1,131\n-12.2,131\n", "no column for alt_m"),
    ("-12.1,131.0,10\n-12.2,131.0\n", "row 2: 2 column"),
    ("", "empty file"),
    ("131.0,-12.1,10\n131.1,-12.2,10\n", "latitude 131.0 out of range"),
])
def test_bad_route_files(tmp_path, text, match):
    p = tmp_path / "bad.csv"
    p.write_text(text)
    with pytest.raises(InputError, match=match) as err:
        load_route(p)
    assert str(p) in str(err.value)
