"""Config loading: the embedded defaults, and errors that name file, field and reason."""

from __future__ import annotations

import datetime as dt
from pathlib import Path

import pytest

from strategist.config import default_config, load_event, load_route_config, load_vehicle
from strategist.errors import InputError


def test_defaults_are_the_papers_figures():
    v = load_vehicle()
    # Table 1 as MODEL.md section 8 reads it.
    assert v.body.mass_kg == 300.0
    assert (v.body.drag_coefficient, v.body.frontal_area_m2) == (0.198, 0.96)
    assert (v.array.area_m2, v.array.efficiency) == (6.0, 0.254)
    assert v.battery.energy_j == 1.08e7 and v.battery.open_circuit_voltage_v == 400.0
    assert (v.battery.resistance_discharge_ohm, v.battery.resistance_charge_ohm) == (3.04, 7.36)
    assert (v.battery.soc_min, v.battery.soc_max) == (0.15, 0.95)
    e = load_event()
    assert e.start == dt.datetime(2025, 8, 24, 8, 30) and e.timezone == "Australia/Darwin"
    assert [s.km for s in e.control_stops] == [332, 588, 987, 1210, 1493, 1766, 2179, 2432, 2720]
    assert all(s.duration_min == 30 for s in e.control_stops)
    r = load_route_config()
    assert r.finish_km == 3000.0 and r.waypoints[0].name == "Darwin"


def _write(tmp_path: Path, name: str, text: str) -> Path:
    p = tmp_path / name
    p.write_text(text)
    return p


def _vehicle_text(**replace) -> str:
    text = default_config("vehicle").read_text()
    for old, new in replace.items():
        assert old in text
        text = text.replace(old, new)
    return text


def test_unknown_field_is_named(tmp_path):
    p = _write(tmp_path, "car.toml", _vehicle_text(**{"mass_kg = 300.0": "mass_kg = 300.0\nmas_kg = 3"}))
    with pytest.raises(InputError) as err:
        load_vehicle(p)
    assert err.value.field == "body.mas_kg" and str(p) in str(err.value) and "unknown field" in str(err.value)


def test_missing_and_out_of_range_fields(tmp_path):
    p = _write(tmp_path, "car.toml", _vehicle_text(**{"energy_j = 1.08e7": ""}))
    with pytest.raises(InputError, match="battery.energy_j.*required") as err:
        load_vehicle(p)
    assert err.value.source == str(p)
    p = _write(tmp_path, "car2.toml", _vehicle_text(**{"soc_min = 0.15": "soc_min = 0.97"}))
    with pytest.raises(InputError, match="soc_min .* must be below soc_max"):
        load_vehicle(p)
    p = _write(tmp_path, "car3.toml", _vehicle_text(**{"area_m2 = 6.0": 'area_m2 = "six"'}))
    with pytest.raises(InputError, match="array.area_m2"):
        load_vehicle(p)
    p = _write(tmp_path, "car4.toml", _vehicle_text(**{"mass_kg = 300.0": "mass_kg = -300.0"}))
    with pytest.raises(InputError, match="body.mass_kg.*greater than 0"):
        load_vehicle(p)


def test_bad_toml_and_missing_file(tmp_path):
    p = _write(tmp_path, "broken.toml", "name = 'x'\n[body\nmass_kg = 1")
    with pytest.raises(InputError, match="not valid TOML"):
        load_vehicle(p)
    with pytest.raises(InputError, match="file not found"):
        load_event(tmp_path / "nope.toml")


def test_event_consistency_errors(tmp_path):
    base = default_config("event").read_text()
    p = _write(tmp_path, "e1.toml", base.replace('timezone = "Australia/Darwin"', 'timezone = "Mars/Olympus"'))
    with pytest.raises(InputError, match="timezone.*unknown time zone"):
        load_event(p)
    p = _write(tmp_path, "e2.toml", base.replace("km = 588.0", "km = 100.0"))
    with pytest.raises(InputError, match="route order"):
        load_event(p)
    p = _write(tmp_path, "e3.toml", base.replace("last_day = 2025-08-31", "last_day = 2025-08-01"))
    with pytest.raises(InputError, match="before the start"):
        load_event(p)
    p = _write(tmp_path, "e4.toml", base + '\n[[control_stops]]\nname = "X"\nkm = 2800\nclosez = 1\n')
    with pytest.raises(InputError) as err:
        load_event(p)
    assert err.value.field == "control_stops.9.closez"


def test_service_settings_flags_beat_environment_beat_file(tmp_path, monkeypatch):
    from strategist.cli import build_parser
    from strategist.cli._serve import settings_from_args

    cfg = _write(tmp_path, "service.toml", '[service]\nlog_dir = "from-file"\nstep_km = 6.0\n')
    monkeypatch.setenv("STRATEGIST_LOG_DIR", str(tmp_path / "from-env"))
    monkeypatch.setenv("STRATEGIST_STEP_KM", "9")
    args = build_parser().parse_args(["serve", "--config", str(cfg), "--log-dir", str(tmp_path / "from-flag")])
    s = settings_from_args(args)
    assert s.log_dir == tmp_path / "from-flag"  # the flag wins
    assert s.step_km == 9.0  # no flag: the environment wins over the file
    monkeypatch.delenv("STRATEGIST_LOG_DIR")
    s = settings_from_args(build_parser().parse_args(["serve", "--config", str(cfg)]))
    assert s.log_dir == tmp_path / "from-file"
