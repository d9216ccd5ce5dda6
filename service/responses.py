"""The answers of the /v1 routes, as models: the OpenAPI document is the contract, and a
fuzzer checks every answer against it (tests/test_service_fuzz.py)."""

from __future__ import annotations

from typing import Any

from pydantic import AwareDatetime, BaseModel, ConfigDict

from telemetry import PlanRecord

__all__ = ["ErrorMessage", "ValidationErrors", "IngestAnswer", "ForecastAnswer", "ReplanQueued", "ReplanDone",
           "LastReplan", "ServedPlan", "Advice", "Health", "RouteNotice"]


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


class IngestAnswer(BaseModel):
    accepted: int
    duplicates: int
    telemetry_count: int
    replans_triggered: int


class ForecastAnswer(BaseModel):
    forecast_id: str
    format: str
    sites: int
    applies: str
    """'now', or 'next re-plan' when it arrived while a solve ran (that solve finishes on
    the forecast it started with; the next one uses this)."""


class ReplanQueued(BaseModel):
    request_id: str
    status: str
    """'queued'."""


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
