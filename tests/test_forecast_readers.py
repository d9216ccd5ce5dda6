"""Forecast readers: format detection from the content, Solcast JSON/CSV, Open-Meteo JSON
(units, time zones, blocks), and bad files reported as InputError naming file and field."""

from __future__ import annotations

import copy
import json

import numpy as np
import pandas as pd
import pytest

from forecast_fixtures import (openmeteo_location, openmeteo_multi, realistic_truth, solcast_csv,
                               solcast_multisite, solcast_records, write_json)
from strategist.errors import InputError
from strategist.model.forecast import ForecastWeather, detect_format, forecast_body, load_forecast_data, read_forecast

DARWIN = (-12.4634, 130.8456)
SITES = [("Darwin", -12.4634, 130.8456), ("Katherine", -14.465, 132.2635), ("Daly Waters", -16.2539, 133.3722)]
START, END = pd.Timestamp("2025-08-23T12:00Z"), pd.Timestamp("2025-08-25T12:00Z")


@pytest.fixture(scope="module")
def truth():
    return realistic_truth()


@pytest.fixture(scope="module")
def multisite(truth):
    return solcast_multisite(truth, SITES, START, END)


@pytest.fixture(scope="module")
def darwin_records(truth):
    return solcast_records(truth, *DARWIN, START, END)


@pytest.fixture(scope="module")
def om_location(truth):
    return openmeteo_location(truth, *DARWIN, "2025-08-24", 2)


def _same_site(a, b, rtol=1e-9):
    assert a.latitude == pytest.approx(b.latitude) and a.longitude == pytest.approx(b.longitude)
    assert (a.period_end == b.period_end).all() and (a.period_start == b.period_start).all()
    for k in ("ghi", "dni", "dhi", "wind_speed", "wind_direction", "temp_air"):
        va, vb = getattr(a, k), getattr(b, k)
        assert (va is None) == (vb is None), k
        if va is not None:
            np.testing.assert_allclose(va, vb, rtol=rtol, err_msg=k)


# ----------------------------------------------------------------------------- detection
def test_format_is_detected_from_content_not_extension(tmp_path, multisite, om_location, darwin_records):
    sc = write_json(tmp_path / "forecast.csv", multisite)  # JSON with a misleading extension
    om = write_json(tmp_path / "weather.txt", [om_location])
    csv = tmp_path / "solcast.json"
    csv.write_text(solcast_csv(darwin_records))
    assert read_forecast(sc).data.provider == "Solcast"
    assert read_forecast(om).data.provider == "Open-Meteo"
    w = read_forecast(csv, latitude=DARWIN[0], longitude=DARWIN[1])
    assert w.data.provider == "Solcast" and len(w.data.sites) == 1
    assert detect_format(multisite) == "solcast"
    assert detect_format(om_location) == "open-meteo" and detect_format([om_location]) == "open-meteo"


def test_files_objects_and_text_read_alike(tmp_path, multisite):
    path = write_json(tmp_path / "f.json", multisite)
    a = load_forecast_data(path)
    b = load_forecast_data(multisite)  # an already-parsed request body
    c = load_forecast_data(json.dumps(multisite))  # JSON text
    for x, y, z in zip(a.sites, b.sites, c.sites):
        _same_site(x, y)
        _same_site(x, z)
    assert a.source == path
    assert isinstance(read_forecast(a), ForecastWeather)


def test_solcast_single_site_needs_a_location(darwin_records):
    with pytest.raises(InputError, match="latitude and longitude") as e:
        read_forecast({"forecasts": darwin_records})
    assert e.value.field == "latitude"
    w = read_forecast({"forecasts": darwin_records}, latitude=DARWIN[0], longitude=DARWIN[1])
    assert w.data.sites[0].latitude == DARWIN[0]


@pytest.mark.parametrize("old_style", [False, True])
def test_solcast_csv_matches_json(darwin_records, old_style):
    js = load_forecast_data({"forecasts": darwin_records}, latitude=DARWIN[0], longitude=DARWIN[1]).sites[0]
    cs = load_forecast_data(solcast_csv(darwin_records, old_style=old_style), latitude=DARWIN[0],
                            longitude=DARWIN[1]).sites[0]
    _same_site(js, cs)
    assert js.period_end[0] == pd.Timestamp("2025-08-23T12:30Z")
    assert js.period_start[0] == pd.Timestamp("2025-08-23T12:00Z")


def test_solcast_csv_with_coordinates_is_multisite(truth):
    parts = [solcast_csv(solcast_records(truth, la, lo, START, END), latitude=la, longitude=lo) for _, la, lo in SITES]
    text = parts[0] + "".join(p.split("\n", 1)[1] for p in parts[1:])
    data = load_forecast_data(text)
    assert [(s.latitude, s.longitude) for s in data.sites] == [(la, lo) for _, la, lo in SITES]


# ----------------------------------------------------------------------------- Open-Meteo
def test_openmeteo_local_times_and_units(truth):
    base = openmeteo_location(truth, *DARWIN, "2025-08-24", 2)
    site = load_forecast_data(base).sites[0]
    # Labelled 2025-08-24T00:00 local (UTC+9:30): the hour ending 2025-08-23T14:30Z.
    assert site.period_end[0] == pd.Timestamp("2025-08-23T14:30Z")
    assert site.period_start[0] == pd.Timestamp("2025-08-23T13:30Z")
    assert site.met_time[0] == site.period_end[0]  # wind and temperature are instants at the label
    for wind_unit in ("m/s", "mph", "kn"):
        other = load_forecast_data(openmeteo_location(truth, *DARWIN, "2025-08-24", 2, wind_unit=wind_unit)).sites[0]
        np.testing.assert_allclose(other.wind_speed, site.wind_speed, atol=0.06)  # 0.1 km/h rounding in the file
    f = load_forecast_data(openmeteo_location(truth, *DARWIN, "2025-08-24", 2, temp_unit="°F")).sites[0]
    np.testing.assert_allclose(f.temp_air, site.temp_air, atol=0.08)  # 0.1 degC and 0.1 degF rounding
    # km/h really is km/h: the file's numbers are 3.6 times the m/s ones.
    assert np.asarray(base["hourly"]["wind_speed_10m"]) / 3.6 == pytest.approx(site.wind_speed, abs=1e-9)
    ux = load_forecast_data(openmeteo_location(truth, *DARWIN, "2025-08-24", 2, timeformat="unixtime")).sites[0]
    _same_site(site, ux)


def test_openmeteo_timezone_name_or_offset(truth):
    loc = openmeteo_location(truth, *DARWIN, "2025-08-24", 1)
    ref = load_forecast_data(loc).sites[0]
    by_offset = copy.deepcopy(loc)
    by_offset["timezone"] = "Not/AZone"
    _same_site(ref, load_forecast_data(by_offset).sites[0])
    no_zone = copy.deepcopy(loc)
    del no_zone["timezone"], no_zone["utc_offset_seconds"]
    with pytest.raises(InputError, match="utc_offset_seconds"):
        load_forecast_data(no_zone)


def test_openmeteo_minutely_15_continued_by_hourly(truth):
    m15 = openmeteo_location(truth, *DARWIN, "2025-08-24", 1, block="minutely_15")
    hourly = openmeteo_location(truth, *DARWIN, "2025-08-24", 2, block="hourly")
    both = dict(hourly)
    both["minutely_15"], both["minutely_15_units"] = m15["minutely_15"], m15["minutely_15_units"]
    site = load_forecast_data(both).sites[0]
    length = (site.period_end - site.period_start).total_seconds()
    first_hourly = int(np.argmax(length > 900))
    assert np.all(length[:first_hourly] == 900) and np.all(length[first_hourly:] == 3600)
    # The first hourly mean not overlapping the 15-min ones: the 15-min block ends at 23:45
    # local, the next whole hour ends at 01:00 (a 15-min gap, bridged by the edge blend).
    gap = (site.period_start[first_hourly] - site.period_end[first_hourly - 1]).total_seconds()
    assert 0 <= gap < 3600
    assert site.period_end[-1] == pd.Timestamp("2025-08-25T13:30Z")  # the last hourly label, 23:00 local


def test_openmeteo_nulls_at_the_ends_are_outside_the_forecast(om_location):
    loc = copy.deepcopy(om_location)
    h = loc["hourly"]
    for k in h:
        if k != "time":
            h[k][-10:] = [None] * 10
            h[k][:2] = [None] * 2
    site = load_forecast_data(loc).sites[0]
    assert len(site.period_end) == len(h["time"]) - 12
    assert site.period_end[0] == pd.Timestamp("2025-08-23T16:30Z")  # label 02:00 local


def test_openmeteo_multi_location(truth):
    data = load_forecast_data(openmeteo_multi(truth, SITES, "2025-08-24", 1))
    assert len(data.sites) == 3
    assert data.sites[1].latitude == pytest.approx(-14.5)  # snapped to the model's grid, as Open-Meteo does


# ----------------------------------------------------------------------------- bad files
def _raises(obj, match, field=None, tmp_path=None, **kw):
    src = obj
    if tmp_path is not None:
        src = write_json(tmp_path / "bad.json", obj) if not isinstance(obj, str) else obj
    with pytest.raises(InputError, match=match) as e:
        read_forecast(src, **kw)
    if field is not None:
        assert e.value.field == field, str(e.value)
    if tmp_path is not None:
        assert e.value.source == src and src in str(e.value)
    return e.value


def test_missing_field_names_file_record_and_field(tmp_path, multisite):
    bad = copy.deepcopy(multisite)
    del bad["sites"][1]["forecasts"][3]["ghi"]
    err = _raises(bad, "has no ghi", field="ghi", tmp_path=tmp_path)
    assert "site 1" in str(err) and "record 3" in str(err)


def test_nan_and_null_values(tmp_path, multisite):
    bad = copy.deepcopy(multisite)
    bad["sites"][0]["forecasts"][5]["dni"] = float("nan")
    path = tmp_path / "nan.json"
    path.write_text(json.dumps(bad))  # Python writes NaN, which json.loads reads back as NaN
    err = _raises(str(path), "NaN", field="dni")
    assert "record 5" in str(err) and str(path) in str(err)
    bad["sites"][0]["forecasts"][5]["dni"] = None
    _raises(bad, "null", field="dni")


def test_negative_irradiance(multisite):
    bad = copy.deepcopy(multisite)
    bad["sites"][2]["forecasts"][20]["dhi"] = -4
    err = _raises(bad, "below 0", field="dhi")
    assert "record 20" in str(err)


def test_wrong_units(multisite, om_location):
    kw = copy.deepcopy(multisite)
    for r in kw["sites"][0]["forecasts"]:
        for f in ("ghi", "dni", "dhi", "ghi10", "ghi90"):
            r[f] = r[f] / 1000.0
    _raises(kw, "kW/m2", field="ghi")
    wh = copy.deepcopy(multisite)  # Wh/m2 per hour summed over the day, or similar nonsense
    wh["sites"][0]["forecasts"][30]["ghi"] = 4200
    _raises(wh, "exceeds 1500", field="ghi")
    kmh = copy.deepcopy(multisite)  # km/h in a field that Solcast gives in m/s
    kmh["sites"][0]["forecasts"][7]["wind_speed_10m"] = 95.0
    _raises(kmh, "exceeds 80", field="wind_speed_10m")
    om = copy.deepcopy(om_location)
    om["hourly_units"]["shortwave_radiation"] = "kW/m²"
    _raises(om, "not understood", field="hourly_units.shortwave_radiation")
    om = copy.deepcopy(om_location)
    om["hourly_units"]["wind_speed_10m"] = "furlongs/fortnight"
    _raises(om, "km/h, m/s, mph or kn", field="hourly_units.wind_speed_10m")
    om = copy.deepcopy(om_location)
    om["hourly_units"]["temperature_2m"] = "°C"
    om["hourly"]["temperature_2m"] = [t * 9 / 5 + 32 for t in om["hourly"]["temperature_2m"]]  # degF labelled degC
    _raises(om, "exceeds 60", field="hourly.temperature_2m")


def test_unsorted_and_duplicate_times(multisite, om_location):
    recs = copy.deepcopy(multisite["sites"][0]["forecasts"])
    recs[10], recs[11] = recs[11], recs[10]
    _raises({"sites": [{"latitude": -12.46, "longitude": 130.85, "forecasts": recs}]}, "not sorted", field="period_end")
    recs = copy.deepcopy(multisite["sites"][0]["forecasts"])
    recs[11] = dict(recs[10])
    _raises({"sites": [{"latitude": -12.46, "longitude": 130.85, "forecasts": recs}]}, "duplicate", field="period_end")
    om = copy.deepcopy(om_location)
    om["hourly"]["time"][5] = om["hourly"]["time"][4]
    _raises(om, "duplicate", field="hourly.time")


def test_local_time_marked_utc_is_caught(truth):
    """Local times written with a Z (a 9.5 h shift): the sun would shine at night."""
    recs = solcast_records(truth, *DARWIN, START, END)
    for r in recs:
        t = pd.Timestamp(r["period_end"]) + pd.Timedelta(hours=9.5)
        r["period_end"] = t.strftime("%Y-%m-%dT%H:%M:%S.0000000Z")
    _raises({"sites": [{"latitude": DARWIN[0], "longitude": DARWIN[1], "forecasts": recs}]}, "sun is down",
            field="period_end")


def test_bad_period_and_unknown_format(tmp_path, multisite):
    bad = copy.deepcopy(multisite)
    bad["sites"][0]["forecasts"][0]["period"] = "half an hour"
    _raises(bad, "ISO 8601 duration", field="period")
    _raises({"temperature": [1, 2, 3]}, "unknown forecast format", tmp_path=tmp_path)
    txt = tmp_path / "notes.txt"
    txt.write_text("time,temperature\n2025-08-24T00:00,21\n")
    _raises(str(txt), "unknown forecast format")
    broken = tmp_path / "broken.json"
    broken.write_text('{"sites": [ {"latitude": 1, ')
    _raises(str(broken), "not valid JSON.*line 1")
    _raises(str(tmp_path / "absent.json"), "file not found")


def test_openmeteo_error_response_and_interior_null(om_location):
    _raises({"error": True, "reason": "Latitude must be in range of -90 to 90°."}, "Latitude must be in range",
            field="error")
    om = copy.deepcopy(om_location)
    om["hourly"]["shortwave_radiation"][12] = None
    err = _raises(om, "NaN or missing", field="hourly.shortwave_radiation")
    assert om["hourly"]["time"][12] in str(err)


def test_sites_must_agree_on_wind(multisite):
    bad = copy.deepcopy(multisite)
    for r in bad["sites"][1]["forecasts"]:
        del r["wind_speed_10m"], r["wind_direction_10m"]
    _raises(bad, "no wind while other sites do")


def test_a_forecast_file_as_the_service_receives_it(tmp_path, multisite, darwin_records):
    """JSON files give the parsed object, CSV files their text; both read back to the
    same weather as the file itself; an unreadable file is an InputError naming it."""
    js = tmp_path / "multi.json"
    write_json(js, multisite)
    assert forecast_body(js) == json.loads(js.read_text())
    csv = tmp_path / "darwin.csv"
    csv.write_text(solcast_csv(darwin_records, latitude=DARWIN[0], longitude=DARWIN[1]))
    body = forecast_body(csv)
    assert body == csv.read_text()
    from_body = load_forecast_data(body).sites[0]
    from_file = load_forecast_data(csv).sites[0]
    assert (from_body.latitude, from_body.longitude) == (from_file.latitude, from_file.longitude)
    assert from_body.period_end.equals(from_file.period_end)
    np.testing.assert_array_equal(from_body.ghi, from_file.ghi)
    for path in (tmp_path / "missing.json", tmp_path):
        with pytest.raises(InputError, match=str(path)):
            forecast_body(path)
    bad = tmp_path / "bad.json"
    bad.write_text('{"sites": [')
    with pytest.raises(InputError, match="not valid JSON"):
        forecast_body(bad)


@pytest.mark.parametrize("first", ["0001-01-01T00:00", "9999-12-31T22:00"])
def test_openmeteo_times_outside_unix_years_name_the_field(first):
    """Year 1 or 9999 local times (shifted by the UTC offset they overflow pandas) are an
    input error naming the time field, not an OverflowError (issue 12, found by fuzzing)."""
    from strategist.errors import InputError
    from strategist.iotools.openmeteo import parse_openmeteo

    second = first[:11] + "23:00"
    obj = {"latitude": -12.4, "longitude": 130.8, "utc_offset_seconds": 34200,
           "hourly_units": {"shortwave_radiation": "W/m²"},
           "hourly": {"time": [first, second], "shortwave_radiation": [0, 10]}}
    with pytest.raises(InputError) as exc:
        parse_openmeteo(obj)
    assert exc.value.field == "hourly.time" and first in str(exc.value)
