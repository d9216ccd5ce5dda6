"""``strategist simulate``: a closed-loop race (truth weather, car, MPC loop)."""

from __future__ import annotations

import json
import logging
import os
import sys
from pathlib import Path
from typing import TYPE_CHECKING

from strategist.controller.policy import SCHEDULE_CHOICES

from ._inputs import add_input_arguments, add_nowcast_arguments, load_inputs

if TYPE_CHECKING:
    from strategist.model.weather import Weather

STEP_KM = 5.0
"""The closed loop's grid (``--step-km``; ``plan`` and the service: 3 km). The loop
re-plans from the measured state every stretch, so the grid's resolution matters less
than in one plan: at 5 km a 5-day race takes about 30 s, at 3 km about 45 s."""
TELEMETRY_HZ = 0.1
"""The simulated car's telemetry rate while driving (``--telemetry-hz``). The loop
decides nothing differently at 1 Hz (docs/CLOSED_LOOP.md, its table), and a 1 Hz race spends
about a minute more on the car and the estimator."""


def add_parser(sub) -> None:
    p = sub.add_parser("simulate", help="race in closed loop: a truth weather drives the car, the MPC re-plans",
                       description="The car follows the current plan through the physics under a TRUTH weather; "
                                   "its telemetry feeds the service's MPC loop (in process, or --url); re-plans "
                                   "happen as --replan says.")
    add_input_arguments(p, step_km=STEP_KM)  # --forecast is what the planner believes
    add_nowcast_arguments(p)
    p.add_argument("--truth", type=Path, help="the weather that really happens: a forecast file "
                                               "(default: the planning weather with seeded clouds and wind)")
    p.add_argument("--truth-vehicle", type=Path,
                   help="the car as it really is (a vehicle TOML): the simulated car drives with its physics while "
                        "the loop plans with --vehicle and learns the difference from the telemetry (default: "
                        "the car is as --vehicle says)")
    p.add_argument("--replan", choices=SCHEDULE_CHOICES, default="event",
                   help="event (default): the event config's [replan] schedule, as the service runs it; daily: "
                        "07:30 each morning; stops: also on arriving at each control stop; adaptive: also "
                        "whenever the SoC strays 4 %% from the plan; never: open loop")
    log = p.add_mutually_exclusive_group()
    log.add_argument("--log", type=Path, default=Path("simulation.mcap"), help="MCAP flight log to write")
    log.add_argument("--no-log", action="store_true", help="no flight log: the library's MPC loop without the "
                                                           "service's runtime and recorder (faster)")
    p.add_argument("--seed", type=int, default=0, help="seed of the truth perturbation and driver noise")
    p.add_argument("--driver-noise", type=float, default=0.0,
                   help="driver speed noise, fraction of the plan (e.g. 0.03)")
    p.add_argument("--telemetry-hz", type=float, default=TELEMETRY_HZ,
                   help=f"telemetry rate while driving (default {TELEMETRY_HZ:g} Hz: one record every 10 s; "
                        "a team's car sends 1 Hz, which the loop handles the same, only slower to simulate)")
    p.add_argument("--url", help="a running service to feed instead of the in-process loop "
                                 "(tokens: STRATEGIST_WRITE_TOKEN, STRATEGIST_READ_TOKEN); --forecast is uploaded "
                                 "to it; it plans on its own grid and [replan] schedule (--replan event or never)")
    p.add_argument("--no-clairvoyant", action="store_true",
                   help="skip the comparison with the plan made knowing the truth (regret_pct)")
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.add_argument("--quiet", action="store_true")
    p.set_defaults(run=run)


def run(args) -> int:
    """Every failure ends as a message and an exit code, never a traceback: bad input 2,
    no plan to start from 3 or 4 (as ``plan``), a race not finished 3, anything else 1
    (``STRATEGIST_DEBUG=1`` shows the traceback)."""
    from strategist.errors import InputError, StrategistError

    try:
        return _run(args)
    except (StrategistError, KeyboardInterrupt):
        raise
    except OSError as exc:  # a truth file or log that cannot be read or written
        raise InputError(exc.strerror or str(exc), source=exc.filename) from exc
    except Exception as exc:  # noqa: BLE001 - a message, not a traceback
        if os.environ.get("STRATEGIST_DEBUG"):
            raise
        raise StrategistError(f"the simulation failed unexpectedly: {type(exc).__name__}: {exc} "
                              "(STRATEGIST_DEBUG=1 shows where)") from exc


def learned_summary(learned: dict) -> str:
    """One line of what the loop learned: each identified parameter against its prior."""
    parts = []
    for name, p in learned["parameters"].items():
        if not p["identified"]:
            continue
        parts.append(f"{name} {p['value']:.4g} ± {p['std']:.2g} (TOML {p['prior']:.4g})")
    return "; ".join(parts) or "nothing identified yet (the TOML and the forecast as they are)"


class _OneLine(logging.Formatter):
    """Log records as one line each: a failed re-plan is a message, not a traceback."""

    def format(self, record: logging.LogRecord) -> str:
        msg = f"strategist simulate: {record.getMessage()}"
        if record.exc_info and record.exc_info[1] is not None:
            exc = record.exc_info[1]
            msg += f" ({type(exc).__name__}: {exc})"
        return msg


def _quiet_service_log() -> None:
    log = logging.getLogger("strategist.service")
    if not log.handlers and not logging.getLogger().handlers:
        handler = logging.StreamHandler(sys.stderr)
        handler.setFormatter(_OneLine())
        handler.setLevel(logging.WARNING)
        log.addHandler(handler)


def _run(args) -> int:
    from service.runtime import RaceInputs
    from service.simulator import simulate_race
    from strategist.errors import InputError
    from strategist.simulator.perturbed import PerturbedWeather

    if args.url is not None:
        for flag, name in (("--step-km", "step_km"), ("--nowcast-window-h", "nowcast_window_h"),
                           ("--nowcast-decay-h", "nowcast_decay_h"), ("--risk-confidence", "risk_confidence")):
            if getattr(args, name) is not None:
                raise InputError(f"{flag} cannot apply to a running service (--url): it plans with its own "
                                 f"{name} setting (STRATEGIST_{name.upper()})")
    if args.url is None and args.step_km is None:
        args.step_km = STEP_KM
    inputs = load_inputs(args)
    if not os.environ.get("STRATEGIST_DEBUG"):
        _quiet_service_log()
    if args.truth:
        from strategist.model.forecast import read_forecast

        truth: Weather = read_forecast(args.truth)
    else:
        truth = PerturbedWeather(inputs.weather, seed=args.seed)
    body = None
    if args.forecast:
        from strategist.model.forecast import forecast_body

        body = forecast_body(args.forecast)
    truth_vehicle = None
    if args.truth_vehicle is not None:
        from strategist.config import load_vehicle

        truth_vehicle = load_vehicle(args.truth_vehicle)
    log = None if args.no_log else args.log
    if log is not None and log.exists() and args.url is None:
        log.unlink()  # a new race, a new log

    shown: list[tuple | None] = [None]

    def progress(t):  # one line per simulated hour
        hour = (t.year, t.month, t.day, t.hour)
        if not args.quiet and hour != shown[0]:
            shown[0] = hour
            print(f"  {t.tz_convert(inputs.event.timezone):%a %d %b %H:%M}", file=sys.stderr, flush=True)

    res = simulate_race(RaceInputs(inputs.event, inputs.vehicle, inputs.route, body), truth, replan=args.replan,
                        log_path=log, step_km=inputs.settings.step_km,
                        nowcast_window_h=inputs.settings.nowcast_window_h,
                        nowcast_decay_h=inputs.settings.nowcast_decay_h,
                        risk_confidence=args.risk_confidence, scenario=args.scenario,
                        clairvoyant=not args.no_clairvoyant, seed=args.seed, truth_vehicle=truth_vehicle,
                        learn=not args.no_learning,
                        driver_noise=args.driver_noise, telemetry_period_s=1.0 / args.telemetry_hz, url=args.url,
                        token=os.environ.get("STRATEGIST_WRITE_TOKEN"),
                        read_token=os.environ.get("STRATEGIST_READ_TOKEN"),
                        progress=progress)
    if args.json:
        print(json.dumps(res.to_json()))
    else:
        print(f"{'finished' if res.finished else 'did not finish'}: {res.reason}")
        if res.finished:
            print(f"driving time {res.driving_time_h:.2f} h, finish {res.finish_time}"
                  + (f"; knowing the truth {res.clairvoyant_driving_time_h:.2f} h (regret {res.regret_pct:.2f} %)"
                     if res.regret_pct is not None else ""))
        print(f"min SoC {res.min_soc:.3f} at km {res.min_soc_km:.0f}; {res.replans} plans made, "
              f"{res.plans_followed} followed" + (f"; log {res.log}" if res.log else ""))
        if res.below_floor_km is not None:
            print(f"below the floor {res.floor_soc:.2f} by {res.below_floor_soc:.3f} at km {res.below_floor_km:.0f}: "
                  f"{res.below_floor_reason}")
        if res.learned:
            print("learned: " + learned_summary(res.learned))
        if res.battery_limited_km > 0:
            print(f"the pack could not deliver the power asked over {res.battery_limited_km:.1f} km: "
                  "driven slower there")
        for d in res.days:
            print(f"  {d['date']}: km {d['km_start']:6.0f} -> {d['km_end']:6.0f}, SoC {d['soc_start']:.2f} -> "
                  f"{d['soc_end']:.2f} (min {d['soc_min']:.2f})")
    return 0 if res.finished else 3
