"""The chase-car dashboard: ``GET /`` (the page), ``/v1/route``, ``/v1/trace``, ``/v1/stream``.

The page and its assets need no token (they hold no data); everything with race data
needs the read token, sent by the page as a Bearer header.
"""

from __future__ import annotations

from fastapi import APIRouter, Depends, HTTPException, Request, status
from fastapi.responses import FileResponse, StreamingResponse

from ..auth import require_read
from ..dashboard import ASSETS, STATIC_DIR, MeasuredTrace, RouteGeometry, dashboard_for, event_stream
from ..openapi import AUTH, SSE_EVENT, errors

router = APIRouter(tags=["dashboard"])

# The page loads nothing from another host, and says so to the browser.
_PAGE_HEADERS = {
    "Content-Security-Policy": "default-src 'none'; script-src 'self'; style-src 'self'; connect-src 'self'; "
                               "img-src 'self' data:; base-uri 'none'; form-action 'none'; frame-ancestors 'none'",
    "Referrer-Policy": "no-referrer",
    "X-Content-Type-Options": "nosniff",
    "Cache-Control": "no-cache",
}


@router.get("/", include_in_schema=False)
def page() -> FileResponse:
    return FileResponse(STATIC_DIR / "index.html", media_type="text/html; charset=utf-8", headers=_PAGE_HEADERS)


@router.get("/dashboard/{name}", include_in_schema=False)
def asset(name: str) -> FileResponse:
    if name not in ASSETS:
        raise HTTPException(status.HTTP_404_NOT_FOUND, "no such file")
    return FileResponse(STATIC_DIR / name, media_type=ASSETS[name], headers=_PAGE_HEADERS)


@router.get("/v1/route", dependencies=[Depends(require_read)], response_model=RouteGeometry, responses=errors(*AUTH),
            summary="The route's geometry (thinned lat/lon/km) and its control stops, for drawing")
def get_route(request: Request) -> RouteGeometry:
    return dashboard_for(request.app).geometry()


@router.get("/v1/trace", dependencies=[Depends(require_read)], response_model=MeasuredTrace, responses=errors(*AUTH),
            summary="The recently measured trace: distance, speed and SoC over the last hours")
def get_trace(request: Request) -> MeasuredTrace:
    return dashboard_for(request.app).trace.trace()


@router.get("/v1/stream", dependencies=[Depends(require_read)],
            summary="Server-sent events (text/event-stream): 'plan' when the plan changes, 'state' when "
                    "telemetry arrives, 'reconnect' at its end after stream_lifetime_s (a minute)",
            response_class=StreamingResponse,
            responses={200: {"content": {"text/event-stream": {"schema": SSE_EVENT}},
                             "description": "Server-sent events; the schema is each event's (OpenAPI 3.1: a "
                                            "stream's schema describes one event): its name and its data, a JSON "
                                            "text"}, **errors(*AUTH)})
def get_stream(request: Request) -> StreamingResponse:
    rt = request.app.state.runtime
    dashboard_for(request.app)  # the trace starts sampling with the first viewer, if not before
    return StreamingResponse(event_stream(request, rt, lifetime_s=rt.settings.stream_lifetime_s),
                             media_type="text/event-stream",
                             headers={"Cache-Control": "no-cache", "X-Accel-Buffering": "no"})
