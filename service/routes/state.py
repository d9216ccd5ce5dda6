"""The race state out: ``/v1/state``, ``/healthz`` and ``/metrics``."""

from __future__ import annotations

from fastapi import APIRouter, Depends, Request
from fastapi.responses import Response

from telemetry import StateRecord

from ..auth import require_read

router = APIRouter(tags=["state"])


@router.get("/v1/state", dependencies=[Depends(require_read)], response_model=StateRecord,
            summary="The estimated race state")
def get_state(request: Request) -> StateRecord:
    return request.app.state.runtime.state()


@router.get("/healthz", summary="Liveness: no token needed")
def healthz(request: Request) -> dict:
    rt = request.app.state.runtime
    return {"status": "ok", "plan": rt.plan is not None, "last_failure": rt.last_failure}


@router.get("/metrics", dependencies=[Depends(require_read)], summary="Prometheus metrics")
def metrics(request: Request) -> Response:
    from prometheus_client import CONTENT_TYPE_LATEST

    return Response(request.app.state.runtime.metrics.render(), media_type=CONTENT_TYPE_LATEST)
