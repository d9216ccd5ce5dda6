"""What the OpenAPI document says beyond the routes' own models: the error answers each
route can give, the request bodies read by :mod:`service.body`, and the components
those bodies refer to.

Each route lists its errors from here, so a status code the service can answer is never
undocumented (a fuzzer reports those as failures).
"""

from __future__ import annotations

from typing import Any

from fastapi import FastAPI
from fastapi.openapi.utils import get_openapi
from pydantic import TypeAdapter

from telemetry import TelemetryRecord

from .forecast_schema import FORECAST_SCHEMA
from .responses import ErrorMessage, ValidationErrors

__all__ = ["errors", "TELEMETRY_BODY", "FORECAST_BODY", "SSE_EVENT", "MAX_BATCH", "install_openapi"]

_REF = "#/components/schemas/{model}"
_WHY = {
    401: "No bearer token, or more than one Authorization header",
    403: "A token not allowed here",
    404: "Nothing to answer yet",
    413: "Request body larger than max_body_bytes (also when sent chunked)",
    422: "Bad input: each error names its place in the body (record index, field)",
    503: "The service is stopping, or the request was not answered within request_deadline_s (Retry-After)",
}


def errors(*codes: int) -> dict[int | str, dict[str, Any]]:
    """``responses=`` entries for these status codes. Their content is spelled out (not
    ``model=``): FastAPI would document a model under the route's own media type, and
    /metrics (text/plain) answers its errors in JSON."""
    def content(model) -> dict[str, Any]:
        return {"application/json": {"schema": {"$ref": _REF.format(model=model.__name__)}}}

    return {c: {"description": _WHY[c], "content": content(ValidationErrors if c == 422 else ErrorMessage)}
            for c in codes}


AUTH = (401, 403)
BODY = (413, 422)

MAX_BATCH = 1000
"""Records one telemetry request may carry (a quarter of an hour of a 1 Hz car)."""

_RECORD = {"$ref": _REF.format(model="TelemetryRecord")}

TELEMETRY_BODY = {"requestBody": {"required": True, "content": {"application/json": {"schema": {
    "anyOf": [_RECORD, {"type": "array", "items": _RECORD, "maxItems": MAX_BATCH}],
    "description": f"One record, or a batch of at most {MAX_BATCH}, answered per record (an empty one changes "
                   "nothing). A request outside this schema is refused whole (422)"}}}}}

FORECAST_BODY = {"requestBody": {"required": True, "content": {"application/json": {"schema": FORECAST_SCHEMA}}}}

SSE_EVENT = {
    "type": "object", "required": ["event", "data"],
    "description": "One server-sent event: 'plan' (the plan's profile, when it changes), 'state' (the race state "
                   "and plan summary, its stale_after_s the age past which the service calls the plan stale, when "
                   "telemetry, the plan or the last failure changes), 'reconnect' (the "
                   "stream's end: {after_s}); comments (': heartbeat') every 10 s are not events",
    "properties": {"event": {"type": "string", "enum": ["plan", "state", "reconnect"]},
                   "data": {"type": "string", "contentMediaType": "application/json",
                            "description": "A JSON object"},
                   "id": {"type": "string"}, "retry": {"type": "integer"}}}
"""The schema of each event of GET /v1/stream (OpenAPI 3.1: a stream's schema is its events')."""


def _components() -> dict[str, Any]:
    """JSON Schemas the hand-written bodies and error answers refer to, by component name."""
    out: dict[str, Any] = {}
    for model in (TelemetryRecord, ErrorMessage, ValidationErrors):
        schema = TypeAdapter(model).json_schema(ref_template=_REF)
        out.update(schema.pop("$defs", {}))
        out[model.__name__] = schema
    return out


def install_openapi(app: FastAPI) -> None:
    """Make ``app.openapi()`` carry the components of the hand-written bodies (FastAPI
    lists only the models its routes declare: the telemetry body's $ref dangled)."""

    def openapi() -> dict[str, Any]:
        if app.openapi_schema is None:
            doc = get_openapi(title=app.title, version=app.version, description=app.description, routes=app.routes)
            doc.setdefault("components", {}).setdefault("schemas", {}).update(_components())
            app.openapi_schema = doc
        return app.openapi_schema

    app.openapi = openapi  # type: ignore[method-assign]  # FastAPI's documented way to extend the schema
