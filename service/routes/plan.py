"""Plans out and re-plans on demand: ``/v1/plan``, ``/v1/advice``, ``POST /v1/replan``."""

from __future__ import annotations

from fastapi import APIRouter, Depends, HTTPException, Query, Request, status
from fastapi.responses import JSONResponse

from telemetry import PlanRecord

from ..auth import require_read, require_write

router = APIRouter(prefix="/v1", tags=["plan"])


@router.post("/replan", dependencies=[Depends(require_write)], status_code=status.HTTP_202_ACCEPTED,
             summary="Re-plan now from the current state; returns at once unless wait=true")
def post_replan(request: Request, wait: bool = Query(False, description="wait for the plan")):
    rt = request.app.state.runtime
    rid, job = rt.request_replan("api")
    if not wait:
        return {"request_id": rid, "status": "queued"}
    if not job.done.wait(timeout=rt.settings.solve_time_limit_s * 3 + 60):
        raise HTTPException(status.HTTP_504_GATEWAY_TIMEOUT, "re-plan still running")
    rec, current = job.result, rt.plan  # rt.plan read once: the worker may replace it
    body = {"request_id": rid, "plan_id": rec.plan_id if rec else None, "status": rec.status if rec else "error",
            "message": rec.message if rec else (rt.last_failure or "re-plan failed"),
            "current_plan_id": current.plan_id if current else None}
    return JSONResponse(body, status_code=status.HTTP_200_OK)


@router.get("/plan", dependencies=[Depends(require_read)], response_model=PlanRecord,
            summary="The current plan (the CLI's plan JSON), with its id, start state, forecast and solver status")
def get_plan(request: Request) -> PlanRecord:
    rt = request.app.state.runtime
    rec = rt.plan  # read once: the worker may replace it
    if rec is None:
        raise HTTPException(status.HTTP_404_NOT_FOUND, rt.last_failure or "no plan yet (one is being made)")
    return rec


@router.get("/advice", dependencies=[Depends(require_read)],
            summary="Target speed now, next control stop with ETA and SoC, today's expected camp")
def get_advice(request: Request) -> dict:
    try:
        return request.app.state.runtime.advice()
    except LookupError as exc:
        raise HTTPException(status.HTTP_404_NOT_FOUND, str(exc)) from None
