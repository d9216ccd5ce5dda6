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

from .responses import ErrorMessage, ValidationErrors

__all__ = ["errors", "TELEMETRY_BODY", "FORECAST_BODY", "install_openapi"]

_REF = "#/components/schemas/{model}"
_WHY = {
    401: "No bearer token, or more than one Authorization header",
    403: "A token not allowed here",
    404: "Nothing to answer yet",
    413: "Request body larger than max_body_bytes (also when sent chunked)",
    422: "Bad input: each error names its place in the body (record index, field)",
    503: "The service is stopping",
    504: "The re-plan did not finish in time",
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

_RECORD = {"$ref": _REF.format(model="TelemetryRecord")}

TELEMETRY_BODY = {"requestBody": {"required": True, "content": {"application/json": {"schema": {
    "anyOf": [_RECORD, {"type": "array", "items": _RECORD}],
    "description": "One record, or a batch (all or nothing; an empty one changes nothing)"}}}}}

# What read_forecast takes from an upload: a Solcast response (an object with 'forecasts',
# 'estimated_actuals' or 'sites'), a list of Solcast periods, one Open-Meteo location (an
# object with 'hourly' or 'minutely_15'), or a list of them. The parsers check the rest.
FORECAST_BODY = {"requestBody": {"required": True, "content": {"application/json": {"schema": {
    "description": "A Solcast- or Open-Meteo-shaped forecast (format detected from the content)",
    # Flat alternatives (no anyOf inside anyOf): simpler for readers and fuzzers alike.
    "anyOf": [
        *({"type": "object", "required": [key], "title": f"{provider} ({key})"}
          for provider, key in (("Solcast", "forecasts"), ("Solcast", "estimated_actuals"), ("Solcast", "sites"),
                                ("Open-Meteo location", "hourly"), ("Open-Meteo location", "minutely_15"))),
        {"type": "array", "minItems": 1, "items": {"type": "object"},
         "title": "Open-Meteo locations or Solcast periods"},
    ]}}}}}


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

    app.openapi = openapi
