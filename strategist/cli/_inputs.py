"""Command-line options shared by the commands that plan: configs, route, weather."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

if TYPE_CHECKING:  # the CLI starts fast: heavy modules load when a command runs
    from strategist.config import EventConfig, PlannerSettings, VehicleConfig
    from strategist.model.route import Route
    from strategist.model.weather import Weather


def add_input_arguments(p, step_km: float = 3.0) -> None:
    """The inputs of a plan; ``step_km``: the command's default grid (for the help)."""
    p.add_argument("--event", type=Path,
                   help="event TOML, e.g. configs/events/bwsc-2023.toml (default: BWSC 2025 with the seed paper's "
                        "control stops); with --route, stops that have lat/lon are placed on that route by coordinates")
    p.add_argument("--vehicle", type=Path, help="vehicle TOML (default: the seed paper's car)")
    p.add_argument("--route", type=Path,
                   help="route: waypoint TOML, GPX, or CSV/TSV of lat, lon, alt[, speed_limit_kmh] "
                        "(default: embedded Stuart Highway)")
    p.add_argument("--speed-limits", type=Path, help="CSV of from_km, to_km, limit_kmh written onto the route")
    p.add_argument("--stops", type=Path,
                   help="control stops: CSV of lat, lon, name matched onto the route by coordinates (replaces "
                        "the event's stops; the last place is the finish if within 50 km of the route's end or "
                        "named finish, Adelaide, timing line or end)")
    p.add_argument("--forecast", type=Path,
                   help="weather forecast: Solcast or Open-Meteo JSON/CSV (default: clear sky)")
    p.add_argument("--step-km", type=float, default=None, help=f"planning grid step in km (default {step_km:g})")
    p.add_argument("--scenario", choices=("p50", "p10", "p90"), default="p50",
                   help="which sun of the forecast to plan on: its median (default) or Solcast's 10th/90th "
                        "percentile (ghi10/ghi90)")
    p.add_argument("--risk-confidence", type=float, default=None,
                   help="probability with which the plan keeps the SoC floor under the sun's error: the floor is "
                        "raised by the back-off that holds it so (default: 0, the nominal plan, for plan; 0.95 for "
                        "simulate, as the service)")


def add_nowcast_arguments(p) -> None:
    """The sun nowcast's settings, for the commands that run the MPC loop on telemetry."""
    p.add_argument("--nowcast-window-h", type=float, default=None,
                   help="driving hours of measured array power behind the sun nowcast (default 2; 0: no nowcast)")
    p.add_argument("--nowcast-decay-h", type=float, default=None,
                   help="time constant of the nowcast's return to the forecast, h (default 4; 0: no nowcast)")
    p.add_argument("--no-learning", action="store_true",
                   help="plan with the vehicle TOML and the forecast as they are: no car or sun bias learned from "
                        "the telemetry (docs/LEARNING.md)")


@dataclass
class Inputs:
    event: "EventConfig"
    vehicle: "VehicleConfig"
    route: "Route"
    weather: "Weather"
    settings: "PlannerSettings"


def load_inputs(args) -> Inputs:
    """Everything a plan needs, from the command line (bad input raises InputError): the
    event, car and route as :func:`strategist.model.problem.load_race` takes them, the
    forecast and the planner settings the flags give."""
    from strategist.config import load_planner_settings
    from strategist.model.problem import load_race
    from strategist.model.weather import ClearSkyWeather

    given = {name: getattr(args, name, None) for name in ("step_km", "nowcast_window_h", "nowcast_decay_h",
                                                         "risk_confidence")}
    overrides = {name: v for name, v in given.items() if v is not None}
    if getattr(args, "no_learning", False):
        overrides.update(learn_car=False, learn_sun=False)
    settings = load_planner_settings(overrides, source=", ".join("--" + n.replace("_", "-") for n in overrides))
    event, vehicle, route = load_race(args.event, args.vehicle, args.route, stops=args.stops,
                                      speed_limits=args.speed_limits)
    weather: Weather = ClearSkyWeather()
    scenario = getattr(args, "scenario", "p50")
    if args.forecast:
        from strategist.model.forecast import read_forecast

        weather = read_forecast(args.forecast, scenario=scenario)
    elif scenario != "p50":
        from strategist.errors import InputError

        raise InputError(f"--scenario {scenario} needs a forecast with quantiles (--forecast, Solcast's ghi10/ghi90); "
                         "the clear sky has none", field="--scenario")
    return Inputs(event, vehicle, route, weather, settings)
