"""Telemetry in: ``POST /v1/telemetry`` (one record or a batch; write token)."""

from __future__ import annotations

import json
import time
from typing import Any

from fastapi import APIRouter, Depends, Request
from pydantic import ValidationError

from telemetry import TelemetryRecord

from ..auth import require_write
from ..body import json_body
from ..openapi import AUTH, BODY, TELEMETRY_BODY, errors
from ..responses import IngestAnswer
from ..runtime import BadRecord

router = APIRouter(prefix="/v1", tags=["telemetry"])


def parse_records(body: Any) -> list[TelemetryRecord]:
    """One record or a list; errors name the record index and the field.

    Records are validated as the JSON they came as, strictly: ``"12.5"`` is not a number
    and ``1724454000`` not a time (the schema says so, and the service holds to it)."""
    items = body if isinstance(body, list) else [body]
    records, errors_ = [], []
    for i, item in enumerate(items):
        try:
            records.append(TelemetryRecord.model_validate_json(json.dumps(item), strict=True))
        except ValidationError as exc:
            for e in exc.errors():
                loc = [i, *e["loc"]] if isinstance(body, list) else list(e["loc"])
                errors_.append((loc, f"{'.'.join(map(str, e['loc'])) or 'record'}: {e['msg']}"))
    if errors_:
        raise BadRecord(errors_)
    return records


@router.post("/telemetry", dependencies=[Depends(require_write)], response_model=IngestAnswer,
             responses=errors(*AUTH, *BODY),
             summary="Post one telemetry record or a list of them (idempotent; all or nothing)",
             openapi_extra=TELEMETRY_BODY)
def post_telemetry(request: Request, body: Any = Depends(json_body)) -> dict:
    """A 200 answer means every record is in the flight log on disk. Repeated records
    (retries) are counted as duplicates and change nothing."""
    rt = request.app.state.runtime
    t0 = time.perf_counter()
    out = rt.ingest(parse_records(body))
    rt.metrics.ingest_seconds.observe(time.perf_counter() - t0)
    return out.to_json()
