"""The shipped events, placing an event on any route, and the timed finish (no solves)."""

from __future__ import annotations

import argparse
import datetime as dt
from pathlib import Path

import numpy as np
import pytest

from strategist.cli._inputs import add_input_arguments, load_inputs
from strategist.config import EventConfig, default_config, load_event, load_vehicle
from strategist.model.problem import prepare
from strategist.errors import InputError
from strategist.iotools.places import Place, read_places
from strategist.model.geodesy import geodesic_distance_m
from strategist.model.matching import (event_on_route, event_with_places, is_finish_name, match_places, place_on_route,
                                       stops_and_finish_from_places)
from strategist.model.route import load_route, route_from_points

EVENTS = Path(__file__).resolve().parents[1] / "configs" / "events"
COMMON = ["Katherine", "Tennant Creek", "Barrow Creek", "Alice Springs", "Coober Pedy", "Glendambo", "Port Augusta"]
# ROUTE-FACTS.md: the stops that differ by year, and the dates.
SHIPPED = {
    "bwsc-2017.toml": ("Dunmarra", "Kulgera", dt.datetime(2017, 10, 8, 8, 30), dt.date(2017, 10, 15)),
    "bwsc-2019.toml": ("Daly Waters", "Kulgera", dt.datetime(2019, 10, 13, 8, 30), dt.date(2019, 10, 20)),
    "bwsc-2023.toml": ("Daly Waters", "Kulgera", dt.datetime(2023, 10, 22, 8, 30), dt.date(2023, 10, 29)),
    "bwsc-2025.toml": ("Daly Waters", "Erldunda", dt.datetime(2025, 8, 24, 8, 30), dt.date(2025, 8, 31)),
}


def _args(*argv: str) -> argparse.Namespace:
    p = argparse.ArgumentParser()
    add_input_arguments(p)
    return p.parse_args(list(argv))


@pytest.fixture(scope="module")
def route_2017(route_2017_path):
    return load_route(route_2017_path)


def _meridian_route(n=101):
    """About 111 km straight south from (-12.5, 131.0), flat."""
    lat = -12.5 - 0.01 * np.arange(n)
    return route_from_points(lat, np.full(n, 131.0), np.full(n, 20.0), name="meridian")


# ----------------------------------------------------------------------- shipped events
@pytest.mark.parametrize("fname", sorted(SHIPPED))
def test_shipped_event_loads_with_nine_stops_in_order(fname):
    second, sixth, start, last_day = SHIPPED[fname]
    e = load_event(EVENTS / fname)
    assert (e.start, e.last_day, e.timezone) == (start, last_day, "Australia/Darwin")
    names = [s.name for s in e.control_stops]
    assert len(names) == 9
    assert names == COMMON[:1] + [second] + COMMON[1:4] + [sixth] + COMMON[4:]
    kms = [s.km for s in e.control_stops]
    assert kms == sorted(kms) and 300 < kms[0] and kms[-1] < 2800
    assert all(s.lat is not None and s.lon is not None and s.duration_min == 30 for s in e.control_stops)
    assert e.finish_km is None and e.finish_lat is None


def test_default_event_is_the_seed_papers_not_the_real_2025():
    assert default_config("event").name == "montalto-2026.toml"
    seed, real = load_event(), load_event(EVENTS / "bwsc-2025.toml")
    assert seed.start == real.start
    assert [s.km for s in seed.control_stops][-4:-2] == [1766, 2179]  # the paper's Kulgera
    assert "Erldunda" in [s.name for s in real.control_stops]
    assert "Kulgera" not in [s.name for s in real.control_stops]


@pytest.mark.parametrize("fname", sorted(SHIPPED))
def test_shipped_event_on_the_2017_route_lands_near_its_coordinates(route_2017, fname):
    e = load_event(EVENTS / fname)
    moved = event_on_route(e, route_2017, source=fname)
    for old, new in zip(e.control_stops, moved.control_stops):
        lat, lon = route_2017.position_at(np.array([new.km * 1000.0]))
        off = float(geodesic_distance_m(lat[0], lon[0], new.lat, new.lon))
        assert off < 3000.0, (new.name, off)
        assert abs(new.km - old.km) < 6.0, (new.name, old.km, new.km)  # the two routes differ by ~4 km
        assert (new.name, new.duration_min, new.closes) == (old.name, old.duration_min, old.closes)
    assert [s.km for s in moved.control_stops] == sorted(s.km for s in moved.control_stops)


def test_shipped_event_km_are_the_embedded_routes_towns(defaults):
    # The events' km are those of the same towns on the embedded route (its waypoints).
    towns = dict(defaults[2].places)
    for fname in SHIPPED:
        for s in load_event(EVENTS / fname).control_stops:
            assert s.km * 1000.0 == pytest.approx(towns[s.name], abs=1.0), (fname, s.name)


def test_event_with_route_places_its_stops_by_coordinates(route_2017_path, tmp_path):
    # A closing time and a longer stop survive the move; without --route the km stay.
    text = (EVENTS / "bwsc-2023.toml").read_text()
    text = text.replace('name = "Alice Springs"\nkm = 1495.5\nlat = -23.698\nlon = 133.8807\nduration_min = 30',
                        'name = "Alice Springs"\nkm = 1495.5\nlat = -23.698\nlon = 133.8807\nduration_min = 45\n'
                        'closes = 2023-10-25T17:00:00')
    assert "duration_min = 45" in text
    ev = tmp_path / "ev.toml"
    ev.write_text(text)
    moved = load_inputs(_args("--event", str(ev), "--route", str(route_2017_path))).event
    alice = next(s for s in moved.control_stops if s.name == "Alice Springs")
    assert 1488 < alice.km < 1495 and alice.duration_min == 45 and alice.closes == dt.datetime(2023, 10, 25, 17)
    kept = load_inputs(_args("--event", str(ev))).event
    assert [s.km for s in kept.control_stops] == [s.km for s in load_event(ev).control_stops]
    # The embedded route named explicitly: the same as not naming it.
    same = load_inputs(_args("--event", str(ev), "--route", str(default_config("route")))).event
    assert [s.km for s in same.control_stops] == [s.km for s in kept.control_stops]


def test_event_stops_off_the_route_are_named():
    route = _meridian_route()
    event = EventConfig(name="t", start=dt.datetime(2025, 8, 24, 8, 30), last_day=dt.date(2025, 8, 31),
                        control_stops=[{"name": "On", "km": 10, "lat": -12.7, "lon": 131.0},
                                       {"name": "Far", "km": 20, "lat": -12.9, "lon": 131.2}])
    with pytest.raises(InputError, match=r"'Far' is 2\d\.\d+ km from the route") as err:
        event_on_route(event, route, source="ev.toml")
    assert err.value.field == "control_stops[1] (Far)" and "ev.toml" in str(err.value)
    backwards = event.model_copy(update={"control_stops": [
        event.control_stops[0], event.control_stops[0].model_copy(update={"name": "Back", "km": 20, "lat": -12.6})]})
    with pytest.raises(InputError, match=r"'Back' lies at km 11\.\d of route 'meridian', not after"):
        event_on_route(backwards, route)
    # A stop without coordinates: the event stays as it is.
    partial = event.model_copy(update={"control_stops": [event.control_stops[0].model_copy(update={"lat": None})]})
    assert event_on_route(partial, route) is partial


# ------------------------------------------------------------------------ timed finish
def test_2017_stops_file_gives_nine_stops_and_the_finish_at_adelaide(route_2017, route_2017_path, stops_2017_path):
    places = read_places(stops_2017_path)
    adelaide_m, _ = place_on_route(route_2017, places[-1].lat, places[-1].lon)
    stops, finish_km = stops_and_finish_from_places(route_2017, places)
    assert len(stops) == 9 and "Adelaide" not in [s.name for s in stops]
    assert finish_km == pytest.approx(adelaide_m / 1000.0)
    event = load_inputs(_args("--event", str(EVENTS / "bwsc-2017.toml"), "--route", str(route_2017_path),
                              "--stops", str(stops_2017_path))).event
    assert [s.name for s in event.control_stops] == [s.name for s in stops]
    assert event.finish_km == pytest.approx(adelaide_m / 1000.0)
    grid = prepare(event, load_vehicle(), route_2017).grid
    assert grid.node_m[-1] == pytest.approx(adelaide_m) and len(grid.stop_nodes) == 9


def test_finish_rule_by_distance_and_by_name(route_2017):
    L = route_2017.length_m
    at = lambda m: tuple(float(x[0]) for x in route_2017.position_at(np.array([m])))  # noqa: E731
    first = Place("Katherine", -14.464216, 132.261955)
    for name, back_m, role in (("Gawler", 22e3, "finish"), ("Gawler", 49e3, "finish"), ("Gawler", 60e3, "stop"),
                               ("Timing line", 60e3, "finish"), ("FINISH", 500e3, "finish"),
                               ("Route end", 60e3, "finish"), ("Adelaide River", 60e3, "stop")):
        lat, lon = at(L - back_m)
        roles = [m.role for m in match_places(route_2017, [first, Place(name, lat, lon)])]
        assert roles == ["stop", role], (name, back_m)
    # Only the last place can be the finish: a mid-route "Adelaide" row is a stop.
    lat, lon = at(L - 100e3)
    roles = [m.role for m in match_places(route_2017, [Place("Adelaide", *at(L - 200e3)), Place("Stop", lat, lon)])]
    assert roles == ["stop", "stop"]


def test_finish_names():
    for n in ("Finish", "ADELAIDE", "Adelaide (timing line)", "timing-line", "Route end", "finish line"):
        assert is_finish_name(n), n
    for n in ("Bend", "Endeavour", "Port Augusta", "Adelaide River", "Finishing school"):
        assert not is_finish_name(n), n


def test_stops_file_sets_the_finish_on_a_synthetic_route():
    route = _meridian_route()
    event = EventConfig(name="t", start=dt.datetime(2025, 8, 24, 8, 30), last_day=dt.date(2025, 8, 31),
                        finish_lat=-13.4, finish_lon=131.0)
    lat, lon = route.position_at(np.array([40e3, 90e3]))
    out = event_with_places(event, route, [Place("Mid", lat[0], lon[0]), Place("Timing line", lat[1], lon[1])])
    assert [s.name for s in out.control_stops] == ["Mid"]
    assert out.finish_km == pytest.approx(90.0, abs=1e-3) and out.finish_lat is None and out.finish_lon is None


def test_finish_lat_lon_ends_the_grid_there():
    route = _meridian_route()
    lat, lon = route.position_at(np.array([80e3]))
    event = EventConfig(name="t", start=dt.datetime(2025, 8, 24, 8, 30), last_day=dt.date(2025, 8, 31),
                        control_stops=[{"name": "A", "km": 30.0}], finish_lat=float(lat[0]), finish_lon=float(lon[0]))
    grid = prepare(event, load_vehicle(), route).grid
    assert grid.node_m[-1] == pytest.approx(80e3, abs=0.5)
    assert route.length_m > 105e3


def test_finish_lat_lon_on_the_2017_route(route_2017):
    # The timing line 22 km before the route's end, by coordinates, on the 2017 event.
    L = route_2017.length_m
    lat, lon = route_2017.position_at(np.array([L - 22e3]))
    event = load_event(EVENTS / "bwsc-2017.toml")
    event = event_on_route(event, route_2017).model_copy(update={"finish_lat": float(lat[0]),
                                                                 "finish_lon": float(lon[0])})
    grid = prepare(event, load_vehicle(), route_2017).grid
    assert grid.node_m[-1] == pytest.approx(L - 22e3, abs=1.0) and len(grid.stop_nodes) == 9


@pytest.mark.parametrize("extra, field, match", [
    ("finish_lat = -34.7", "finish_lon", "give both finish_lat and finish_lon"),
    ("finish_lon = 138.6", "finish_lat", "give both finish_lat and finish_lon"),
    ("finish_lat = -134.7\nfinish_lon = 138.6", "finish_lat", "greater than or equal to -90"),
    ("finish_lat = -34.7\nfinish_lon = 238.6", "finish_lon", "less than or equal to 180"),
    ("finish_lat = -34.7\nfinish_lon = 138.6\nfinish_km = 2990", "finish_km", "not both"),
    ('finish_lat = "south"\nfinish_lon = 138.6', "finish_lat", "valid number"),
])
def test_bad_finish_coordinates_are_named(tmp_path, extra, field, match):
    text = (EVENTS / "bwsc-2017.toml").read_text().replace("start_soc = 0.95", "start_soc = 0.95\n" + extra)
    p = tmp_path / "ev.toml"
    p.write_text(text)
    with pytest.raises(InputError, match=match) as err:
        load_event(p)
    assert err.value.field == field and str(p) in str(err.value)


def test_finish_off_the_route_is_named():
    route = _meridian_route()
    event = EventConfig(name="t", start=dt.datetime(2025, 8, 24, 8, 30), last_day=dt.date(2025, 8, 31),
                        finish_lat=-34.7, finish_lon=138.6)
    with pytest.raises(InputError, match=r"'finish' is \d+\.\d+ km from the route.*finish_lat -34.7") as err:
        prepare(event, load_vehicle(), route)
    assert err.value.field == "finish_lat"
    at_start = event.model_copy(update={"finish_lat": -12.5, "finish_lon": 131.0})
    with pytest.raises(InputError, match="its start") as err:
        prepare(at_start, load_vehicle(), route)
    assert err.value.field == "finish_lat"
