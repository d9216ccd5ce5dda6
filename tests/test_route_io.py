"""Route readers: GPX (gpxpy), CSV/TSV variants, speed-limit tables, named places."""

from __future__ import annotations

import numpy as np
import pytest

from strategist.errors import InputError
from strategist.iotools.places import read_places
from strategist.iotools.speed_limits import SpeedRange, apply_speed_limits, read_speed_limits
from strategist.model.geodesy import geodesic_distance_m
from strategist.model.route import load_route

gpxpy = pytest.importorskip("gpxpy")
import gpxpy.gpx  # noqa: E402


def _meridian_points(n=101, lat0=-12.5, dlat=0.01, lon=131.0):
    """A straight north-south line: n points dlat apart (about 1.1 km), rising altitude."""
    lat = lat0 - dlat * np.arange(n)
    alt = 20.0 + 0.5 * np.arange(n)
    return lat, np.full(n, lon), alt


def _write_gpx(path, segments, *, kind="track", name="test route"):
    gpx = gpxpy.gpx.GPX()
    if kind == "track":
        trk = gpxpy.gpx.GPXTrack(name=name)
        gpx.tracks.append(trk)
        for lat, lon, alt in segments:
            seg = gpxpy.gpx.GPXTrackSegment()
            seg.points.extend(gpxpy.gpx.GPXTrackPoint(float(a), float(b), elevation=None if c is None else float(c))
                              for a, b, c in zip(lat, lon, alt))
            trk.segments.append(seg)
    else:
        rte = gpxpy.gpx.GPXRoute(name=name)
        gpx.routes.append(rte)
        for lat, lon, alt in segments:
            rte.points.extend(gpxpy.gpx.GPXRoutePoint(float(a), float(b), elevation=float(c))
                              for a, b, c in zip(lat, lon, alt))
    path.write_text(gpx.to_xml())
    return path


# --------------------------------------------------------------------------------- GPX
def test_gpx_round_trip_of_the_2017_route(route_2017_path, tmp_path):
    raw = np.loadtxt(route_2017_path, delimiter=",")
    csv_route = load_route(route_2017_path)
    # Three track segments; each later one repeats the previous segment's last point, as
    # GPS loggers do (a repeated point adds no distance).
    cuts = [0, 5000, 11000, len(raw)]
    segments = [raw[max(a - 1, 0):b].T for a, b in zip(cuts[:-1], cuts[1:])]
    path = _write_gpx(tmp_path / "bwsc.gpx", segments)
    route = load_route(path)
    assert route.source == str(path) and route.name == "test route"
    # Same distance as the CSV route, and as the raw polyline's geodesic length.
    reference = geodesic_distance_m(raw[:-1, 0], raw[:-1, 1], raw[1:, 0], raw[1:, 1]).sum()
    assert route.length_m == pytest.approx(csv_route.length_m, rel=1e-3)
    assert route.length_m == pytest.approx(reference, rel=1e-3)
    # Elevation per point survives: the raw profile is the file's third column.
    assert len(route.alt_raw_m) == len(csv_route.alt_raw_m)
    np.testing.assert_allclose(route.alt_raw_m, csv_route.alt_raw_m, atol=1e-6)
    assert route.lat[0] == raw[0, 0] and route.lon[-1] == raw[-1, 1]


def test_gpx_segments_are_joined_in_order(tmp_path):
    lat, lon, alt = _meridian_points()
    first, second = (lat[:51], lon[:51], alt[:51]), (lat[51:], lon[51:], alt[51:])
    route = load_route(_write_gpx(tmp_path / "two.gpx", [first, second]))
    assert np.all(np.diff(route.lat) < 0)  # southwards all the way: segment 1 then segment 2
    expected = geodesic_distance_m(lat[0], lon[0], lat[-1], lon[-1])  # straight along a meridian
    assert route.length_m == pytest.approx(float(expected), rel=1e-9)


def test_gpx_route_points_and_missing_elevations(tmp_path):
    lat, lon, alt = _meridian_points()
    route = load_route(_write_gpx(tmp_path / "rte.gpx", [(lat, lon, alt)], kind="route"))
    assert route.length_m == pytest.approx(float(geodesic_distance_m(lat[0], lon[0], lat[-1], lon[-1])), rel=1e-9)
    # A few points without <ele>: filled by the cleaning, from their neighbours.
    holes = alt.astype(object)
    holes[[10, 11, 50]] = None
    route = load_route(_write_gpx(tmp_path / "holes.gpx", [(lat, lon, holes)]))
    assert np.isnan(route.alt_raw_m[10]) and np.isfinite(route.alt_m).all()
    assert route.alt_m[50] == pytest.approx(alt[50], abs=2.0)


def test_gpx_waypoints_as_places(tmp_path):
    from strategist.iotools.gpx import read_gpx_places

    p = tmp_path / "stops.gpx"
    p.write_text('<gpx version="1.1" creator="t"><wpt lat="-14.464216" lon="132.261955"><name>Katherine</name></wpt>'
                 '<wpt lat="-19.657682" lon="134.188508"><name> Tennant Creek </name></wpt>'
                 '<wpt lat="-20" lon="134"></wpt></gpx>')
    assert [(q.name, q.lat, q.lon) for q in read_gpx_places(p)] == [("Katherine", -14.464216, 132.261955),
                                                                    ("Tennant Creek", -19.657682, 134.188508)]


def test_bad_gpx_files(tmp_path):
    lat, lon, alt = _meridian_points()
    cases = {
        "waypoints.gpx": ('<gpx version="1.1" creator="t"><wpt lat="-12.5" lon="131.0"><name>A</name></wpt></gpx>',
                          "no track or route points"),
        "noele.gpx": (None, "no elevation"),
        "badlat.gpx": ('<gpx version="1.1" creator="t"><trk><trkseg>\n<trkpt lat="-12.5" lon="131"><ele>1</ele></trkpt>\n'
                       '<trkpt lat="south" lon="131"><ele>1</ele></trkpt>\n</trkseg></trk></gpx>', "line 3"),
        "notxml.gpx": ("lat,lon,alt\n-12.5,131,1\n", "not valid GPX"),
        "one.gpx": ('<gpx version="1.1" creator="t"><trk><trkseg><trkpt lat="-12.5" lon="131"><ele>1</ele></trkpt>'
                    '</trkseg></trk></gpx>', "only 1 track point"),
    }
    for name, (text, match) in cases.items():
        p = tmp_path / name
        if text is None:
            _write_gpx(p, [(lat, lon, [None] * len(lat))])
        else:
            p.write_text(text)
        with pytest.raises(InputError, match=match) as err:
            load_route(p)
        assert str(p) in str(err.value), name
    with pytest.raises(InputError, match="file not found"):
        load_route(tmp_path / "missing.gpx")


# --------------------------------------------------------------------------- CSV / TSV
def _table(lat, lon, alt, delim, header=None, limit=None, fmt="{:.6f}"):
    rows = [] if header is None else [delim.join(header)]
    for k in range(len(lat)):
        f = [fmt.format(lat[k]), fmt.format(lon[k]), f"{alt[k]:.2f}"]
        if limit is not None:
            f.append(f"{limit[k]:g}")
        rows.append(delim.join(f))
    return "\n".join(rows)


def test_tsv_semicolon_whitespace_and_headerless_csv_read_the_same(tmp_path):
    lat, lon, alt = _meridian_points()
    expected = float(geodesic_distance_m(lat[0], lon[0], lat[-1], lon[-1]))
    files = {
        "plain.csv": _table(lat, lon, alt, ","),
        "header.csv": _table(lat, lon, alt, ", ", header=["Latitude", "Longitude", "Elevation"]),
        "route.tsv": _table(lat, lon, alt, "\t", header=["lat", "lon", "alt_m"]),
        "noheader.tsv": _table(lat, lon, alt, "\t"),
        "semi.csv": _table(lat, lon, alt, ";", header=["lat", "lon", "alt"]),
        "spaces.txt": "# surveyed 2024\n\n" + _table(lat, lon, alt, "   "),
    }
    for name, text in files.items():
        p = tmp_path / name
        p.write_text(text)  # no trailing newline, like the published files
        route = load_route(p)
        assert route.length_m == pytest.approx(expected, rel=1e-6), name
        np.testing.assert_allclose(route.alt_raw_m, alt, atol=0.006, err_msg=name)
        assert np.isnan(route.speed_limit_ms).all(), name
    # European spreadsheet export: semicolons and decimal commas.
    p = tmp_path / "euro.csv"
    p.write_text(_table(lat, lon, alt, ";", header=["lat", "lon", "alt"]).replace(".", ","))
    assert load_route(p).length_m == pytest.approx(expected, rel=1e-6)


def test_csv_speed_limit_column_with_and_without_header(tmp_path):
    lat, lon, alt = _meridian_points()
    limit = np.where(np.arange(len(lat)) < 30, 60.0, 130.0)
    km_30 = float(geodesic_distance_m(lat[0], lon[0], lat[30], lon[30])) / 1000.0
    for name, text, factor in (
        ("nohead.csv", _table(lat, lon, alt, ",", limit=limit), 1.0),
        ("head.tsv", _table(lat, lon, alt, "\t", header=["lat", "lon", "alt_m", "speed_limit_kmh"], limit=limit), 1.0),
        ("ms.csv", _table(lat, lon, alt, ",", header=["lat", "lon", "alt_m", "speed_limit_ms"], limit=limit / 3.6), 1.0),
    ):
        p = tmp_path / name
        p.write_text(text)
        route = load_route(p)
        assert route.speed_limit_at((km_30 - 0.5) * 1000) * 3.6 == pytest.approx(60.0 * factor, rel=1e-4), name
        assert route.speed_limit_at((km_30 + 0.5) * 1000) * 3.6 == pytest.approx(130.0 * factor, rel=1e-4), name
        assert route.limit_changes_m() == pytest.approx([km_30 * 1000], abs=1.0), name


@pytest.mark.parametrize("text, match", [
    ("-12.1,131.0,10\n-12.2,abc,11\n-12.3,131.0,12\n", r"row 2: 'abc' is not a number"),
    ("-12.1,13x.0,10\n-12.2,131.0,11\n-12.3,131.0,12\n", r"row 1: '13x.0' is not a number"),
    ("lat\tlon\talt\n-12.1\t131.0\t10\n\n# gap\n-12.2\t131.0\n", r"row 5: 2 column"),
    ("lat,lon,alt,speed_limit_kmh\n-12.1,131,10,60\n-12.2,131,10,600\n", r"row 3: speed limit 600 km/h"),
    ("lat,lon,alt\n-12.1,131,10\n-112.2,131,10\n", r"row 3: latitude -112.2 out of range"),
    ("lat,lat,alt\n-12.1,131,10\n-12.2,131,10\n", r"repeats column"),
    ("<?xml version='1.0'?><gpx></gpx>\n", r"looks like XML"),
    ("lat,lon,alt\n-12.1,131,10\n", r"only 1 data row"),
])
def test_bad_csv_rows_are_named(tmp_path, text, match):
    p = tmp_path / "bad.csv"
    p.write_text(text)
    with pytest.raises(InputError, match=match) as err:
        load_route(p)
    assert str(p) in str(err.value)


def _team_table(lat, lon, alt, delim, header, *, decimal_comma=False, extra=None, order=(0, 1, 2), alt_scale=1.0):
    """A route table as a team's spreadsheet writes it: ``header`` as given, the lat, lon,
    alt columns in ``order``, an ``extra`` column (cumulative km) after them."""
    dist = np.concatenate([[0.0], np.cumsum(geodesic_distance_m(lat[:-1], lon[:-1], lat[1:], lon[1:]))]) / 1000.0
    rows = [delim.join(header)]
    for k in range(len(lat)):
        vals = [f"{lat[k]:.6f}", f"{lon[k]:.6f}", f"{alt[k] / alt_scale:.3f}"]
        f = [vals[j] for j in order] + ([f"{dist[k]:.3f}"] if extra else [])
        if decimal_comma:
            f = [v.replace(".", ",") for v in f]
        rows.append(delim.join(f))
    return "\n".join(rows) + "\n"


def test_route_headers_as_teams_have_them(tmp_path):
    lat, lon, alt = _meridian_points()
    expected = float(geodesic_distance_m(lat[0], lon[0], lat[-1], lon[-1]))
    files = {
        # A European spreadsheet export: semicolons, decimal commas, units, a distance column.
        "team.csv": _team_table(lat, lon, alt, ";", ["Latitude", "Longitude", "Elevation (metres)", "Distance (KMs)"],
                                decimal_comma=True, extra=True),
        "team_dots.csv": _team_table(lat, lon, alt, ";", ["Latitude", "Longitude", "Elevation (metres)",
                                                          "Distance (KMs)"], extra=True),
        "upper.csv": _team_table(lat, lon, alt, ",", ["LATITUDE", "LONGITUDE", "ELE"]),
        "reordered.csv": _team_table(lat, lon, alt, ",", ["lon", "Lat", "elevation", "km"], order=(1, 0, 2),
                                     extra=True),
        "altitude.tsv": _team_table(lat, lon, alt, "\t", ["Lat", "Lng", "Altitude (m)", "Distance (km)"], extra=True),
        "feet.csv": _team_table(lat, lon, alt, ",", ["latitude", "longitude", "Altitude [ft]"], alt_scale=0.3048),
        "elev.csv": _team_table(lat, lon, alt, ", ", ["Lat (deg)", "Lon (deg)", "Elev"]),
    }
    for name, text in files.items():
        p = tmp_path / name
        p.write_text(text)
        route = load_route(p)
        assert route.length_m == pytest.approx(expected, rel=1e-6), name
        np.testing.assert_allclose(route.alt_raw_m, alt, atol=0.006, err_msg=name)
    # Speed limits with their unit in parentheses.
    limit = np.where(np.arange(len(lat)) < 30, 60.0, 130.0)
    for unit, factor in (("km/h", 1.0), ("mph", 1.609344), ("m/s", 3.6)):
        p = tmp_path / "limits.csv"
        body = _table(lat, lon, alt, ";", limit=limit / factor, fmt="{:.6f}").replace(".", ",")
        p.write_text(f"Latitude;Longitude;Elevation (metres);Speed limit ({unit})\n" + body)
        route = load_route(p)
        assert route.speed_limit_at(1000.0) * 3.6 == pytest.approx(60.0, rel=1e-4), unit
        assert route.speed_limit_at(route.length_m - 1000.0) * 3.6 == pytest.approx(130.0, rel=1e-4), unit


@pytest.mark.parametrize("text, match", [
    ("Latitude;Longitude;Distance (KMs)\n-12,1;131;0\n-12,2;131;11,1\n",
     r"has no column for alt_m \(expected columns lat \(or latitude\), lon .* alt_m \(or altitude, elevation, ele"),
    ("Northing,Easting,Height\n8600000,700000,10\n8599000,700000,11\n", r"has no column for lat, lon \(expected"),
    ("lat,lon,Elevation (yards)\n-12.1,131,10\n-12.2,131,11\n", r"'Elevation \(yards\)': unit 'yards' not understood"),
    ("Lat;Latitude;Longitude;Ele\n-12;-12;131;1\n-12,1;-12,1;131;1\n", r"repeats column\(s\) for lat: 'Lat', 'Latitude'"),
    ("Latitude;Longitude;Elevation (metres)\n-12,1;131;10\n-12,2;131\n", r"row 3: 2 column\(s\), expected at least 3 "
     r"\(Latitude, Longitude, Elevation \(metres\)\)"),
    ("", r"empty file \(expected columns lat"),
])
def test_unreadable_route_tables_say_what_was_expected(tmp_path, text, match):
    p = tmp_path / "team route.csv"
    p.write_text(text)
    with pytest.raises(InputError, match=match) as err:
        load_route(p)
    assert str(p) in str(err.value)


def test_binary_route_file_is_named(tmp_path):
    p = tmp_path / "route.xlsx"
    p.write_bytes(b"PK\x03\x04\x14\x00\x06\x00\x08\x00\x00\x00!\x00\xff\xfe\x9c\x8f" * 20)
    with pytest.raises(InputError, match=r"not a text file \(expected a CSV/TSV of lat, lon, altitude\)") as err:
        load_route(p)
    assert str(p) in str(err.value)


def test_directory_is_not_a_route(tmp_path):
    with pytest.raises(InputError, match="is a directory"):
        load_route(tmp_path)


# ------------------------------------------------------------------- speed-limit table
def _plain_route(tmp_path):
    lat, lon, alt = _meridian_points()
    p = tmp_path / "plain.csv"
    p.write_text(_table(lat, lon, alt, ","))
    return load_route(p)


def test_speed_limit_table_applied(tmp_path):
    route = _plain_route(tmp_path)  # ~111 km, points every ~1.1 km, no limits
    table = tmp_path / "limits.csv"
    table.write_text("from_km, to_km, limit_kmh, reason\n"
                     "0, 200, 130, NT open road\n"  # beyond the end: cut there
                     "10.25, 12.5, 60, town\n"
                     "9.75, 10.25, 80, approach\n"
                     "12.5, 13.0, 80, approach\n"
                     "50, 60, 110\n"
                     "55, 56, 40, roadworks (overrides the row above)\n")
    ranges = read_speed_limits(table)
    assert [r.row for r in ranges] == [2, 3, 4, 5, 6, 7] and ranges[1].reason == "town"
    out = apply_speed_limits(route, ranges)
    kmh = lambda km: float(out.speed_limit_at(km * 1000.0)) * 3.6  # noqa: E731
    for km, want in ((0.0, 130), (9.7, 130), (9.8, 80), (10.3, 60), (12.49, 60), (12.51, 80), (13.01, 130),
                     (52.0, 110), (55.5, 40), (56.01, 110), (60.01, 130), (out.length_m / 1000 - 0.01, 130)):
        assert kmh(km) == pytest.approx(want), km
    # Limits change exactly at the table's kilometres (points were inserted there).
    for km in (9.75, 10.25, 12.5, 13.0, 50.0, 55.0, 56.0, 60.0):
        assert np.min(np.abs(out.limit_changes_m() - km * 1000.0)) < 1e-6, km
    # The geometry is unchanged: same length, positions on the same line.
    assert out.length_m == route.length_m
    np.testing.assert_allclose(out.position_at([10250.0])[0], route.position_at([10250.0])[0], atol=1e-9)
    # A headerless whitespace table, and a default outside the ranges.
    t2 = tmp_path / "limits.txt"
    t2.write_text("20 30 60 town centre\n")
    out2 = apply_speed_limits(route, read_speed_limits(t2), default_kmh=110.0)
    assert float(out2.speed_limit_at(25e3)) * 3.6 == pytest.approx(60.0)
    assert float(out2.speed_limit_at(31e3)) * 3.6 == pytest.approx(110.0)
    assert np.isnan(apply_speed_limits(route, [SpeedRange(20, 30, 60)]).speed_limit_at(31e3))


@pytest.mark.parametrize("text, match", [
    ("from_km,to_km,limit_kmh\n0,10,130\n20,abc,60\n", r"row 3: 'abc' is not a number"),
    ("from_km,to_km,limit_kmh\n0,10,130\n20,15,60\n", r"row 3: to_km 15.0 must exceed from_km 20.0"),
    ("0,10,130\n10,20,250\n", r"row 2: limit 250.0 is outside"),
    ("start,stop\n0,10\n", r"no column for to_km, limit_kmh"),
    ("0,10\n", r"row 1: 2 field"),
    ("", r"empty file"),
])
def test_bad_speed_limit_tables(tmp_path, text, match):
    p = tmp_path / "limits.csv"
    p.write_text(text)
    with pytest.raises(InputError, match=match) as err:
        read_speed_limits(p)
    assert str(p) in str(err.value)


def test_speed_limit_range_beyond_the_route_names_the_row(tmp_path):
    route = _plain_route(tmp_path)
    p = tmp_path / "limits.csv"
    p.write_text("0,10,130\n500,510,60\n")
    with pytest.raises(InputError, match=r"row 2: from_km 500.0 is at or beyond the end of the route") as err:
        apply_speed_limits(route, read_speed_limits(p))
    assert str(p) in str(err.value)


# ------------------------------------------------------------------------------ places
def test_2017_control_stop_file(stops_2017_path):
    places = read_places(stops_2017_path)
    assert [p.name for p in places] == ["Katherine", "Dunmarra", "Tennant Creek", "Barrow Creek", "Alice Springs",
                                        "Kulgera", "Coober Pedy", "Glendambo", "Port Augusta", "Adelaide"]
    # Independent of the reader: the raw text of the first and last rows.
    lines = stops_2017_path.read_text().splitlines()
    lat, lon, _ = (t.strip() for t in lines[-1].split(","))
    assert (places[-1].lat, places[-1].lon) == (float(lat), float(lon))
    assert places[0].row == 1 and places[-1].row == len(lines)
    assert all(-40 < p.lat < -10 and 125 < p.lon < 145 for p in places)


@pytest.mark.parametrize("text", [
    "lat,lon,name\n-14.464216, 132.261955, Katherine\n-19.657682,134.188508,Tennant Creek\n",
    "Name\tLatitude\tLongitude\nKatherine\t-14.464216\t132.261955\nTennant Creek\t-19.657682\t134.188508",
    "-14.464216   132.261955   Katherine\n  -19.657682  134.188508  Tennant Creek  \n",
    "Katherine; -14.464216; 132.261955\n\"Tennant Creek\"; -19.657682; 134.188508\n",
    "# stops\n\n-14.464216,132.261955,Katherine\n-19.657682,134.188508,\"Tennant Creek\"\n",
])
def test_place_table_variants(tmp_path, text):
    p = tmp_path / "places.csv"
    p.write_text(text)
    places = read_places(p)
    assert [(q.name, q.lat, q.lon) for q in places] == [("Katherine", -14.464216, 132.261955),
                                                        ("Tennant Creek", -19.657682, 134.188508)]


@pytest.mark.parametrize("text, match", [
    ("-14.46,132.26,Katherine\n-19.65,north,Tennant Creek\n", r"row 2: 'north' is not a number"),
    ("132.26,-14.46,Katherine\n", r"row 1: latitude 132.26 out of range .*swapped"),
    ("-14.46,132.26,Katherine\n-19.65,134.18\n", r"row 2: 2 field"),
    ("-14.46,132.26,Katherine\n-19.65,134.18,katherine\n", r"row 2: place 'katherine' listed twice \(also row 1\)"),
    ("lat,lon\n-14.46,132.26\n", r"no column for name"),
    ("\n\n", r"empty file"),
])
def test_bad_place_tables(tmp_path, text, match):
    p = tmp_path / "places.csv"
    p.write_text(text)
    with pytest.raises(InputError, match=match) as err:
        read_places(p)
    assert str(p) in str(err.value)
