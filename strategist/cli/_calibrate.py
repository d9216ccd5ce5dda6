"""``strategist calibrate``: fit the car from recorded race or test-drive logs, write its TOML.

The glue between the flight recorder's logs (:mod:`telemetry`) and the library's fit
(:mod:`strategist.estimator.calibration`): read the logs in the order they were written
(sessions, telemetry, forecasts), feed the calibrator, write the fitted TOML (and the
tables the log carried as data), print the residuals, plot on request.
"""

from __future__ import annotations

import json
from pathlib import Path

MCAP_MAGIC = b"\x89MCAP0\r\n"
"""The first bytes of every MCAP file."""


def add_parser(sub) -> None:
    p = sub.add_parser("calibrate", help="fit the car from recorded race or test-drive logs: a vehicle TOML",
                       description="Fit the car's drag, rolling resistance (and its speed term), standing load, "
                                   "array efficiency and pack to the power its telemetry recorded (MCAP flight logs, "
                                   "rotated files in order); write the vehicle TOML with the fitted values and their "
                                   "uncertainties, print measured against predicted power by speed band.")
    p.add_argument("logs", nargs="+", type=Path, help="MCAP files or directories of them")
    p.add_argument("--vehicle", type=Path, help="the vehicle TOML to fit (default: the car the first log was "
                                                "recorded with, from its /session)")
    p.add_argument("--out", type=Path, required=True, help="the fitted vehicle TOML to write")
    p.add_argument("--plot", type=Path, help="a PNG: power against speed (measured, prior, fitted) and the residuals")
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.set_defaults(run=run)


def _check_files(paths: list[Path]) -> list[Path]:
    """The MCAP files the arguments name; InputError for a missing, unreadable or non-MCAP one."""
    from strategist.errors import InputError
    from telemetry.reader import log_files

    for p in paths:
        if not p.exists():
            raise InputError("no such file or directory", source=str(p))
    files = log_files(paths)
    if not files:
        raise InputError("no MCAP logs found (a directory is searched for strategist-*.mcap)",
                         source=", ".join(map(str, paths)))
    for f in files:
        try:
            with open(f, "rb") as fh:
                head = fh.read(len(MCAP_MAGIC))
        except OSError as exc:
            raise InputError(f"cannot read the log ({exc.strerror or exc})", source=str(f)) from None
        if head != MCAP_MAGIC:
            raise InputError("not an MCAP file (a flight recorder's log starts with the MCAP magic bytes)",
                             source=str(f))
    return files


def _read(files: list[Path], calibrator) -> None:
    """Feed the logs' sessions, forecasts and telemetry to the calibrator, in log order."""
    from strategist.errors import StrategistError
    from strategist.model.forecast import read_forecast
    from telemetry.reader import LogReport, read_log
    from telemetry.session import route_from_data

    report = LogReport()
    sessions = 0  # telemetry before the first session (a log given without its start) has no route
    for m in read_log(files, topics=("/session", "/telemetry", "/forecast"), report=report):
        if m.topic == "/telemetry":
            if sessions:
                calibrator.add(m.message)
        elif m.topic == "/session":
            sessions += 1
            calibrator.start(route_from_data(m.message.route), logged_vehicle=_logged_vehicle(m.message, m.file),
                             source=str(m.file))
        else:
            try:
                calibrator.new_forecast(read_forecast(m.message.body))
            except (StrategistError, ValueError, KeyError, TypeError) as exc:  # the service would have refused it
                calibrator.notes.append(f"forecast {m.message.forecast_id} in {m.file.name} not readable, "
                                        f"left out ({type(exc).__name__}: {exc})")
    for path, why in report.torn:
        calibrator.notes.append(f"{path.name} is cut short ({why}): read to its last complete record")
    if report.undecodable:
        calibrator.notes.append(f"{report.undecodable} messages could not be decoded and were left out")


def _logged_vehicle(info, path: Path):
    from strategist.config import VehicleConfig, validate_model

    return validate_model(VehicleConfig, info.vehicle, f"{path}: /session vehicle")


def _first_session(files: list[Path]):
    """(the car, the planner settings) the first session was recorded with; InputError if
    no log has a session."""
    from strategist.config import PlannerSettings, validate_model
    from strategist.errors import InputError
    from telemetry.reader import LogReport, read_log

    report = LogReport()
    for m in read_log(files, topics=("/session",), report=report):
        return (_logged_vehicle(m.message, m.file),
                validate_model(PlannerSettings, m.message.planner, f"{m.file}: /session planner"))
    if report.torn and not report.counts:  # corrupt from its first record on
        path, why = report.torn[0]
        raise InputError(f"the log cannot be read: {why or 'it ends'} before its first complete record",
                         source=str(path))
    raise InputError("no /session record: the log does not say the route and the car it was recorded with (a "
                     "flight recorder's log starts with one; give the first of rotated files too)",
                     source=", ".join(map(str, files)))


def run(args) -> int:
    from strategist.config import load_vehicle, read_toml
    from strategist.errors import InputError
    from strategist.estimator.calibration import Calibrator, plot_fit, summary, vehicle_toml

    files = _check_files(args.logs)
    logged, settings = _first_session(files)  # the learner's priors as the team set them
    if args.vehicle is not None:
        prior, raw, raw_dir = load_vehicle(args.vehicle), read_toml(args.vehicle), args.vehicle.resolve().parent
    else:
        prior, raw, raw_dir = logged, None, None
    calibrator = Calibrator(prior, settings)
    _read(files, calibrator)
    cal = calibrator.fit()
    text, tables = vehicle_toml(cal, args.out, raw=raw, raw_dir=raw_dir)
    try:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        for path, csv in tables.items():
            path.write_text(csv)
        args.out.write_text(text)
    except OSError as exc:
        raise InputError(f"cannot write the fitted vehicle ({exc.strerror or exc})", source=exc.filename) from None
    load_vehicle(args.out)  # the file written is a car the planner takes
    out = {**cal.to_json(), "out": str(args.out), "tables": [str(p) for p in tables]}
    if args.plot:
        out["plot"] = str(plot_fit(cal, args.plot))
    if args.json:
        print(json.dumps(out))
    else:
        print(summary(cal))
        print(f"\nwrote {args.out}" + "".join(f", {p}" for p in tables) + (f"; plot {args.plot}" if args.plot else ""))
    return 0
