"""``strategist calibrate``: a car fitted from the flight log of a simulated race.

Cars with known errors (seeded draws of 5-15 % more or less drag, rolling resistance and
array efficiency, and 0-50 W of standing load) race a short event in closed loop, the
simulated car driving with the true physics and reporting its electrical readings with
1 % noise while the loop plans with the shipped TOML. Calibrating the log must bring the
car's power at 60, 75 and 90 km/h on the flat within 3 % of the true car's (issue 23's
acceptance), the true car being the draw, not anything the fit saw. One log per car,
simulated once for the module.
"""

from __future__ import annotations

import contextlib
import datetime as dt
import io
import json
from pathlib import Path

import numpy as np
import pytest

from strategist.cli import main
from strategist.config import CorrectionConfig, EventConfig, VehicleConfig, default_config, load_event, load_vehicle
from strategist.estimator.calibration import FLAT_SPEEDS_KMH, flat_power_w

FINISH_KM = 400.0
"""The short race each car drives: one day, about 6 h of driving."""
CAR_SEEDS = (101, 102, 103)
TABLES_CAR = Path(__file__).resolve().parent.parent / "configs" / "vehicles" / "challenger-4m2-tables.toml"


def _short_event() -> EventConfig:
    ev = load_event()
    data = ev.model_dump()
    data.update(finish_km=FINISH_KM, last_day=ev.start.date() + dt.timedelta(days=1),
                control_stops=[s for s in data["control_stops"] if s["km"] < FINISH_KM])
    return EventConfig.model_validate(data)


def _true_car(prior: VehicleConfig, seed: int) -> VehicleConfig:
    """The prior with seeded errors: drag, rolling and array 5-15 % off either way, 0-50 W more load."""
    rng = np.random.default_rng(seed)

    def off() -> float:
        return float(rng.choice([-1.0, 1.0]) * rng.uniform(0.05, 0.15))

    d = prior.model_dump()
    d["body"]["drag_coefficient"] *= 1.0 + off()
    d["body"]["rolling_resistance"] *= 1.0 + off()
    d["array"]["efficiency"] *= 1.0 + off()
    d["motor"]["auxiliary_power_w"] += float(rng.uniform(0.0, 50.0))
    return VehicleConfig.model_validate(d)


def _race(prior: VehicleConfig, true: VehicleConfig, seed: int, path: Path) -> Path:
    from service.runtime import RaceInputs
    from service.simulator import simulate_race
    from strategist.model.route import load_route
    from strategist.model.weather import ClearSkyWeather
    from strategist.simulator.perturbed import PerturbedWeather

    res = simulate_race(RaceInputs(_short_event(), prior, load_route(), None),
                        PerturbedWeather(ClearSkyWeather(), seed=seed), replan="event", log_path=path, step_km=5,
                        telemetry_period_s=10, truth_vehicle=true, sensor_noise=0.01, clairvoyant=False, seed=seed)
    assert res.finished, res.reason
    return path


@pytest.fixture(scope="module")
def races(tmp_path_factory) -> dict[str, tuple[VehicleConfig, VehicleConfig, Path]]:
    """name -> (prior, true car, log) for the seeded cars and a car with every table."""
    root = tmp_path_factory.mktemp("races")
    out = {}
    prior = load_vehicle()
    for seed in CAR_SEEDS:
        true = _true_car(prior, seed)
        out[f"car{seed}"] = (prior, true, _race(prior, true, seed, root / f"car{seed}.mcap"))
    tables = load_vehicle(TABLES_CAR)
    # A table carries drag, rolling and the pack's resistance: the truth differs by its correction.
    true = tables.model_copy(update={"correction": tables.correction.model_copy(update={
        "drag_scale": 1.12, "rolling_scale": 0.88, "array_scale": 0.93, "auxiliary_power_delta_w": 30.0})})
    out["tables"] = (tables, true, _race(tables, true, 7, root / "tables.mcap"))
    return out


def _calibrate(*args) -> tuple[int, str, str]:
    """Run the command line; (exit code, stdout, stderr)."""
    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        code = main(["calibrate", *map(str, args)])
    return code, out.getvalue(), err.getvalue()


@pytest.fixture(scope="module")
def calibrated(races, tmp_path_factory) -> dict[str, tuple[Path, dict]]:
    """name -> (fitted TOML, the JSON report) of each race's log, calibrated on the car it logged."""
    root = tmp_path_factory.mktemp("fitted")
    out = {}
    for name, (_, _, log) in races.items():
        path = root / name / "fitted.toml"
        code, text, err = _calibrate(log, "--out", path, "--json")
        assert code == 0, err
        out[name] = (path, json.loads(text))
    return out


def _errors_pct(fitted: VehicleConfig, true: VehicleConfig) -> np.ndarray:
    return 100.0 * (flat_power_w(fitted, FLAT_SPEEDS_KMH) / flat_power_w(true, FLAT_SPEEDS_KMH) - 1.0)


@pytest.mark.parametrize("name", [f"car{s}" for s in CAR_SEEDS] + ["tables"])
def test_fitted_power_within_3_percent_of_the_true_car(races, calibrated, name):
    prior, true, _ = races[name]
    path, report = calibrated[name]
    fitted = load_vehicle(path)  # the TOML written, not the object in memory
    fit_err, prior_err = _errors_pct(fitted, true), _errors_pct(prior, true)
    print(f"{name}: power error at {FLAT_SPEEDS_KMH} km/h: prior {np.round(prior_err, 2)} %, fitted "
          f"{np.round(fit_err, 2)} %")
    assert np.all(np.abs(fit_err) < 3.0), (fit_err, prior_err)
    assert np.abs(prior_err).max() > 2.0 * np.abs(fit_err).max(), (fit_err, prior_err)  # the fit did the work
    # The stated 1-sigma of the power on the flat is honest: the truth within 4 of them (and 1 %).
    for f, t in zip(report["flat_power"], flat_power_w(true, FLAT_SPEEDS_KMH)):
        assert abs(f["fitted_w"] - t) < 4.0 * f["fitted_std_w"] + 0.01 * t, (f, t)
    # After the fit the residual is small in the band the car drove most.
    main_band = max(report["residuals"], key=lambda r: r["duration_s"])
    assert abs(main_band["fitted_error_pct"]) < 1.0, main_band


def test_written_toml_round_trips_with_its_uncertainties(races, calibrated):
    prior, _, _ = races[f"car{CAR_SEEDS[0]}"]
    path, report = calibrated[f"car{CAR_SEEDS[0]}"]
    fitted = load_vehicle(path)
    values = {v["toml"]: v for v in report["values"]}
    for key, v in values.items():
        section, name = key.split(".")
        assert getattr(getattr(fitted, section), name) == pytest.approx(v["value"], rel=1e-5), key
    assert fitted.correction == CorrectionConfig()  # no table: everything folded into the scalars
    assert fitted.body.mass_kg == prior.body.mass_kg and fitted.battery.soc_min == prior.battery.soc_min
    toml = path.read_text()
    assert "1-sigma" in toml.split("drag_coefficient = ")[1].splitlines()[0]
    # Without a known sky the array is not identified: the prior is kept, and the comment says so.
    assert not values["array.efficiency"]["identified"]
    assert fitted.array.efficiency == prior.array.efficiency
    assert "not identified by the data: the prior kept" in toml.split("efficiency = ")[1].splitlines()[0]


def test_tables_are_kept_relative_to_the_new_file(races, calibrated, tmp_path):
    tables, _, log = races["tables"]
    # From the log's own car: the tables it carried, written beside the new file.
    own_path, _ = calibrated["tables"]
    assert (own_path.parent / "fitted-yaw.csv").is_file()
    own = load_vehicle(own_path)
    assert own.body.yaw_table.columns == tables.body.yaw_table.columns
    assert own.correction.drag_scale != 1.0 and own.correction.rolling_scale != 1.0  # the scales on the tables
    # From the TOML given: its table files, referred to from the new file's directory.
    out = tmp_path / "deep" / "er" / "fitted.toml"
    code, _, err = _calibrate(log, "--vehicle", TABLES_CAR, "--out", out)
    assert code == 0, err
    assert "challenger-4m2-yaw.csv" in out.read_text() and not list(out.parent.glob("*.csv"))
    given = load_vehicle(out)
    assert given.motor.map is not None
    assert flat_power_w(given, FLAT_SPEEDS_KMH) == pytest.approx(flat_power_w(own, FLAT_SPEEDS_KMH), rel=1e-5)


def test_prints_residuals_and_plots(races, tmp_path):
    _, _, log = races[f"car{CAR_SEEDS[1]}"]
    png = tmp_path / "fit.png"
    code, text, err = _calibrate(log, "--vehicle", default_config("vehicle"), "--out", tmp_path / "f.toml",
                                 "--plot", png)
    assert code == 0, err
    assert "measured - predicted electrical power by speed band" in text and "60 km/h" in text
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


# ------------------------------------------------------------------------------ bad logs
def _rewrite(src: Path, dst: Path, telemetry=lambda rec: rec, start: int = 0, stop_after: int | None = None) -> Path:
    """A copy of a log through ``telemetry`` (a record in, a record or None out), from the
    ``start``-th telemetry record (the messages before it left out) up to ``stop_after``."""
    from telemetry.reader import read_log
    from telemetry.recorder import FlightRecorder

    n = 0
    with FlightRecorder(dst.parent, file_name=dst.name, fsync=False) as rec:
        for m in read_log(src, topics=("/session", "/telemetry", "/forecast")):
            msg = m.message
            if m.topic == "/telemetry":
                n += 1
                if stop_after is not None and n > stop_after:
                    break
                msg = telemetry(msg)
            if msg is not None and (start == 0 or n > start):
                rec.append(m.topic, msg, m.log_time)
    return dst


def test_rotated_files_are_one_log(races, calibrated, tmp_path):
    """A log rotated into two files (the session only in the first) calibrates as the whole."""
    name = f"car{CAR_SEEDS[2]}"
    log = races[name][2]
    logs = tmp_path / "logs"
    _rewrite(log, logs / "strategist-20250824-000001.mcap", stop_after=1000)
    _rewrite(log, logs / "strategist-20250824-000002.mcap", start=1000)
    code, text, err = _calibrate(logs, "--out", tmp_path / "f.toml", "--json")
    assert code == 0, err
    whole = calibrated[name][1]
    assert [v["value"] for v in json.loads(text)["values"]] == pytest.approx([v["value"] for v in whole["values"]],
                                                                             rel=1e-9)
    # The second file alone has no session: the route it was driven on is unknown.
    code, _, err = _calibrate(logs / "strategist-20250824-000002.mcap", "--out", tmp_path / "g.toml")
    assert code == 2 and "no /session record" in err, err


_NO_POWER = {"battery_power_w": None, "battery_current_a": None, "battery_voltage_v": None, "motor_power_w": None}


def test_bad_logs_exit_2_naming_what_is_missing(races, tmp_path):
    _, _, log = races[f"car{CAR_SEEDS[0]}"]
    out = tmp_path / "f.toml"
    cases = {
        "not MCAP": (tmp_path / "notes.mcap", "not an MCAP file"),
        "corrupt": (tmp_path / "corrupt.mcap", "the log cannot be read"),
        "missing": (tmp_path / "nowhere.mcap", "no such file"),
        "empty dir": (tmp_path / "empty", "no MCAP logs found"),
        "no power": (_rewrite(log, tmp_path / "nopower.mcap", lambda r: r.model_copy(update=_NO_POWER)),
                     "battery_power_w (or battery_current_a with battery_voltage_v)"),
        # About 25 minutes of driving (10 s records).
        "too short": (_rewrite(log, tmp_path / "short.mcap", stop_after=150), "calibrate needs at least 30 min"),
        # Power logged in kW: the readings are not of this car.
        "kW": (_rewrite(log, tmp_path / "kw.mcap", lambda r: r.model_copy(update={
            k: None if getattr(r, k) is None else getattr(r, k) / 1000.0
            for k in ("battery_power_w", "array_power_w", "motor_power_w", "battery_current_a")})),
            "other units"),
    }
    (tmp_path / "notes.mcap").write_text("lap times\n")
    (tmp_path / "corrupt.mcap").write_bytes(log.read_bytes()[:8] + b"\xff" * 64)  # MCAP's magic, then garbage
    (tmp_path / "empty").mkdir()
    for name, (path, message) in cases.items():
        code, text, err = _calibrate(path, "--out", out)
        assert code == 2, (name, text, err)
        assert message in err and "Traceback" not in err, (name, err)
    assert not out.exists()
    # The wrong car: a log of the seed paper's car calibrated as the Challenger.
    code, _, err = _calibrate(log, "--vehicle", TABLES_CAR, "--out", out)
    assert code == 2 and "differs beyond plausibility" in err and "array_area_m2" in err, err
