"""The race state out: ``/v1/state``, ``/healthz`` and ``/metrics``."""

from __future__ import annotations

from fastapi import APIRouter, Depends, Request
from fastapi.responses import PlainTextResponse, Response

from telemetry import StateRecord

from ..auth import has_read_token, require_read
from ..openapi import AUTH, errors
from ..responses import Health

router = APIRouter(tags=["state"])


@router.get("/v1/state", dependencies=[Depends(require_read)], response_model=StateRecord,
            responses=errors(*AUTH), summary="The estimated race state")
def get_state(request: Request) -> StateRecord:
    return request.app.state.runtime.state()


@router.get("/healthz", response_model=Health, response_model_exclude_none=True,
            summary="Liveness: no token needed; with the read token also whether a plan is served and the "
                    "last failure. Says whether the route is the approximate embedded default.")
def healthz(request: Request) -> Health:
    rt = request.app.state.runtime
    out = Health(status="ok", route=rt.route_notice())
    if has_read_token(request):  # the race's details are for the team only
        out.plan, out.last_failure = rt.plan is not None, rt.last_failure
    return out


@router.get("/metrics", dependencies=[Depends(require_read)], response_class=PlainTextResponse,
            responses={200: {"content": {"text/plain": {"schema": {"type": "string"}}},
                             "description": "Prometheus text exposition format"}, **errors(*AUTH)},
            summary="Prometheus metrics")
def metrics(request: Request) -> Response:
    from prometheus_client import CONTENT_TYPE_LATEST

    return Response(request.app.state.runtime.metrics.render(), media_type=CONTENT_TYPE_LATEST)
