"""Telemetry: message schemas, the MCAP flight recorder, log readers and replay."""

from .reader import LogMessage, read_log, to_dataframe
from .recorder import FlightRecorder
from .schemas import (
    MAX_DISTANCE_KM,
    TIME_PATTERN,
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

# The schemas' names (telemetry.schemas.__all__) spelled out, so linters see the re-exports.
__all__ = ["FlightRecorder", "LogMessage", "read_log", "to_dataframe",
           "TelemetryRecord", "ForecastMessage", "ReplanRequest", "PlanRecord", "StateRecord", "EstimateRecord",
           "LocationFix", "SessionInfo", "RouteData", "TOPICS", "TIME_PATTERN", "MAX_DISTANCE_KM"]
