"""Telemetry in: ``POST /v1/telemetry`` (one record or a batch; write token)."""

from __future__ import annotations

import time
from typing import Any

from fastapi import APIRouter, Body, Depends, Request
from pydantic import TypeAdapter, ValidationError

from telemetry import TelemetryRecord

from ..auth import require_write
from ..runtime import BadRecord

router = APIRouter(prefix="/v1", tags=["telemetry"])

_SCHEMA = TypeAdapter(TelemetryRecord | list[TelemetryRecord]).json_schema(ref_template="#/components/schemas/{model}")


def parse_records(body: Any) -> list[TelemetryRecord]:
    """One record or a list; errors name the record index and the field."""
    items = body if isinstance(body, list) else [body]
    records, errors = [], []
    for i, item in enumerate(items):
        try:
            records.append(TelemetryRecord.model_validate(item))
        except ValidationError as exc:
            for e in exc.errors():
                loc = [i, *e["loc"]] if isinstance(body, list) else list(e["loc"])
                errors.append((loc, f"{'.'.join(map(str, e['loc'])) or 'record'}: {e['msg']}"))
    if errors:
        raise BadRecord(errors)
    return records


@router.post("/telemetry", dependencies=[Depends(require_write)],
             summary="Post one telemetry record or a list of them (idempotent; all or nothing)",
             openapi_extra={"requestBody": {"required": True, "content": {"application/json": {"schema": _SCHEMA}}}})
def post_telemetry(request: Request, body: Any = Body(..., include_in_schema=False)) -> dict:
    """A 200 answer means every record is in the flight log on disk. Repeated records
    (retries) are counted as duplicates and change nothing."""
    rt = request.app.state.runtime
    t0 = time.perf_counter()
    out = rt.ingest(parse_records(body))
    rt.metrics.ingest_seconds.observe(time.perf_counter() - t0)
    return out.to_json()
