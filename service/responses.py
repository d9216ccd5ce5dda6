"""The answers of the /v1 routes, as models: the OpenAPI document is the contract, and a
fuzzer checks every answer against it (tests/test_service_fuzz.py)."""

from __future__ import annotations

from typing import Any, Literal

from pydantic import AwareDatetime, BaseModel, ConfigDict

from telemetry import PlanRecord

__all__ = ["ErrorMessage", "ValidationErrors", "RecordResult", "IngestAnswer", "ForecastAnswer", "ReplanQueued",
           "ReplanDone", "ReplanStatus", "LastReplan", "ServedPlan", "Advice", "Health", "RouteNotice"]


class ErrorMessage(BaseModel):
    """401, 403, 404, 413, 503, 504: what went wrong, in words."""

    detail: str


class FieldError(BaseModel):
    loc: list[str | int]
    """Where: 'body', then the record index (in a batch) and the field."""
    msg: str
    type: str


class ValidationErrors(BaseModel):
    """422: every problem found, each naming its place in the body."""

    detail: list[FieldError]


class RecordResult(BaseModel):
    """What became of one record of a batch."""

    index: int
    """Its place in the batch (0 for a single record)."""
    status: Literal["accepted", "duplicate", "refused"]
    """accepted: in the flight log on disk and in the state; duplicate: a retry of a
    record already taken (nothing changed); refused: not taken (``field``, ``reason``)."""
    field: str | None = None
    """The refused record's field at fault ('time': in the future by the server's clock;
    'lat' or 'distance_km': off the route, past its end)."""
    reason: str | None = None
    note: str | None = None
    """A taken record's flag, e.g. a fix placed on the approximate default route though
    km off it."""


class IngestAnswer(BaseModel):
    """200 to every batch within the schema: each record taken or refused on its own (a
    bad record never costs the good ones); only a request outside the schema is a 422."""

    accepted: int
    duplicates: int
    refused: int
    telemetry_count: int
    replans_triggered: int
    results: list[RecordResult]
    """One per record, in the order sent."""


class ForecastAnswer(BaseModel):
    forecast_id: str
    format: str
    sites: int
    applies: Literal["at the next re-plan", "after the running re-plan"]
    """When the planner uses it: at the next re-plan, or after the running one (that solve
    finishes on the forecast it started with; the next one uses this)."""


class ReplanQueued(BaseModel):
    """202: the re-plan is queued or running; ``poll`` (GET) says when it is done."""

    request_id: str
    status: Literal["queued", "running"]
    poll: str
    """GET this (``/v1/replans/{request_id}``) for its outcome."""


class ReplanDone(BaseModel):
    request_id: str
    plan_id: str | None
    status: str
    """The new plan's status ('optimal', 'baseline', 'infeasible', 'check_failed', ...),
    or 'error' when no plan was made."""
    message: str | None
    accepted: bool
    """Whether the service serves the new plan (else it kept ``current_plan_id``)."""
    current_plan_id: str | None


class ReplanStatus(BaseModel):
    """GET /v1/replans/{request_id}: where a re-plan request is, and its outcome once done."""

    request_id: str
    status: Literal["queued", "running", "done"]
    plan_id: str | None = None
    plan_status: str | None = None
    """Done: the new plan's status, or 'error' when no plan was made."""
    message: str | None = None
    accepted: bool | None = None
    """Done: whether the service serves the plan it made."""
    current_plan_id: str | None = None


class LastReplan(BaseModel):
    """The newest re-plan, served or not."""

    plan_id: str
    created_at: AwareDatetime
    status: str
    message: str = ""
    served: bool


class ServedPlan(PlanRecord):
    """GET /v1/plan: the plan served (the one to drive), with what is wrong with it."""

    stale: bool = False
    """True when the newest re-plan was refused or failed (this plan is older than what
    the service knows), or the plan is more than ``STALE_AFTER_H`` old."""
    warnings: list[str] = []
    last_replan: LastReplan | None = None


class Advice(BaseModel):
    """GET /v1/advice: what the car should do now, and how far to trust it."""

    model_config = ConfigDict(extra="allow")

    plan_id: str
    status: str
    """The served plan's status (see /v1/plan)."""
    stale: bool
    warnings: list[str]
    target_speed_kmh: float | None = None
    speed_limit_kmh: float | None = None
    planned_soc: float | None = None
    distance_km: float | None = None
    plan_age_s: float
    next_stop: dict[str, Any] | None = None
    camp_today: dict[str, Any] | None = None
    risk: dict[str, Any] | None = None


class RouteNotice(BaseModel):
    name: str
    approximate: bool
    """True on the embedded default route (built from town coordinates: up to 10 km off
    the real road between towns)."""
    note: str | None = None


class Health(BaseModel):
    """GET /healthz: liveness for anyone; the details only with a token."""

    status: str
    route: RouteNotice
    plan: bool | None = None
    """With a token only: whether a plan is served."""
    last_failure: str | None = None
    """With a token only."""
