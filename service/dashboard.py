"""The chase-car dashboard's data: route geometry, the measured trace and the live stream.

The page itself (``service/static/``) is plain HTML, JS and CSS served from the package:
no CDN, no map tiles, nothing from another host. It takes the read token from the URL
fragment (``/#token=...``, which browsers never send) and sends it only in an
``Authorization: Bearer`` header. The live updates are a ``text/event-stream`` body the
page reads with ``fetch()`` (the browser's EventSource cannot send headers, and a token
in a query string ends up in access logs).

Everything here only reads the runtime: ``state()``, ``advice()``, ``plan``,
``last_failure``, ``estimator.count`` and the planning problem, as the other routes do.
"""

from __future__ import annotations

import asyncio
import datetime as dt
import json
import logging
import signal
import threading
from collections import deque
from pathlib import Path
from typing import Any, AsyncIterator

import numpy as np
from fastapi.encoders import jsonable_encoder
from pydantic import AwareDatetime, BaseModel, Field
from starlette.concurrency import run_in_threadpool

from .runtime import STALE_AFTER_H

__all__ = ["RouteGeometry", "RouteStop", "MeasuredTrace", "Dashboard", "dashboard_for", "event_stream",
           "STATIC_DIR", "ASSETS"]

log = logging.getLogger("strategist.service")

STATIC_DIR = Path(__file__).with_name("static")
ASSETS = {"app.js": "text/javascript; charset=utf-8", "app.css": "text/css; charset=utf-8"}
"""The page's assets (served by name from STATIC_DIR: nothing else is reachable)."""

POLL_S = 0.5
"""How often a stream looks for new telemetry or a new plan."""
HEARTBEAT_S = 10.0
"""A comment line this often keeps the connection (and the page's watchdog) alive."""
LIFETIME_S = 60.0
"""A stream ends after this long and the page reconnects: it never holds a shutdown longer."""


# --------------------------------------------------------------------------- models
class RouteStop(BaseModel):
    name: str
    km: float
    lat: float
    lon: float
    duration_min: float


class RouteGeometry(BaseModel):
    """The route as the planner has it, thinned for drawing: ``km``, ``lat`` and ``lon``
    are parallel lists (at most a few thousand points, always the start and the finish)."""

    name: str
    start_km: float
    finish_km: float
    """Where the race ends (the timed finish, which may lie before the route's end)."""
    length_km: float
    km: list[float]
    lat: list[float]
    lon: list[float]
    control_stops: list[RouteStop]


class MeasuredTrace(BaseModel):
    """What the car measured lately (read back from the flight log when the service
    started, then sampled from the state estimator): parallel lists, oldest first, one
    point per ``spacing_s`` of telemetry time plus the newest."""

    time: list[AwareDatetime]
    distance_km: list[float]
    speed_kmh: list[float | None]
    soc: list[float | None]
    spacing_s: float
    window_h: float = Field(description="points older than this before the newest are dropped")
    complete: bool = Field(True, description="False while the service is still reading the trace back from its "
                                              "flight log (ask again in a few seconds)")


# --------------------------------------------------------------------------- geometry
def route_geometry(runtime, max_points: int = 1500) -> RouteGeometry:
    """The route thinned to about ``max_points`` evenly spaced points, with the grid's
    control stops (placed where the planner placed them)."""
    problem = runtime.strategist.problem
    route, grid = problem.route, problem.grid
    d = np.asarray(route.distance_m, dtype=float)
    if len(d) > max_points:
        # Even spacing in distance: 3000 km at 2 km keeps every bend a tablet can show.
        s = np.linspace(d[0], d[-1], max_points)
        lat, lon = route.position_at(s)
    else:
        s, lat, lon = d, np.asarray(route.lat), np.asarray(route.lon)
    stops = [RouteStop(name=name, km=round(float(grid.node_m[k]) / 1000.0, 3), lat=round(float(grid.node_lat[k]), 6),
                       lon=round(float(grid.node_lon[k]), 6), duration_min=round(float(dur) / 60.0, 1))
             for k, name, dur in zip(grid.stop_nodes, grid.stop_names, grid.stop_duration_s)]
    return RouteGeometry(name=route.name, start_km=float(grid.node_m[0]) / 1000.0,
                         finish_km=float(grid.node_m[-1]) / 1000.0, length_km=route.length_m / 1000.0,
                         km=[round(float(x) / 1000.0, 3) for x in s], lat=[round(float(x), 5) for x in lat],
                         lon=[round(float(x), 5) for x in lon], control_stops=stops)


# --------------------------------------------------------------------------- trace
class TraceBuffer:
    """The measured trace: a daemon thread that reads the newest flight-log files once
    (so a reloaded page or a restarted service still has the day), then samples the
    estimator when its telemetry count changes (a cheap integer comparison twice a
    second; the state is read through ``runtime.state()``, under the runtime's lock)."""

    def __init__(self, runtime, *, spacing_s: float = 10.0, window_h: float = 14.0, max_points: int = 6000,
                 backfill_files: int = 3, poll_s: float = POLL_S):
        self.runtime = runtime
        self.spacing_s, self.window_h, self.poll_s = spacing_s, window_h, poll_s
        self.backfill_files = backfill_files
        self._points: deque[tuple[dt.datetime, float, float | None, float | None]] = deque(maxlen=max_points)
        self._tail: tuple | None = None
        self._lock = threading.Lock()
        self.ready = threading.Event()
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="dashboard-trace", daemon=True)
        self._thread.start()

    def stop(self) -> None:
        self._stop.set()

    def _add(self, t, km: float, speed: float | None, soc: float | None) -> None:
        t = t.to_pydatetime() if hasattr(t, "to_pydatetime") else t
        p = (t, round(km, 4), None if speed is None else round(speed, 2), None if soc is None else round(soc, 5))
        with self._lock:
            newest = self._tail or (self._points[-1] if self._points else None)
            if newest is not None and t <= newest[0]:
                return  # not newer than what we have (a record out of order, or the backfill's overlap)
            if not self._points or (t - self._points[-1][0]).total_seconds() >= self.spacing_s:
                self._points.append(p)
                self._tail = None
            else:
                self._tail = p

    def _backfill(self) -> None:
        from strategist.estimator.state import RaceEstimator
        from telemetry import read_log
        from telemetry.reader import log_files

        files = log_files(self.runtime.settings.log_dir)[-self.backfill_files:]
        last = None
        for m in read_log(files, topics=["/telemetry"], decode=()):  # cheap: no decoding
            last = m.log_time
        if last is None:
            return
        since = last - dt.timedelta(hours=self.window_h)
        est = RaceEstimator.for_route(self.runtime.strategist.problem)
        n = 0
        for m in read_log(files, topics=["/telemetry"]):
            if m.log_time < since or est.ingest(m.message).duplicate or est.distance_m is None:
                continue
            self._add(est.time, est.distance_m / 1000.0, est.speed_kmh, est.soc)
            n += 1
        if n:
            log.info("dashboard: %d measured points read back from %d log file(s)", n, len(files))

    def _run(self) -> None:
        try:
            self._backfill()
        except Exception as exc:  # noqa: BLE001 - a log it cannot read must not stop the live trace
            log.warning("dashboard: could not read the trace back from the log: %s", exc)
        finally:
            self.ready.set()
        last = None
        while not self._stop.wait(self.poll_s):
            try:
                n = self.runtime.estimator.count
                if n == last:
                    continue
                last = n
                st = self.runtime.state()
                if st.time is not None and st.distance_km is not None:
                    self._add(st.time, st.distance_km, st.speed_kmh, st.soc)
            except Exception as exc:  # noqa: BLE001 - keep sampling
                log.warning("dashboard: trace sample failed: %s", exc)

    def trace(self, wait_s: float = 2.0) -> MeasuredTrace:
        """The trace; while the log is still being read back (``complete`` False) what
        there is so far, after waiting up to ``wait_s`` for it."""
        self.ready.wait(wait_s)
        with self._lock:
            pts = list(self._points) + ([self._tail] if self._tail is not None else [])
        if pts:
            start = pts[-1][0] - dt.timedelta(hours=self.window_h)
            pts = [p for p in pts if p[0] >= start]
        cols: list[Any] = list(zip(*pts)) if pts else [[], [], [], []]
        return MeasuredTrace(time=list(cols[0]), distance_km=list(cols[1]), speed_kmh=list(cols[2]),
                             soc=list(cols[3]), spacing_s=self.spacing_s, window_h=self.window_h,
                             complete=self.ready.is_set())


class Dashboard:
    """Per-app dashboard helpers: the route geometry (computed once) and the trace."""

    def __init__(self, runtime) -> None:
        self.runtime = runtime
        self._geometry: RouteGeometry | None = None
        self.trace = TraceBuffer(runtime)

    def geometry(self) -> RouteGeometry:
        if self._geometry is None:
            self._geometry = route_geometry(self.runtime)
        return self._geometry


_create_lock = threading.Lock()


def dashboard_for(app) -> Dashboard:
    """The app's Dashboard, made on first use (its trace thread starts then)."""
    with _create_lock:
        dash = getattr(app.state, "dashboard", None)
        if dash is None:
            dash = app.state.dashboard = Dashboard(app.state.runtime)
        return dash


# --------------------------------------------------------------------------- stream
def plan_summary(rec, now: dt.datetime) -> dict[str, Any] | None:
    """The plan's identity and health (no profile): status, message, age, and the age past
    which the service calls it stale (the page ages the plan between events by this rule,
    not one of its own)."""
    if rec is None:
        return None
    return {"plan_id": rec.plan_id, "status": rec.status, "message": rec.message, "created_at": rec.created_at,
            "age_s": (now - rec.created_at).total_seconds(), "stale_after_s": STALE_AFTER_H * 3600.0,
            "warm_start": rec.warm_start, "solve_time_s": rec.solve_time_s, "forecast_id": rec.forecast_id}


def _risk(rec) -> Any:
    """A plan's risk object, wherever a later plan carries it (None if it does not)."""
    risk = getattr(rec, "risk", None)
    if risk is None and isinstance(rec.plan, dict):
        risk = rec.plan.get("risk")
    return risk


def plan_profile(runtime, rec) -> dict[str, Any]:
    """What the page draws of a plan: speeds and SoC along the distance, stops, camps."""
    p = rec.plan or {}
    nodes, segs = p.get("nodes", {}), p.get("segments", {})
    battery = runtime.strategist.problem.vehicle.battery
    return jsonable_encoder({
        "plan_id": rec.plan_id, "status": rec.status, "message": rec.message, "created_at": rec.created_at,
        "timezone": p.get("timezone"),
        "nodes": {k: nodes.get(k, []) for k in ("distance_km", "soc", "speed_kmh")},
        "segments": {k: segs.get(k, []) for k in ("start_km", "end_km", "mean_speed_kmh", "speed_limit_kmh")},
        "control_stops": p.get("control_stops", []), "camps": p.get("camps", []),
        "totals": {k: v for k, v in p.get("totals", {}).items() if not isinstance(v, (list, dict))},
        "risk": _risk(rec), "soc_min": battery.soc_min, "soc_max": battery.soc_max,
        "soc_deviation": getattr(getattr(getattr(runtime, "event", None), "replan", None), "soc_deviation", None),
    })


def snapshot(runtime) -> dict[str, Any]:
    """The state event: the estimated state, the advice (if there is a plan), the plan's
    health, and the server's clock (so the page can age the plan between events)."""
    now = runtime.clock()
    rec = runtime.plan  # read once: the worker may replace it
    advice, advice_error = None, None
    if rec is not None and rec.plan is not None:
        try:
            advice = runtime.advice()
        except (LookupError, ValueError, KeyError, IndexError) as exc:
            advice_error = str(exc)
    return jsonable_encoder({"server_time": now, "state": runtime.state(), "plan": plan_summary(rec, now),
                             "risk": None if rec is None else _risk(rec),
                             "last_failure": runtime.last_failure, "advice": advice, "advice_error": advice_error})


def sse(event: str, data: Any) -> str:
    return f"event: {event}\ndata: {json.dumps(data, separators=(',', ':'), allow_nan=False)}\n\n"


def server_exiting() -> bool:
    """Whether uvicorn has been asked to stop. Its graceful shutdown waits for every open
    response, so a stream must end itself: uvicorn (run from the main thread, as
    ``strategist serve`` does) handles SIGINT/SIGTERM with its ``Server.handle_exit``,
    which sets ``should_exit``. Elsewhere this is False and the stream's lifetime bounds
    the wait."""
    try:
        server = getattr(signal.getsignal(signal.SIGTERM), "__self__", None)
    except (ValueError, TypeError):
        return False
    return bool(getattr(server, "should_exit", False))


async def event_stream(request, runtime, *, poll_s: float = POLL_S, lifetime_s: float = LIFETIME_S,
                       heartbeat_s: float = HEARTBEAT_S) -> AsyncIterator[str]:
    """Server-sent events: ``plan`` (the profile, when the plan changes) and ``state``
    (when telemetry, the plan or the last failure changes), a comment as heartbeat. Ends
    when the client goes, when the server shuts down, or after ``lifetime_s``."""
    loop = asyncio.get_running_loop()
    end = loop.time() + lifetime_s
    yield "retry: 2000\n\n"
    last_key: tuple | None = None
    last_plan: str | None = None
    last_sent = loop.time()
    while True:
        if server_exiting() or await request.is_disconnected():
            return
        rec = runtime.plan
        key = (runtime.estimator.count, None if rec is None else rec.plan_id, runtime.last_failure)
        if key != last_key:
            last_key = key
            if rec is not None and rec.plan_id != last_plan and rec.plan is not None:
                last_plan = rec.plan_id
                yield sse("plan", await run_in_threadpool(plan_profile, runtime, rec))
            yield sse("state", await run_in_threadpool(snapshot, runtime))
            last_sent = loop.time()
        elif loop.time() - last_sent >= heartbeat_s:
            yield ": heartbeat\n\n"
            last_sent = loop.time()
        if loop.time() >= end:
            yield sse("reconnect", {"after_s": lifetime_s})
            return
        await asyncio.sleep(poll_s)
