"""Telemetry: message schemas, the MCAP flight recorder, log readers and replay."""

from .reader import LogMessage, read_log, to_dataframe
from .recorder import FlightRecorder
from . import schemas
from .schemas import (
    TOPICS,
    EstimateRecord,
    ForecastMessage,
    LocationFix,
    PlanRecord,
    ReplanRequest,
    RouteData,
    SessionInfo,
    StateRecord,
    TelemetryRecord,
)

__all__ = ["FlightRecorder", "LogMessage", "read_log", "to_dataframe", *schemas.__all__]
