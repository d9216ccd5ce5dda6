"""The service's engine room: inputs, recorder, estimator, MPC and the re-plan worker.

Everything the HTTP layer does goes through :class:`ServiceRuntime`. Ingestion holds a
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

import numpy as np

from strategist.config import EventConfig, PlannerSettings, VehicleConfig, is_default_config, load_event, load_vehicle
from strategist.controller.mpc import Strategist
from strategist.errors import StrategistError
from strategist.estimator.state import RaceEstimator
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
                                     PlannerSettings(step_km=settings.step_km, **settings.nowcast_settings()),
                                     check=settings.check_plans)
        self.estimator = RaceEstimator(self.strategist.problem, replan_times=inputs.event.replan.daily_times)
        self._lock = threading.Lock()
        self.plan: PlanRecord | None = None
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
        for m in read_log(self.settings.log_dir, report=self.log_report):
            n += 1
            if m.topic == "/telemetry":
                self.estimator.ingest(m.message)
            elif m.topic == "/forecast":
                self._apply_forecast(m.message.body, m.message.forecast_id)
            elif m.topic == "/plan" and m.message.plan is not None and m.message.plan.get("totals"):
                self.plan = m.message
            elif m.topic == "/plan":
                self.last_failure = f"{m.message.status}: {m.message.message}"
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
        triggers = []
        with self._lock:
            fresh = []
            for rec in records:
                res = self.estimator.ingest(rec)
                if res.duplicate:
                    continue
                fresh.append(rec)
                triggers.extend(res.events)
            items = [("/telemetry", r, now) for r in fresh]
            items += [("/gps", LocationFix.from_record(r), now) for r in fresh if r.lat is not None]
            self.recorder.append_many(items)
        self.metrics.telemetry_accepted.inc(len(fresh))
        self.metrics.telemetry_duplicates.inc(len(records) - len(fresh))
        deviation = self._soc_deviation()
        if deviation is not None:
            triggers.append(("deviation", f"{deviation:+.3f}"))
        jobs = []
        for kind, detail in triggers:
            if kind == "control-stop" and self.event.replan.on_control_stop_arrival:
                jobs.append(self.request_replan(f"control-stop:{detail}")[1])
            elif kind == "schedule":
                jobs.append(self.request_replan(f"schedule:{detail}")[1])
            elif kind == "deviation":
                self._last_deviation_replan = self.clock()
                jobs.append(self.request_replan(f"soc-deviation:{detail}")[1])
        return IngestOutcome(len(fresh), len(records) - len(fresh), self.estimator.count, jobs)

    def _soc_deviation(self) -> float | None:
        """Measured minus planned SoC at the car's place, if it is beyond the schedule's
        threshold and no deviation re-plan came lately (driving only)."""
        sched = self.event.replan
        rec = self.plan  # read once: the worker may replace it meanwhile
        if sched.soc_deviation is None or rec is None or rec.plan is None or self._running is not None:
            return None
        est = self.estimator
        if est.distance_m is None or est.soc is None or est.parked or est.parked_for_night:
            return None
        last = getattr(self, "_last_deviation_replan", None)
        if last is not None and (self.clock() - last).total_seconds() < 60.0 * sched.min_interval_min:
            return None
        nodes = rec.plan["nodes"]
        km = est.distance_m / 1000.0
        if not nodes["distance_km"] or not nodes["distance_km"][0] <= km <= nodes["distance_km"][-1]:
            return None
        dev = est.soc - float(np.interp(km, nodes["distance_km"], nodes["soc"]))
        return dev if abs(dev) > sched.soc_deviation else None

    def state(self) -> StateRecord:
        with self._lock:
            return StateRecord(**self.estimator.snapshot())

    # ------------------------------------------------------------------ forecasts
    def _apply_forecast(self, body: Any, forecast_id: str):
        from strategist.model.forecast import read_forecast

        weather = read_forecast(body)
        self.strategist.set_weather(weather)
        self.forecast_id = forecast_id
        return weather

    def _record_forecast(self, body: Any) -> ForecastMessage:
        """Parse, record and use a forecast (raises StrategistError on a bad one)."""
        from strategist.model.forecast import read_forecast

        weather = read_forecast(body)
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
        try:
            res = self.strategist.replan(state, max_wall_time_s=self.settings.solve_time_limit_s)
            if res is None:
                raise ValueError(f"no feasible plan: {self.strategist.last_infeasibility}")
        except ValueError as exc:  # e.g. the car has finished, or cannot reach a stop in time
            self.last_failure = str(exc)
            rec = PlanRecord(plan_id=uuid.uuid4().hex[:12], created_at=self.clock(), request_id=job.request_ids[-1],
                             status="error", message=str(exc), started_from=started, forecast_id=self.forecast_id)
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
        # A plan that failed its forward check is a failed solve: the last good plan stays.
        # With none yet it is served (better than no plan at all), its status and
        # last_failure saying so.
        first_checked = plan.status == "check_failed" and self.plan is None
        if plan.status in ("optimal", "baseline") or res.solution.status == "slack" or first_checked:
            # A plan that must break the SoC bounds (the car is already below its minimum,
            # the sun failed) is still the least bad one to follow; its status says so.
            self.plan = rec
            self.last_failure = None if plan.status in ("optimal", "baseline") else f"{plan.status}: {plan.message}"
            self.metrics.plan_driving_h.set(plan.totals["driving_time_h"])
        else:
            self.last_failure = f"{plan.status}: {plan.message}"
        return rec

    # ------------------------------------------------------------------ advice
    def advice(self) -> dict[str, Any]:
        """What the car should do now, from the current plan and state."""
        from strategist.controller.plan import Plan

        rec = self.plan  # one plan throughout: the worker may replace it meanwhile
        if rec is None or rec.plan is None:
            raise LookupError("no plan yet")
        plan = Plan.from_dict(rec.plan)
        st = self.state()
        km = st.distance_km if st.distance_km is not None else plan.start["km"]
        out: dict[str, Any] = {"plan_id": rec.plan_id, "time": st.time, "distance_km": km,
                               "target_speed_kmh": plan.speed_at_km(km), "parked": st.parked,
                               "parked_reason": st.parked_reason}
        seg = plan.segments
        i = max(0, min(len(seg["start_km"]) - 1, sum(1 for s in seg["start_km"] if s <= km) - 1))
        out["speed_limit_kmh"] = seg["speed_limit_kmh"][i]
        nxt = next((s for s in plan.control_stops if s.km >= km - 0.5), None)
        out["next_stop"] = None if nxt is None else {"name": nxt.name, "km": nxt.km, "eta": nxt.arrival,
                                                      "soc_arrival": nxt.soc_arrival}
        today = (st.time or self.clock()).astimezone(self.strategist.problem.calendar.opens[0].tzinfo).date().isoformat()
        camp = next((c for c in plan.camps if c.date == today), None)
        out["camp_today"] = None if camp is None else {"km": camp.km, "lat": camp.lat, "lon": camp.lon,
                                                        "soc": camp.soc, "soc_morning": camp.soc_morning}
        out["plan_age_s"] = (self.clock() - rec.created_at).total_seconds()
        return out

