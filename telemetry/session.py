"""The /session record: what a service run planned with, and how to rebuild it."""

from __future__ import annotations

import datetime as dt

import numpy as np

from strategist.config import EventConfig, PlannerSettings, VehicleConfig
from strategist.model.route import Route

from .schemas import RouteData, SessionInfo

__all__ = ["session_info", "route_from_data", "configs_from_session"]


def _route_data(route: Route) -> RouteData:
    lim = route.speed_limit_ms * 3.6
    return RouteData(name=route.name, source=str(route.source), distance_m=route.distance_m.tolist(),
                     lat=route.lat.tolist(), lon=route.lon.tolist(), alt_m=route.alt_m.tolist(),
                     speed_limit_kmh=[None if not np.isfinite(x) else float(x) for x in lim], smooth_m=route.smooth_m)


def route_from_data(data: RouteData) -> Route:
    """The route exactly as recorded (cleaned elevation included: no re-cleaning)."""
    lim = np.array([np.nan if x is None else x for x in data.speed_limit_kmh], dtype=float) / 3.6
    return Route(data.name, data.source, np.asarray(data.distance_m), np.asarray(data.lat), np.asarray(data.lon),
                 np.asarray(data.alt_m), lim, smooth_m=data.smooth_m)


def session_info(started_at: dt.datetime, event: EventConfig, vehicle: VehicleConfig, route: Route,
                 planner: PlannerSettings, telemetry_count: int = 0) -> SessionInfo:
    from importlib.metadata import PackageNotFoundError, version

    try:
        software = f"solar-strategist {version('solar-strategist')}"
    except PackageNotFoundError:
        software = "solar-strategist"
    return SessionInfo(started_at=started_at, software=software, event=event.model_dump(mode="json"),
                       vehicle=vehicle.model_dump(mode="json"), planner=planner.model_dump(mode="json"),
                       route=_route_data(route), telemetry_count=telemetry_count)


def configs_from_session(info: SessionInfo) -> tuple[EventConfig, VehicleConfig, Route, PlannerSettings]:
    return (EventConfig.model_validate(info.event), VehicleConfig.model_validate(info.vehicle),
            route_from_data(info.route), PlannerSettings.model_validate(info.planner))
