"""The service's engine room: the library's MPC loop with a flight recorder, a lock and a
re-plan worker thread.

Everything the HTTP layer does goes through :class:`ServiceRuntime`; when to re-plan and
which plan to follow is the library's :class:`~strategist.controller.loop.MPCLoop`. Ingestion holds a
short lock (validate, update the estimator, append to the flight log, fsync); the solver
runs on its own thread and never holds that lock, so telemetry keeps flowing while a
re-plan runs. A forecast never waits for a solve either: it is recorded at once and
handed to the worker, which applies it between solves. On start the runtime finishes
the torn log a crash left (:mod:`telemetry.recovery`) and replays its log directory, so
a restart loses nothing that was acknowledged and comes back with the same state and
the plan it was serving. Stopping never waits for a running solve (it is abandoned).
"""

from __future__ import annotations

import datetime as dt
import logging
import os
import threading
import uuid
from dataclasses import dataclass, field
from typing import Any, Callable


from strategist.config import EventConfig, PlannerSettings, VehicleConfig, is_default_config, load_event, load_vehicle
from strategist.controller.loop import MPCLoop
from strategist.controller.mpc import Strategist
from strategist.controller.plan import CLEAN_STATUSES, Plan
from strategist.errors import StrategistError
from strategist.model.route import Route, load_route
from strategist.model.weather import ClearSkyWeather
from telemetry import FlightRecorder, ForecastMessage, LocationFix, PlanRecord, ReplanRequest, StateRecord, read_log
from telemetry.reader import LogReport
from telemetry.recorder import RecorderClosed
from telemetry.recovery import finalise_torn_logs
from telemetry.session import session_info

from .metrics import Metrics
from .responses import LastReplan, RouteNotice, ServedPlan
from .settings import ServiceSettings

__all__ = ["ServiceRuntime", "BadRecord"]

log = logging.getLogger("strategist.service")

STALE_AFTER_H = 6.0
"""A served plan older than this is stale (as the dashboard's amber banner says)."""
FORECAST_MAX_OFF_ROUTE_KM = 100.0
"""A forecast none of whose sites is this close to the route is for somewhere else."""
CLOSE_WAIT_S = 2.0
"""How long stopping waits for the re-plan worker before abandoning its solve."""

APPROXIMATE_ROUTE_NOTE = (
    "the service runs on the embedded default route, built from town coordinates and great circles: "
    "up to 10 km off the real road between towns, so a real car's GPS is often refused as off the route. "
    "Race on a surveyed route: set route = \"FILE\" (GPX or CSV/TSV of lat, lon, alt_m) in the [service] "
    "table of the --config file, or STRATEGIST_ROUTE=FILE")


class BadRecord(Exception):
    """A request the service refuses: carries (location, message) pairs for a 422."""

    def __init__(self, errors: list[tuple[list, str]]):
        super().__init__("; ".join(m for _, m in errors))
        self.errors = errors


def _lower_priority(niceness: int = 10) -> None:
    """Make the calling thread yield the CPU to ingestion (Linux: threads have their own
    nice value). Telemetry latency matters more than a re-plan finishing a few ms sooner."""
    try:
        os.setpriority(os.PRIO_PROCESS, threading.get_native_id(), niceness)
    except (AttributeError, OSError):  # not Linux, or not allowed: run at normal priority
        pass


def utcnow() -> dt.datetime:
    return dt.datetime.now(dt.timezone.utc)


@dataclass
class _Job:
    request_ids: list[str]
    reasons: list[str]
    done: threading.Event
    result: PlanRecord | None = None
    accepted: bool = False
    """Whether the service serves the plan this job made."""


@dataclass
class RaceInputs:
    """What the service plans with (loaded from the settings' files, or given)."""

    event: EventConfig
    vehicle: VehicleConfig
    route: Route
    forecast_body: Any = None
    """A forecast to start with (raw Solcast/Open-Meteo content), or None: clear sky."""

    @classmethod
    def from_settings(cls, settings: ServiceSettings) -> "RaceInputs":
        event = load_event(settings.event)
        route = load_route(settings.route)
        if settings.speed_limits:
            from strategist.iotools.speed_limits import apply_speed_limits, read_speed_limits

            route = apply_speed_limits(route, read_speed_limits(settings.speed_limits))
        if settings.stops:
            from strategist.iotools.places import read_places
            from strategist.model.matching import event_with_places

            # A stops file's last place may be the timed finish (as for `strategist plan`).
            event = event_with_places(event, route, read_places(settings.stops), str(settings.stops))
        elif not is_default_config("route", settings.route):
            from strategist.model.matching import event_on_route

            # The event's km belong to the embedded route; on a team's survey its stops go
            # where the route passes their coordinates.
            event = event_on_route(event, route, str(settings.event or "event"))
        body = None
        if settings.forecast:
            from strategist.model.forecast import forecast_body

            body = forecast_body(settings.forecast)
        return cls(event, load_vehicle(settings.vehicle), route, body)


@dataclass
class IngestOutcome:
    accepted: int
    duplicates: int
    telemetry_count: int
    jobs: list = field(default_factory=list)
    """Re-plans this batch set off (control-stop arrival, schedule)."""

    def to_json(self) -> dict[str, int]:
        return {"accepted": self.accepted, "duplicates": self.duplicates, "telemetry_count": self.telemetry_count,
                "replans_triggered": len(self.jobs)}


class ServiceRuntime:
    """The MPC service without HTTP.

    Parameters
    ----------
    settings : ServiceSettings
    clock : callable
        Current time (UTC); the closed-loop simulator passes the simulated time.
    inputs : RaceInputs, optional
        Default: loaded from the files the settings name.
    log_file : str, optional
        Write the flight log to this one file name in ``settings.log_dir`` (no rotation).
    """

    def __init__(self, settings: ServiceSettings, *, clock: Callable[[], dt.datetime] = utcnow,
                 inputs: RaceInputs | None = None, log_file: str | None = None, require_tokens: bool = True):
        if require_tokens:
            settings.configured_tokens()
        self.settings = settings
        self.clock = clock
        self.metrics = Metrics()
        inputs = inputs or RaceInputs.from_settings(settings)
        self.event = inputs.event
        self.route_approximate = is_default_config("route", inputs.route.source)
        self.strategist = Strategist(inputs.event, inputs.vehicle, inputs.route, ClearSkyWeather(),
                                     PlannerSettings(step_km=settings.step_km, **settings.planner_overrides()),
                                     check=settings.check_plans)
        self.loop = MPCLoop(self.strategist, inputs.event.replan)
        self._lock = threading.Lock()
        self._served: tuple[PlanRecord, Plan] | None = None
        self.plan_listeners: list[Callable[[PlanRecord], None]] = []
        """Called with each plan record served (service.mqtt publishes it)."""
        self.last_replan: PlanRecord | None = None
        """The newest re-plan's record, served or not."""
        self.forecast_id: str | None = None
        """The forecast the strategist plans with now."""
        self.last_failure: str | None = None
        self.log_report = LogReport()
        # A log the previous run left torn (kill -9) is finished before anything reads it.
        self.recovered = finalise_torn_logs(settings.log_dir)
        # The re-plan worker: one solve at a time, newer requests coalesce; a forecast
        # uploaded meanwhile waits in _next_forecast for the next solve.
        self._cond = threading.Condition()
        self._pending: _Job | None = None
        self._running: _Job | None = None
        self._next_forecast: tuple[Any, str] | None = None
        """(weather, forecast id) waiting for the next solve."""
        self._stop = False
        self.closing = False
        self._restore()
        self.recorder = FlightRecorder(settings.log_dir, max_bytes=settings.rotate_bytes, file_name=log_file)
        p = self.strategist.problem
        self.recorder.append("/session", session_info(self.clock(), p.event, p.vehicle, p.route, p.settings,
                                                      telemetry_count=self.estimator.count), self.clock())
        if inputs.forecast_body is not None and self.forecast_id is None:
            # A forecast given at start counts as uploaded then (so replay sees it).
            self._record_forecast(inputs.forecast_body)
        self._apply_next_forecast()  # no solve runs yet: the start-up forecast applies now
        self._thread = threading.Thread(target=self._work, name="replan-worker", daemon=True)

    @property
    def estimator(self):
        """The loop's estimator (the race state the service reports and plans from)."""
        return self.loop.estimator

    @property
    def plan(self) -> PlanRecord | None:
        """The plan served (its record); one read gives one plan, the worker may replace it."""
        served = self._served
        return None if served is None else served[0]

    def _serve(self, rec: PlanRecord, plan: Plan) -> None:
        self._served = (rec, plan)
        self.loop.plan = plan
        for listener in self.plan_listeners:
            try:
                listener(rec)
            except Exception:  # noqa: BLE001 - a display's trouble must not stop serving the plan
                log.exception("plan listener failed")

    # ------------------------------------------------------------------ lifecycle
    def route_notice(self) -> RouteNotice:
        route = self.strategist.problem.route
        return RouteNotice(name=route.name, approximate=self.route_approximate,
                           note=APPROXIMATE_ROUTE_NOTE if self.route_approximate else None)

    def start(self):
        """Start the worker; returns the start-up re-plan job (or None if a plan was restored)."""
        if self.route_approximate:
            log.warning("%s", APPROXIMATE_ROUTE_NOTE[0].upper() + APPROXIMATE_ROUTE_NOTE[1:])
        self._thread.start()
        if self.settings.replan_on_start and self.plan is None:
            return self.request_replan("startup")[1]
        return None

    def close(self) -> None:
        """Stop promptly: a running solve is abandoned (IPOPT cannot be interrupted from
        outside; the worker is a daemon thread, and its late plan is refused by the closed
        recorder), requests waiting for a plan are released, the log is finished."""
        self.closing = True
        with self._cond:
            self._stop = True
            abandoned = [j for j in (self._pending, self._running) if j is not None]
            self._pending = None
            self._cond.notify_all()
        if self._thread.is_alive():
            self._thread.join(timeout=CLOSE_WAIT_S)
            if self._thread.is_alive():
                log.warning("stopping: a re-plan was still solving; abandoned")
        for job in abandoned:
            job.done.set()
        self.recorder.close()

    def _restore(self) -> None:
        """Rebuild the state from the flight log: telemetry through the estimator, the
        newest forecast, and the plan the service was serving (not merely the newest: a
        re-plan the live service refused stays refused after a restart)."""
        n = 0
        served = forecast = None
        for m in read_log(self.settings.log_dir, report=self.log_report):
            n += 1
            if m.topic == "/telemetry":
                self.estimator.ingest(m.message)
            elif m.topic == "/forecast":
                forecast = m.message
            elif m.topic == "/plan":
                rec = m.message
                self.last_replan = rec
                if _was_served(rec):
                    served = rec
                    self.last_failure = None if rec.status in CLEAN_STATUSES else f"{rec.status}: {rec.message}"
                else:
                    self.last_failure = f"{rec.status}: {rec.message}"
        if forecast is not None:  # only the newest counts: parse that one alone
            try:
                weather = self._read_forecast(forecast.body)
            except (StrategistError, BadRecord) as exc:  # a log from before a check existed
                log.warning("forecast %s in the log not used: %s", forecast.forecast_id, exc)
            else:
                with self._cond:
                    self._next_forecast = (weather, forecast.forecast_id)
                self._apply_next_forecast()
        if served is not None:
            self._serve(served, Plan.from_dict(served.plan))
        if n:
            log.info("restored %d messages from %s (%s)", n, self.settings.log_dir, self.log_report.counts)

    # ------------------------------------------------------------------ telemetry
    def ingest(self, records: list) -> IngestOutcome:
        """Validate a batch (all or nothing), then record it durably and update the state."""
        now = self.clock()
        limit = now + dt.timedelta(seconds=self.settings.max_future_s)
        errors = []
        for i, rec in enumerate(records):
            if rec.time > limit:
                errors.append(([i, "time"], f"{rec.time.isoformat()} is in the future (server time {now.isoformat()})"))
                continue
            bad = self.estimator.check(rec)
            if bad:
                msg = bad[1]
                if self.route_approximate and bad[0] in ("lat", "distance_km"):
                    msg += f" (note: {APPROXIMATE_ROUTE_NOTE})"
                errors.append(([i, bad[0]], msg))
        if errors:
            raise BadRecord(errors)
        with self._lock:
            seen = self.loop.observe(records, now)
            items = [("/telemetry", r, now) for r in seen.fresh]
            items += [("/gps", LocationFix.from_record(r), now) for r in seen.fresh if r.lat is not None]
            self.recorder.append_many(items)
        self.metrics.telemetry_accepted.inc(len(seen.fresh))
        self.metrics.telemetry_duplicates.inc(seen.duplicates)
        jobs = [self.request_replan(reason)[1] for reason in seen.reasons]
        return IngestOutcome(len(seen.fresh), seen.duplicates, self.estimator.count, jobs)

    def state(self) -> StateRecord:
        with self._lock:
            return StateRecord(**self.estimator.snapshot())

    # ------------------------------------------------------------------ forecasts
    def _read_forecast(self, body: Any):
        """The weather of a forecast body; StrategistError (or BadRecord) if it is bad."""
        from strategist.model.forecast import read_forecast

        if not isinstance(body, (dict, list)):
            # read_forecast would take a string for a file name: never from the network.
            raise BadRecord([(["body"], "body: a forecast is a JSON object (Solcast, one Open-Meteo location) "
                                        "or a list (Open-Meteo locations, Solcast periods)")])
        try:
            weather = read_forecast(body, scenario=self.settings.forecast_scenario)
        except StrategistError:
            raise
        except (ValueError, TypeError, KeyError, IndexError, OverflowError, AttributeError) as exc:
            # A reader that should have named the field but did not (as Open-Meteo times in
            # year 1 once did, overflowing pandas): still the sender's bad input, never a 500.
            log.warning("forecast reader failed on its input: %s: %s", type(exc).__name__, exc)
            raise BadRecord([(["body"], f"body: not a forecast this service can read ({type(exc).__name__}: "
                                        f"{str(exc)[:200]})")]) from None
        self._check_forecast_sites(weather)
        return weather

    def _check_forecast_sites(self, weather) -> None:
        """Refuse a forecast none of whose sites is near the route (e.g. Sydney's): it
        would replace a good forecast with the sun of somewhere else."""
        sites = list(getattr(getattr(weather, "data", None), "sites", None) or [])
        if not sites:
            return
        index = self.estimator.tracker.index
        offsets = [(index.nearest(s.latitude, s.longitude).offset_m / 1000.0, s) for s in sites]
        nearest_km, site = min(offsets, key=lambda o: o[0])
        if nearest_km > FORECAST_MAX_OFF_ROUTE_KM:
            raise BadRecord([(["body", "latitude"], (
                f"latitude/longitude: none of the forecast's {len(sites)} site(s) is within "
                f"{FORECAST_MAX_OFF_ROUTE_KM:.0f} km of the route (nearest ({site.latitude:.4f}, {site.longitude:.4f}), "
                f"{nearest_km:,.0f} km away): a forecast for another place? The forecast in use is kept"))])

    def _apply_next_forecast(self) -> None:
        """Give the strategist the forecast waiting for it (call only while no solve runs:
        set_weather waits for a running solve)."""
        with self._cond:
            nxt, self._next_forecast = self._next_forecast, None
        if nxt is not None:
            weather, fid = nxt
            self.strategist.set_weather(weather)
            self.forecast_id = fid

    def _record_forecast(self, body: Any) -> tuple[ForecastMessage, bool]:
        """Parse, check and record a forecast, and queue it for the next solve (raises
        StrategistError or BadRecord on a bad one). Never waits for a running solve.
        Returns the message and whether a solve was running (the forecast applies after it)."""
        weather = self._read_forecast(body)
        fid = uuid.uuid4().hex[:12]
        data = getattr(weather, "data", None)
        msg = ForecastMessage(forecast_id=fid, received_at=self.clock(), format=getattr(data, "provider", "forecast"),
                              body=body, sites=len(getattr(data, "sites", []) or []))
        with self._lock:
            self.recorder.append("/forecast", msg, self.clock())
        with self._cond:
            self._next_forecast = (weather, fid)  # parsed once: the worker only hands it over
            busy = self._running is not None
            self._cond.notify_all()
        return msg, busy

    def upload_forecast(self, body: Any) -> dict[str, Any]:
        try:
            msg, busy = self._record_forecast(body)
        except StrategistError as exc:
            raise BadRecord([(["body"] + ([exc.field] if getattr(exc, "field", None) else []), str(exc))]) from None
        if self.event.replan.on_forecast:
            self.request_replan("forecast")
        return {"forecast_id": msg.forecast_id, "format": msg.format, "sites": msg.sites,
                "applies": "after the running re-plan" if busy else "now"}

    # ------------------------------------------------------------------ re-plans
    def request_replan(self, reason: str = "api") -> tuple[str, _Job]:
        """Queue a re-plan; a request arriving while another waits joins it."""
        rid = uuid.uuid4().hex[:12]
        req = ReplanRequest(request_id=rid, requested_at=self.clock(), reason=reason)
        with self._lock:
            self.recorder.append("/replan", req, self.clock())
        with self._cond:
            if self._pending is None:
                self._pending = _Job([], [], threading.Event())
            self._pending.request_ids.append(rid)
            self._pending.reasons.append(reason)
            job = self._pending
            self.metrics.replan_pending.set(len(job.request_ids))
            self._cond.notify_all()
        return rid, job

    def _work(self) -> None:
        _lower_priority()
        while True:
            with self._cond:
                while self._pending is None and self._next_forecast is None and not self._stop:
                    self._cond.wait()
                if self._stop:
                    return
            # Between solves: the strategist's lock is free, the forecast applies at once.
            self._apply_next_forecast()
            with self._cond:
                if self._stop:
                    return
                job, self._pending = self._pending, None
                if job is None:
                    continue
                self._running = job
                self.metrics.replan_pending.set(0)
                self.metrics.replan_running.set(1)
            try:
                job.result = self._replan(job)
            except RecorderClosed:  # stopped while solving: the plan is abandoned
                return
            except Exception as exc:  # noqa: BLE001 - a failed solve must not kill the worker
                log.exception("re-plan failed")
                self.last_failure = f"{type(exc).__name__}: {exc}"
            finally:
                with self._cond:
                    self._running = None
                self.metrics.replan_running.set(0)
                job.done.set()

    def _replan(self, job: _Job) -> PlanRecord:
        with self._lock:
            state = self.estimator.race_state()
            started = StateRecord(**self.estimator.snapshot())
        out = self.loop.replan(state, max_wall_time_s=self.settings.solve_time_limit_s)
        res = out.result
        if res is None:  # e.g. the car has finished, or cannot reach a stop in time
            rec = PlanRecord(plan_id=uuid.uuid4().hex[:12], created_at=self.clock(), request_id=job.request_ids[-1],
                             status="error", message=out.failure, started_from=started, forecast_id=self.forecast_id,
                             served=False)
            with self._lock:
                self.recorder.append("/plan", rec, self.clock())
            self.last_replan, self.last_failure = rec, out.failure
            return rec
        plan = res.plan
        # Which plan to serve is the loop's rule (MPCLoop.replan): a plan that failed its
        # checks, or an infeasible one, never replaces a good one. The record says whether
        # it was served, so a restart serves the same plan (_restore).
        rec = PlanRecord(plan_id=uuid.uuid4().hex[:12], created_at=self.clock(), request_id=job.request_ids[-1],
                         status=plan.status, message=plan.message, warm_start=res.warm,
                         solve_time_s=plan.solver.get("solve_time_s"), iterations=plan.solver.get("iterations"),
                         started_from=started, forecast_id=self.forecast_id, plan=plan.to_dict(),
                         served=out.accepted)
        with self._lock:
            self.recorder.append("/plan", rec, self.clock())
        self.metrics.replans.labels(status=plan.status, warm=str(res.warm).lower()).inc()
        if plan.solver.get("solve_time_s") is not None:
            self.metrics.solve_seconds.observe(plan.solver["solve_time_s"])
        if out.accepted:
            self._serve(rec, plan)
            self.metrics.plan_driving_s.set(plan.driving_time_h * 3600.0)
        job.accepted = out.accepted
        self.last_replan, self.last_failure = rec, out.failure
        return rec

    # ------------------------------------------------------------------ plan out
    def _plan_warnings(self, rec: PlanRecord) -> tuple[bool, list[str], LastReplan | None]:
        """(stale, warnings, last re-plan) of the served plan ``rec`` (docs/SERVICE.md)."""
        warnings: list[str] = []
        stale = False
        if rec.status not in CLEAN_STATUSES:
            warnings.append(f"the served plan is {rec.status}: {rec.message}")
        last = self.last_replan
        # Newer than the served plan and not it: refused (an older one is the moment
        # between serving a plan and noting it as the newest re-plan).
        refused = last is not None and last.plan_id != rec.plan_id and last.created_at >= rec.created_at
        if refused:
            stale = True
            kept = "the last good plan" if rec.status in CLEAN_STATUSES else "the plan kept"
            warnings.append(f"the newest re-plan ({last.plan_id}, {last.created_at.isoformat()}) was not served: "
                            f"{last.status}: {last.message}; this is {kept}")
        age_h = (self.clock() - rec.created_at).total_seconds() / 3600.0
        if age_h > STALE_AFTER_H:
            stale = True
            warnings.append(f"the plan is {age_h:.1f} h old")
        summary = None if last is None else LastReplan(plan_id=last.plan_id, created_at=last.created_at,
                                                       status=last.status, message=last.message or "",
                                                       served=not refused)
        return stale, warnings, summary

    def served_plan(self) -> ServedPlan | None:
        """GET /v1/plan: the served plan with its warnings (None: no plan yet)."""
        served = self._served  # one read: the worker may replace it
        if served is None:
            return None
        rec = served[0]
        stale, warnings, last = self._plan_warnings(rec)
        return ServedPlan(**dict(rec), stale=stale, warnings=warnings, last_replan=last)

    # ------------------------------------------------------------------ advice
    def advice(self) -> dict[str, Any]:
        """What the car should do now, from the current plan and state."""
        served = self._served  # one plan throughout: the worker may replace it meanwhile
        if served is None:
            raise LookupError("no plan yet")
        rec, plan = served
        st = self.state()
        today = (st.time or self.clock()).astimezone(self.strategist.problem.calendar.opens[0].tzinfo).date().isoformat()
        out: dict[str, Any] = {"plan_id": rec.plan_id, "time": st.time, "parked": st.parked,
                               "parked_reason": st.parked_reason}
        out.update(plan.advice(st.distance_km, today))
        out["plan_age_s"] = (self.clock() - rec.created_at).total_seconds()
        out["stale"], out["warnings"], last = self._plan_warnings(rec)
        out["last_replan"] = None if last is None else last.model_dump(mode="json")
        return out


def _was_served(rec: PlanRecord) -> bool:
    """Whether the live service served this /plan record. Records carry it since the
    ``served`` field; older ones were served when clean (a plan that failed its checks
    was never served over a good one)."""
    if rec.served is not None:
        return rec.served
    return rec.plan is not None and bool(rec.plan.get("totals")) and rec.status in CLEAN_STATUSES

