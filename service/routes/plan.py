"""Plans out and re-plans on demand: ``/v1/plan``, ``/v1/advice``, ``POST /v1/replan``.

What a plan that is not a clean one looks like here (docs/SERVICE.md): ``/v1/plan`` and
``/v1/advice`` always answer with the plan *served* (the one to drive), its ``status``,
``stale`` and ``warnings``; the newest re-plan, served or refused, is ``last_replan``.
"""

from __future__ import annotations

import asyncio

from fastapi import APIRouter, Depends, HTTPException, Path, Query, Request, status
from fastapi.responses import JSONResponse
from starlette.concurrency import run_in_threadpool

from ..auth import require_read, require_write
from ..dashboard import server_exiting
from ..openapi import AUTH, errors
from ..responses import Advice, ReplanDone, ReplanQueued, ReplanStatus, ServedPlan

router = APIRouter(prefix="/v1", tags=["plan"])

_POLL_S = 0.1  # how often a waiting re-plan request looks whether it is done, or the server stopping
WAIT_MARGIN_S = 2.0
"""wait=true waits for the solve time limit plus this (the forward check), at most."""

_STATUS_LINK = {"replan_status": {"operationId": "get_replan",
                                  "parameters": {"request_id": "$response.body#/request_id"},
                                  "description": "Where the re-plan is, and its outcome once done"}}


def wait_s(settings) -> float:
    """How long POST /v1/replan?wait=true waits before it answers 202: the solve time limit
    plus a margin, within the request deadline."""
    return min(settings.solve_time_limit_s + WAIT_MARGIN_S, settings.request_deadline_s - 1.0)


@router.post("/replan", dependencies=[Depends(require_write)], status_code=status.HTTP_202_ACCEPTED,
             response_model=ReplanQueued,
             responses={200: {"model": ReplanDone, "description": "wait=true: the re-plan finished (served or not)",
                              "links": _STATUS_LINK},
                        202: {"description": "Queued or still running: GET `poll` for its outcome",
                              "links": _STATUS_LINK},
                        **errors(*AUTH, 422, 503)},
             summary="Re-plan now from the current state: 202 at once, or with wait=true 200 when it finishes "
                     "within the solve time limit + 2 s (at most the request deadline less 1 s), else 202")
async def post_replan(request: Request, wait: bool = Query(False, description="wait for the plan, within the "
                                                                                "solve time limit + 2 s")):
    rt = request.app.state.runtime
    rid, job = await run_in_threadpool(rt.request_replan, "api")
    loop = asyncio.get_running_loop()
    end = loop.time() + (wait_s(rt.settings) if wait else 0.0)
    # Waited on the event loop, not on a thread (a thread each would starve the pool), in
    # steps: uvicorn's graceful shutdown waits for every open request.
    while wait and not job.done.is_set() and loop.time() < end:
        if server_exiting() or rt.closing:
            break
        await asyncio.sleep(_POLL_S)
    if wait and (server_exiting() or rt.closing):
        raise HTTPException(status.HTTP_503_SERVICE_UNAVAILABLE, "the service is stopping; re-plan abandoned")
    st = rt.replan_status(rid)
    if st is not None and st.status == "done":
        return JSONResponse(ReplanDone(request_id=rid, plan_id=st.plan_id, status=st.plan_status,
                                       message=st.message, accepted=bool(st.accepted),
                                       current_plan_id=st.current_plan_id).model_dump(mode="json"),
                            status_code=status.HTTP_200_OK)
    poll = f"/v1/replans/{rid}"
    running = st is not None and st.status == "running"
    return JSONResponse(ReplanQueued(request_id=rid, status="running" if running else "queued",
                                     poll=poll).model_dump(mode="json"),
                        status_code=status.HTTP_202_ACCEPTED, headers={"Location": poll})


@router.get("/replans/{request_id}", dependencies=[Depends(require_read)], response_model=ReplanStatus,
            operation_id="get_replan", responses=errors(*AUTH, 404),
            summary="Where a re-plan request is (queued, running, done) and, once done, its plan's status and "
                    "whether it is served; the last 256 requests are remembered")
def get_replan(request: Request, request_id: str = Path(max_length=64)) -> ReplanStatus:
    out = request.app.state.runtime.replan_status(request_id)
    if out is None:
        raise HTTPException(status.HTTP_404_NOT_FOUND, "no such re-plan request (or too old to remember)")
    return out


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
