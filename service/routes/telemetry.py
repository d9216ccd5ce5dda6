"""Telemetry in: ``POST /v1/telemetry`` (one record or a batch; write token)."""

from __future__ import annotations

import json
import time
from typing import Any

from fastapi import APIRouter, Depends, Request
from pydantic import ValidationError

from telemetry import TelemetryRecord

from ..auth import require_write
from ..body import parse_json, raw_body
from ..errors import BadRecord
from ..openapi import AUTH, BODY, MAX_BATCH, TELEMETRY_BODY, errors
from ..responses import IngestAnswer

router = APIRouter(prefix="/v1", tags=["telemetry"])

_MAX_VALUES = 20 * MAX_BATCH
"""Values a telemetry body may hold (a full batch of records with every field has 14 000):
bounds the work of reading a hostile one."""


def parse_records(body: Any) -> list[TelemetryRecord]:
    """One record or a list of at most MAX_BATCH; errors name the record index and the field.

    Records are validated as the JSON they came as, strictly: ``"12.5"`` is not a number
    and ``1724454000`` not a time (the schema says so, and the service holds to it). A
    request outside the schema is refused whole (422, naming every bad record): it is the
    sender's bug, and what the schema allows is answered per record."""
    if isinstance(body, list) and len(body) > MAX_BATCH:
        raise BadRecord([(["body"], f"body: {len(body)} records, more than {MAX_BATCH} in one batch")])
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
             responses=errors(*AUTH, *BODY, 503),
             summary="Post one telemetry record or a list of them (idempotent; answered per record)",
             openapi_extra=TELEMETRY_BODY)
def post_telemetry(request: Request, raw: bytes = Depends(raw_body)) -> dict:
    """200 with one result per record: each accepted one is in the flight log on disk,
    each refused one (in the future by the server's clock, off the route, past its end)
    says its field and why, and costs the others nothing. Repeated records (retries)
    are duplicates and change nothing. A request outside the schema is a 422."""
    rt = request.app.state.runtime
    t0 = time.perf_counter()
    out = rt.ingest(parse_records(parse_json(raw, _MAX_VALUES)))
    rt.metrics.ingest_seconds.observe(time.perf_counter() - t0)
    return out.to_json()
