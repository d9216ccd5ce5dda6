"""The service's engine room: the library's MPC loop with a flight recorder, a lock and a
re-plan worker thread.

Everything the HTTP layer does goes through :class:`ServiceRuntime`; when to re-plan and
which plan to follow is the library's :class:`~strategist.controller.loop.MPCLoop`. Ingestion holds a
short lock (validate, update the estimator, append to the flight log, fsync); the solver
runs on its own thread and never holds that lock, so telemetry keeps flowing while a
re-plan runs. On start the runtime replays its log directory, so a restart loses nothing
that was acknowledged and comes back with the same state.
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
from strategist.controller.plan import Plan
from strategist.errors import StrategistError
from strategist.model.route import Route, load_route
from strategist.model.weather import ClearSkyWeather
from telemetry import FlightRecorder, ForecastMessage, LocationFix, PlanRecord, ReplanRequest, StateRecord, read_log
from telemetry.reader import LogReport
from telemetry.session import session_info

from .metrics import Metrics
from .settings import ServiceSettings

__all__ = ["ServiceRuntime", "BadRecord"]

log = logging.getLogger("strategist.service")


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
        self.strategist = Strategist(inputs.event, inputs.vehicle, inputs.route, ClearSkyWeather(),
                                     PlannerSettings(step_km=settings.step_km, **settings.planner_overrides()),
                                     check=settings.check_plans)
        self.loop = MPCLoop(self.strategist, inputs.event.replan)
        self._lock = threading.Lock()
        self._served: tuple[PlanRecord, Plan] | None = None
        self.forecast_id: str | None = None
        self.last_failure: str | None = None
        self.log_report = LogReport()
        self._restore()
        self.recorder = FlightRecorder(settings.log_dir, max_bytes=settings.rotate_bytes, file_name=log_file)
        p = self.strategist.problem
        self.recorder.append("/session", session_info(self.clock(), p.event, p.vehicle, p.route, p.settings,
                                                      telemetry_count=self.estimator.count), self.clock())
        if inputs.forecast_body is not None and self.forecast_id is None:
            # A forecast given at start counts as uploaded then (so replay sees it).
            self._record_forecast(inputs.forecast_body)
        # The re-plan worker: one solve at a time, newer requests coalesce.
        self._cond = threading.Condition()
        self._pending: _Job | None = None
        self._running: _Job | None = None
        self._stop = False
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

    # ------------------------------------------------------------------ lifecycle
    def start(self):
        """Start the worker; returns the start-up re-plan job (or None if a plan was restored)."""
        self._thread.start()
        if self.settings.replan_on_start and self.plan is None:
            return self.request_replan("startup")[1]
        return None

    def close(self) -> None:
        with self._cond:
            self._stop = True
            self._cond.notify_all()
        if self._thread.is_alive():
            self._thread.join(timeout=self.settings.solve_time_limit_s + 30)
        self.recorder.close()

    def _restore(self) -> None:
        """Rebuild the state from the flight log: telemetry through the estimator, the
        newest forecast, the newest good plan."""
        n = 0
        served = None
        for m in read_log(self.settings.log_dir, report=self.log_report):
            n += 1
            if m.topic == "/telemetry":
                self.estimator.ingest(m.message)
            elif m.topic == "/forecast":
                self._apply_forecast(m.message.body, m.message.forecast_id)
            elif m.topic == "/plan" and m.message.plan is not None and m.message.plan.get("totals"):
                served = m.message
            elif m.topic == "/plan":
                self.last_failure = f"{m.message.status}: {m.message.message}"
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
                errors.append(([i, bad[0]], bad[1]))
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
    def _apply_forecast(self, body: Any, forecast_id: str):
        from strategist.model.forecast import read_forecast

        weather = read_forecast(body, scenario=self.settings.forecast_scenario)
        self.strategist.set_weather(weather)
        self.forecast_id = forecast_id
        return weather

    def _record_forecast(self, body: Any) -> ForecastMessage:
        """Parse, record and use a forecast (raises StrategistError on a bad one)."""
        from strategist.model.forecast import read_forecast

        weather = read_forecast(body, scenario=self.settings.forecast_scenario)
        fid = uuid.uuid4().hex[:12]
        data = getattr(weather, "data", None)
        msg = ForecastMessage(forecast_id=fid, received_at=self.clock(), format=getattr(data, "provider", "forecast"),
                              body=body, sites=len(getattr(data, "sites", []) or []))
        with self._lock:
            self.recorder.append("/forecast", msg, self.clock())
        self.strategist.set_weather(weather)
        self.forecast_id = fid
        return msg

    def upload_forecast(self, body: Any) -> dict[str, Any]:
        try:
            msg = self._record_forecast(body)
        except StrategistError as exc:
            raise BadRecord([(["body"] + ([exc.field] if getattr(exc, "field", None) else []), str(exc))]) from None
        if self.event.replan.on_forecast:
            self.request_replan("forecast")
        return {"forecast_id": msg.forecast_id, "format": msg.format, "sites": msg.sites}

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
                while self._pending is None and not self._stop:
                    self._cond.wait()
                if self._stop:
                    return
                job, self._pending = self._pending, None
                self._running = job
                self.metrics.replan_pending.set(0)
            try:
                job.result = self._replan(job)
            except Exception as exc:  # noqa: BLE001 - a failed solve must not kill the worker
                log.exception("re-plan failed")
                self.last_failure = f"{type(exc).__name__}: {exc}"
            finally:
                with self._cond:
                    self._running = None
                job.done.set()

    def _replan(self, job: _Job) -> PlanRecord:
        with self._lock:
            state = self.estimator.race_state()
            started = StateRecord(**self.estimator.snapshot())
        out = self.loop.replan(state, max_wall_time_s=self.settings.solve_time_limit_s)
        res = out.result
        if res is None:  # e.g. the car has finished, or cannot reach a stop in time
            self.last_failure = out.failure
            rec = PlanRecord(plan_id=uuid.uuid4().hex[:12], created_at=self.clock(), request_id=job.request_ids[-1],
                             status="error", message=out.failure, started_from=started, forecast_id=self.forecast_id)
            with self._lock:
                self.recorder.append("/plan", rec, self.clock())
            return rec
        plan = res.plan
        rec = PlanRecord(plan_id=uuid.uuid4().hex[:12], created_at=self.clock(), request_id=job.request_ids[-1],
                         status=plan.status, message=plan.message, warm_start=res.warm,
                         solve_time_s=plan.solver.get("solve_time_s"), iterations=plan.solver.get("iterations"),
                         started_from=started, forecast_id=self.forecast_id, plan=plan.to_dict())
        with self._lock:
            self.recorder.append("/plan", rec, self.clock())
        self.metrics.replans.labels(status=plan.status, warm=str(res.warm).lower()).inc()
        if plan.solver.get("solve_time_s") is not None:
            self.metrics.solve_seconds.observe(plan.solver["solve_time_s"])
        # Which plan to serve is the loop's rule (MPCLoop.replan): a plan that failed its
        # checks never replaces a good one.
        if out.accepted:
            self._serve(rec, plan)
            self.metrics.plan_driving_h.set(plan.driving_time_h)
        self.last_failure = out.failure
        return rec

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
        return out

