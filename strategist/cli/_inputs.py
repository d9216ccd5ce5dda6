"""Command-line options shared by the commands that plan: configs, route, weather."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from typing import TYPE_CHECKING

if TYPE_CHECKING:  # the CLI starts fast: heavy modules load when a command runs
    from ..config import EventConfig, PlannerSettings, VehicleConfig
    from ..route import Route
    from ..weather import Weather


def add_input_arguments(p) -> None:
    p.add_argument("--event", type=Path, help="event TOML (default: BWSC 2025)")
    p.add_argument("--vehicle", type=Path, help="vehicle TOML (default: the seed paper's car)")
    p.add_argument("--route", type=Path,
                   help="route: waypoint TOML, GPX, or CSV/TSV of lat, lon, alt[, speed_limit_kmh] "
                        "(default: embedded Stuart Highway)")
    p.add_argument("--speed-limits", type=Path, help="CSV of from_km, to_km, limit_kmh written onto the route")
    p.add_argument("--stops", type=Path,
                   help="control stops: CSV of lat, lon, name matched onto the route by coordinates (replaces "
                        "the event's stops; a place at the route's end is the finish)")
    p.add_argument("--forecast", type=Path, help="weather forecast: Solcast or Open-Meteo JSON/CSV (default: clear sky)")
    p.add_argument("--step-km", type=float, default=None, help="planning grid step in km (default 3)")


@dataclass
class Inputs:
    event: "EventConfig"
    vehicle: "VehicleConfig"
    route: "Route"
    weather: "Weather"
    settings: "PlannerSettings"


def load_inputs(args) -> Inputs:
    """Everything a plan needs, from the command line (bad input raises InputError)."""
    from ..config import load_event, load_planner_settings, load_vehicle
    from ..route import load_route
    from ..weather import ClearSkyWeather

    overrides = {} if args.step_km is None else {"step_km": args.step_km}
    settings = load_planner_settings(overrides, source="--step-km")
    event = load_event(args.event)
    vehicle = load_vehicle(args.vehicle)
    route = load_route(args.route)
    if args.speed_limits:
        from ..iotools.speed_limits import apply_speed_limits, read_speed_limits

        route = apply_speed_limits(route, read_speed_limits(args.speed_limits))
    if args.stops:
        from ..iotools.places import read_places
        from ..matching import stops_from_places

        event = event.with_control_stops(stops_from_places(route, read_places(args.stops)), source=str(args.stops))
    weather = ClearSkyWeather()
    if args.forecast:
        from ..forecast import read_forecast

        weather = read_forecast(args.forecast)
    return Inputs(event, vehicle, route, weather, settings)
