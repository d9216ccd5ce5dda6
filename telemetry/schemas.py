"""Message schemas: the service's request bodies and the flight recorder's channels.

Each model exports its JSON Schema (``model_json_schema``), which the MCAP recorder
registers for its channel, so a log is self-describing. Times are UTC; unknown fields,
NaN and infinities are refused with an error naming the field.
"""

from __future__ import annotations

import datetime as dt
import re
from typing import Annotated, Any, Literal

from pydantic import AwareDatetime, BaseModel, ConfigDict, Field, field_validator, model_validator
from pydantic.config import JsonDict

__all__ = [
    "TelemetryRecord",
    "ForecastMessage",
    "ReplanRequest",
    "PlanRecord",
    "StateRecord",
    "EstimateRecord",
    "LocationFix",
    "SessionInfo",
    "RouteData",
    "TOPICS",
    "TIME_PATTERN",
    "MAX_DISTANCE_KM",
]


_EPOCH = dt.datetime(1970, 1, 1, tzinfo=dt.timezone.utc)

TIME_PATTERN = (r"^(197[1-9]|19[89][0-9]|20[0-9][0-9])-(0[1-9]|1[0-2])-(0[1-9]|[12][0-9]|3[01])"
                r"T([01][0-9]|2[0-3]):[0-5][0-9]:[0-5][0-9](\.[0-9]{1,6})?"
                r"(Z|[+-](0[0-9]|1[0-3]):(00|15|30|45)|[+-]14:00)$")
"""A telemetry time as the schema states it and the service enforces it: RFC 3339 with an
offset that real zones use (|offset| <= 14 h, a multiple of 15 min: ``+23:59`` is no
zone's), years 1971-2099 (before: no such record; the future is refused per record
against the server's clock). As plain regex syntax, for JSON Schema's ECMA-262 too."""
_TIME_RE = re.compile(TIME_PATTERN)

MAX_DISTANCE_KM = 10000.0
"""The schema's bound on distance along the route (no route is longer); past the route's
own end a record is refused per record (its length is the route's, not the schema's)."""


class _Message(BaseModel):
    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)


# What the position rule of TelemetryRecord says, as JSON Schema (so the contract and a
# fuzzer know a record needs lat+lon or distance_km; the validator below enforces it).
_POSITION_SCHEMA: JsonDict = {"anyOf": [
    {"required": ["lat", "lon"], "properties": {"lat": {"type": "number"}, "lon": {"type": "number"}}},
    {"required": ["distance_km"], "properties": {"distance_km": {"type": "number"},
                                                 "lat": {"type": "null"}, "lon": {"type": "null"}}},
]}


class TelemetryRecord(_Message):
    """One measurement from the car (posted by the chase vehicle)."""

    model_config = ConfigDict(json_schema_extra=_POSITION_SCHEMA)

    time: Annotated[AwareDatetime, Field(json_schema_extra={"pattern": TIME_PATTERN})]
    """When the car measured it (RFC 3339 with its offset, a real zone's: |offset| <= 14 h in
    steps of 15 min; years 1971-2099; stored in UTC)."""
    lat: Annotated[float, Field(ge=-90, le=90)] | None = None
    lon: Annotated[float, Field(ge=-180, le=180)] | None = None
    distance_km: Annotated[float, Field(ge=0, le=MAX_DISTANCE_KM)] | None = None
    """Distance along the route, if the car knows it (else matched from lat/lon)."""
    speed_kmh: Annotated[float, Field(ge=0, le=250)]
    soc: Annotated[float, Field(ge=0, le=1)]
    """State of charge, 0..1 (not percent)."""
    battery_power_w: Annotated[float, Field(ge=-50000, le=50000)] | None = None
    """The pack's terminal power, W (positive: discharging; current times voltage)."""
    array_power_w: Annotated[float, Field(ge=0, le=10000)] | None = None
    """The array's (MPPTs') output power, W."""
    battery_current_a: Annotated[float, Field(ge=-1000, le=1000)] | None = None
    """The pack's current, A (positive: discharging)."""
    battery_voltage_v: Annotated[float, Field(ge=0, le=1500)] | None = None
    """The pack's terminal voltage, V."""
    motor_power_w: Annotated[float, Field(ge=-50000, le=50000)] | None = None
    """The motor controller's input power, W (negative: regen), without the standing load."""
    air_speed_kmh: Annotated[float, Field(ge=0, le=400)] | None = None
    """The car's speed through the air, head-on (a pitot or anemometer on the car), km/h."""

    @field_validator("time", mode="before")
    @classmethod
    def _spelled(cls, v: Any) -> Any:
        if isinstance(v, str) and not _TIME_RE.match(v):
            raise ValueError(f"{v!r} is not an RFC 3339 time with a real zone's offset (YYYY-MM-DDTHH:MM:SS[.ffffff] "
                             "then Z or +HH:MM, |offset| <= 14:00 in steps of 15 min), years 1971-2099")
        if isinstance(v, str):
            # Parsed here: a strict model takes a datetime from a validator, not its text.
            try:
                return dt.datetime.fromisoformat(v)
            except ValueError as exc:
                raise ValueError(f"{v!r} is not a date and time: {exc}") from None
        return v

    @field_validator("time")
    @classmethod
    def _utc(cls, v: dt.datetime) -> dt.datetime:
        off = v.utcoffset()
        if off is not None and (abs(off) > dt.timedelta(hours=14) or off % dt.timedelta(minutes=15)):
            raise ValueError(f"{v.isoformat()}: offset {off} is no real zone's (|offset| <= 14 h, in steps of 15 min)")
        # Year 1 or 9999 with an offset has no UTC equivalent a datetime can hold (and a
        # record before 1970 has no Unix time for the log): a bad-input error, not a crash.
        try:
            utc = v.astimezone(dt.timezone.utc)
        except OverflowError:
            raise ValueError(f"{v.isoformat()} cannot be converted to UTC (out of range)") from None
        if utc < _EPOCH:
            raise ValueError(f"{v.isoformat()} is before 1970-01-01 UTC")
        return utc

    @model_validator(mode="after")
    def _position(self):
        if (self.lat is None) != (self.lon is None):
            raise ValueError("give both lat and lon, or neither")
        if self.lat is None and self.distance_km is None:
            raise ValueError("a record needs a position: lat and lon, or distance_km")
        return self

    def key(self) -> tuple:
        """Identity for de-duplication: the estimator's (:func:`strategist.estimator.state.record_key`)."""
        from strategist.estimator.state import record_key

        return record_key(self)


class ForecastMessage(_Message):
    """A forecast as uploaded (the raw Solcast or Open-Meteo JSON) and what it became."""

    forecast_id: str
    received_at: AwareDatetime
    format: str
    """Detected format, e.g. 'solcast' or 'open-meteo'."""
    body: Any
    sites: int = 0


class ReplanRequest(_Message):
    request_id: str
    requested_at: AwareDatetime
    reason: str = "api"
    """'api', 'schedule', 'control-stop', 'soc-deviation', 'floor-guard', 'forecast', 'startup'."""


class StateRecord(_Message):
    """The estimated race state (GET /v1/state)."""

    time: AwareDatetime | None = None
    distance_km: float | None = None
    soc: float | None = None
    speed_kmh: float | None = None
    parked: bool = False
    parked_reason: str | None = None
    """'night', 'control-stop', 'stopped', 'before-start', 'finished' or None (driving)."""
    at_stop: str | None = None
    stops_served: int = 0
    race_clock_h: float | None = None
    telemetry_count: int = 0
    rejected_count: int = 0
    """Fixes the GPS tracker did not use (kept in the log, the position left as it was)."""
    last_rejection: str | None = None
    refused_count: int = 0
    """Records the service refused since it started (in the future, off the route: each
    answered as refused in its batch's answer)."""
    last_refusal: str | None = None
    placed_count: int = 0
    """Fixes off the approximate default route placed on it (flagged in their answer)."""
    learned: dict[str, Any] | None = None
    """What the telemetry so far teaches of the car and the sun, each with its 1-sigma and
    whether the data identify it (strategist.estimator.learning.LearnedModel.to_json);
    None while not learning."""


class EstimateRecord(_Message):
    """The learned car and sun at a re-plan (the /estimate channel): what the plan was made
    with, readable, and the learner's full state, so a restart or a replay goes on from it."""

    time: AwareDatetime
    """The race state's time the estimate is of."""
    plan_id: str | None = None
    """The re-plan it was made for."""
    learned: dict[str, Any]
    """strategist.estimator.learning.LearnedModel.to_json()."""
    filter_state: dict[str, Any]
    """strategist.estimator.learning.ModelLearner.state_dict()."""


class PlanRecord(_Message):
    """A plan as made by the MPC loop (GET /v1/plan and the /plan channel)."""

    plan_id: str
    created_at: AwareDatetime
    request_id: str | None = None
    status: str
    message: str = ""
    warm_start: bool = False
    solve_time_s: float | None = None
    iterations: int | None = None
    started_from: StateRecord | None = None
    forecast_id: str | None = None
    plan: dict[str, Any] | None = None
    served: bool | None = None
    """Whether the service served this plan from its making on (False: made and refused,
    the previous plan kept; None: a log written before this field, see ServiceRuntime)."""


class RouteData(_Message):
    """A route as the planner had it (raw points), so a log replays without the file."""

    name: str
    source: str
    distance_m: list[float]
    lat: list[float]
    lon: list[float]
    alt_m: list[float]
    """Cleaned altitude, as the planner used it."""
    speed_limit_kmh: list[float | None]
    """None where no limit is posted."""
    smooth_m: float = 300.0


class SessionInfo(_Message):
    """What a service run planned with: written when it starts (the /session channel)."""

    started_at: AwareDatetime
    software: str
    event: dict[str, Any]
    vehicle: dict[str, Any]
    planner: dict[str, Any]
    route: RouteData
    telemetry_count: int = 0
    """Telemetry records the run restored from its log before this session began."""


class _FoxgloveTime(_Message):
    sec: int
    nsec: int


class LocationFix(_Message):
    """foxglove.LocationFix: lets the log open on a map in Foxglove."""

    timestamp: _FoxgloveTime
    frame_id: str = "car"
    latitude: float
    longitude: float
    altitude: float = 0.0
    position_covariance: list[float] = Field(default_factory=lambda: [0.0] * 9)
    position_covariance_type: Literal[0, 1, 2, 3] = 0

    @classmethod
    def from_record(cls, rec: TelemetryRecord) -> "LocationFix":
        if rec.lat is None or rec.lon is None:
            raise ValueError("a LocationFix needs the record's lat and lon")
        ns = int(rec.time.timestamp() * 1e9)
        return cls(timestamp=_FoxgloveTime(sec=ns // 1_000_000_000, nsec=ns % 1_000_000_000),
                   latitude=rec.lat, longitude=rec.lon)


TOPICS: dict[str, tuple[str, type[BaseModel]]] = {
    "/telemetry": ("strategist.TelemetryRecord", TelemetryRecord),
    "/gps": ("foxglove.LocationFix", LocationFix),
    "/forecast": ("strategist.ForecastMessage", ForecastMessage),
    "/replan": ("strategist.ReplanRequest", ReplanRequest),
    "/plan": ("strategist.PlanRecord", PlanRecord),
    "/estimate": ("strategist.EstimateRecord", EstimateRecord),
    "/session": ("strategist.SessionInfo", SessionInfo),
}
"""Topic -> (schema name, model). Foxglove's map recognises the schema name
``foxglove.LocationFix``."""
