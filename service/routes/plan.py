"""Plans out and re-plans on demand: ``/v1/plan``, ``/v1/advice``, ``POST /v1/replan``.

What a plan that is not a clean one looks like here (docs/SERVICE.md): ``/v1/plan`` and
``/v1/advice`` always answer with the plan *served* (the one to drive), its ``status``,
``stale`` and ``warnings``; the newest re-plan, served or refused, is ``last_replan``.
"""

from __future__ import annotations

from fastapi import APIRouter, Depends, HTTPException, Query, Request, status
from fastapi.responses import JSONResponse

from ..auth import require_read, require_write
from ..dashboard import server_exiting
from ..openapi import AUTH, errors
from ..responses import Advice, ReplanDone, ReplanQueued, ServedPlan

router = APIRouter(prefix="/v1", tags=["plan"])

_POLL_S = 0.25  # how often a waiting re-plan request looks whether the server is stopping


@router.post("/replan", dependencies=[Depends(require_write)], status_code=status.HTTP_202_ACCEPTED,
             response_model=ReplanQueued,
             responses={200: {"model": ReplanDone, "description": "wait=true: the re-plan finished (served or not)"},
                        **errors(*AUTH, 422, 503, 504)},
             summary="Re-plan now from the current state; returns at once (202) unless wait=true (200)")
def post_replan(request: Request, wait: bool = Query(False, description="wait for the plan")):
    rt = request.app.state.runtime
    rid, job = rt.request_replan("api")
    if not wait:
        return {"request_id": rid, "status": "queued"}
    budget_s = rt.settings.solve_time_limit_s * 3 + 60
    waited = 0.0
    # Waited in steps: uvicorn's graceful shutdown waits for every open request, so a
    # request waiting for a solve must give up when the server is asked to stop.
    while not job.done.wait(timeout=_POLL_S):
        waited += _POLL_S
        if server_exiting() or rt.closing:
            raise HTTPException(status.HTTP_503_SERVICE_UNAVAILABLE, "the service is stopping; re-plan abandoned")
        if waited >= budget_s:
            raise HTTPException(status.HTTP_504_GATEWAY_TIMEOUT, "re-plan still running")
    rec, current = job.result, rt.plan  # rt.plan read once: the worker may replace it
    body = {"request_id": rid, "plan_id": rec.plan_id if rec else None, "status": rec.status if rec else "error",
            "message": rec.message if rec else (rt.last_failure or "re-plan failed"),
            "accepted": bool(rec and current and rec.plan_id == current.plan_id),
            "current_plan_id": current.plan_id if current else None}
    return JSONResponse(body, status_code=status.HTTP_200_OK)


@router.get("/plan", dependencies=[Depends(require_read)], response_model=ServedPlan,
            responses=errors(*AUTH, 404),
            summary="The plan served (the CLI's plan JSON), with its id, start state, forecast, solver status, "
                    "and whether it is stale (the newest re-plan refused or failed) with warnings")
def get_plan(request: Request) -> ServedPlan:
    rt = request.app.state.runtime
    out = rt.served_plan()
    if out is None:
        raise HTTPException(status.HTTP_404_NOT_FOUND, rt.last_failure or "no plan yet (one is being made)")
    return out


@router.get("/advice", dependencies=[Depends(require_read)], response_model=Advice,
            responses=errors(*AUTH, 404),
            summary="Target speed now, next control stop with ETA and SoC, today's expected camp; the plan's "
                    "status, stale and warnings")
def get_advice(request: Request) -> dict:
    try:
        return request.app.state.runtime.advice()
    except LookupError as exc:
        raise HTTPException(status.HTTP_404_NOT_FOUND, str(exc)) from None
