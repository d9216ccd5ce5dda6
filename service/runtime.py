"""The service's engine room: the library's MPC loop with a flight recorder, a lock and a
re-plan worker.

Everything the HTTP layer does goes through :class:`ServiceRuntime`; when to re-plan and
which plan to follow is the library's :class:`~strategist.controller.loop.MPCLoop`. Ingestion holds a
short lock (validate, update the estimator, append to the flight log, fsync) and answers
per record (a bad record never costs the good ones). The solver runs in a worker
process (:mod:`service.solver`; a thread in the library's closed loop), driven by a
worker thread that never holds that lock, and forecasts are read in another
(:mod:`service.forecast_reader`): neither stalls request handling. A forecast never
waits for a solve: it is recorded at once and applied between solves. On start the runtime finishes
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
from collections import OrderedDict
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass, field
from typing import Any, Callable, cast

from strategist.config import EventConfig, PlannerSettings, VehicleConfig
from strategist.controller.loop import MPCLoop, failure_kind
from strategist.controller.mpc import Strategist
from strategist.errors import SolverError, StrategistError
from strategist.estimator.state import APPROXIMATE_ROUTE_ACCURACY_M
from strategist.model.problem import load_race
from strategist.model.route import Route
from strategist.model.weather import ClearSkyWeather
from strategist.plan import CLEAN_STATUSES, Plan
from telemetry import FlightRecorder, LocationFix, PlanRecord, ReplanRequest, StateRecord, read_log
from telemetry.reader import LogReport
from telemetry.recorder import RecorderClosed
from telemetry.recovery import finalise_torn_logs
from telemetry.schemas import EstimateRecord
from telemetry.session import session_info

from .errors import BadRecord
from .forecast_reader import READ_DEADLINE_S, CheckedForecast, ForecastReader, body_bytes
from .metrics import Metrics
from .responses import LastReplan, RecordResult, ReplanStatus, RouteNotice, ServedPlan
from .settings import ServiceSettings
from .solver import StrategistProcess, replan_deadline_s
from .worker import WorkerFailed, WorkerStopped

__all__ = ["ServiceRuntime", "BadRecord"]

log = logging.getLogger("strategist.service")

STALE_AFTER_H = 6.0
"""A served plan older than this is stale (the day's plan comes at 07:30). The dashboard
reads it from its stream's plan summary (``stale_after_s``) rather than keeping its own."""
FORECAST_MAX_OFF_ROUTE_KM = 100.0
"""A forecast none of whose sites is this close to the route is for somewhere else."""
CLOSE_WAIT_S = 2.0
"""How long stopping waits for the re-plan worker before abandoning its solve."""
PLACED_FLAG_M = 300.0
"""A fix farther than this off the default route is flagged as placed on it (a surveyed
route's tracker would reject it)."""
REMEMBERED_REPLANS = 256
"""Re-plan requests GET /v1/replans/{request_id} can still answer for."""

APPROXIMATE_ROUTE_NOTE = (
    "the service runs on the embedded default route, built from town coordinates and great circles: "
    "often several km off the real road between towns. Fixes up to 15 km off it are placed on the route "
    "and flagged, farther ones refused. Race on a surveyed route: set route = \"FILE\" (GPX or CSV/TSV "
    "of lat, lon, alt_m) in the [service] table of the --config file, or STRATEGIST_ROUTE=FILE")


def _lower_priority(niceness: int = 5) -> None:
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
    running: bool = False
    failure: str | None = None
    """Why it made no plan (a failed or abandoned re-plan)."""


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
        """The files the settings name, as ``strategist plan`` takes them (load_race)."""
        event, vehicle, route = load_race(settings.event, settings.vehicle, settings.route, stops=settings.stops,
                                          speed_limits=settings.speed_limits)
        body = None
        if settings.forecast:
            from strategist.model.forecast import forecast_body

            body = forecast_body(settings.forecast)
        return cls(event, vehicle, route, body)


@dataclass
class IngestOutcome:
    results: list[RecordResult]
    """One per record, in the order sent."""
    telemetry_count: int
    jobs: list = field(default_factory=list)
    """Re-plans this batch set off (control-stop arrival, schedule)."""

    def count(self, status: str) -> int:
        return sum(r.status == status for r in self.results)

    @property
    def accepted(self) -> int:
        return self.count("accepted")

    @property
    def duplicates(self) -> int:
        return self.count("duplicate")

    def to_json(self) -> dict[str, Any]:
        return {"accepted": self.accepted, "duplicates": self.duplicates, "refused": self.count("refused"),
                "telemetry_count": self.telemetry_count, "replans_triggered": len(self.jobs),
                "results": [r.model_dump(exclude_none=True) for r in self.results]}


class TelemetryClock:
    """A clock that follows the telemetry: the newest record's time (a simulated race
    through the runtime, where the server's own time has no meaning)."""

    def __init__(self, start: dt.datetime):
        self.now = start

    def __call__(self) -> dt.datetime:
        return self.now

    def follow(self, records: list) -> None:
        self.now = max(self.now, max(r.time for r in records))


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
        planner = PlannerSettings(step_km=settings.step_km, **settings.planner_overrides())
        args = (inputs.event, inputs.vehicle, inputs.route, ClearSkyWeather(), planner)
        # The service solves in a worker process (the API's GIL stays free); the library's
        # closed loop, where nothing waits on an API, on a thread.
        self.strategist: Strategist | StrategistProcess = (
            StrategistProcess(*args, check=settings.check_plans,
                              deadline_s=replan_deadline_s(settings.solve_time_limit_s))
            if settings.solver_process else Strategist(*args, check=settings.check_plans))
        # A StrategistProcess stands in for the Strategist it runs (the same calls, answered by
        # its process); the estimator the library's loop takes for this route.
        self.loop = MPCLoop(cast(Strategist, self.strategist), inputs.event.replan)
        self.route_approximate = self.loop.estimator.approximate_route  # the estimator's rule, not a second one
        self.reader = ForecastReader(settings.forecast_scenario, process=settings.solver_process)
        self._weather_steps = ThreadPoolExecutor(1, thread_name_prefix="forecast-weather")
        """Step 2 of reading a forecast (its weather), after the upload is answered."""
        self._jobs: OrderedDict[str, _Job] = OrderedDict()
        """Recent re-plan requests by id (GET /v1/replans/{request_id})."""
        self.refused = 0
        self.last_refusal: str | None = None
        self.placed = 0
        """Fixes placed on the approximate route though off it (flagged in their answer)."""
        self._lock = threading.Lock()
        self._served: tuple[PlanRecord, Plan] | None = None
        self.plan_listeners: list[Callable[[PlanRecord], None]] = []
        """Called with each plan record served (service.mqtt publishes it)."""
        self.last_replan: PlanRecord | None = None
        """The newest re-plan's record, served or not."""
        self.replans_made = 0
        """Re-plans solved since the start (served or refused)."""
        self.forecast_id: str | None = None
        """The forecast the strategist plans with now."""
        self.last_failure: str | None = None
        self.last_failure_kind: type[StrategistError] | None = None
        """The error ``last_failure`` stands for (the closed loop raises it when no plan is served)."""
        self.log_report = LogReport()
        # A log the previous run left torn (kill -9) is finished before anything reads it.
        self.recovered = finalise_torn_logs(settings.log_dir)
        # The re-plan worker: one solve at a time, newer requests coalesce; a forecast
        # uploaded meanwhile waits in _next_forecast for the next solve.
        self._cond = threading.Condition()
        self._pending: _Job | None = None
        self._running: _Job | None = None
        self._next_forecast: tuple[Future, str] | None = None
        """(its weather to come, forecast id) waiting for the next solve."""
        self._stop = False
        self.closing = False
        self._restore()
        self.recorder = FlightRecorder(settings.log_dir, max_bytes=settings.rotate_bytes, file_name=log_file)
        p = self.strategist.problem
        self.recorder.append("/session", session_info(self.clock(), p.event, p.vehicle, p.route, p.settings,
                                                      telemetry_count=self.estimator.count), self.clock())
        if inputs.forecast_body is not None and self.forecast_id is None:
            # A forecast given at start counts as uploaded then (so replay sees it).
            self._record_forecast(body_bytes(inputs.forecast_body))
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
        if isinstance(self.strategist, StrategistProcess):
            self.strategist.start()
        self.reader.start()
        self._thread.start()
        if self.settings.replan_on_start and self.plan is None:
            return self.request_replan("startup")[1]
        return None

    def close(self) -> None:
        """Stop promptly: a running solve is abandoned (IPOPT cannot be interrupted: its
        process is killed; on a thread, the worker is a daemon and its late plan is
        refused by the closed recorder), requests waiting for a plan are released, the
        log is finished."""
        self.closing = True
        with self._cond:
            self._stop = True
            abandoned = [j for j in (self._pending, self._running) if j is not None]
            self._pending = None
            self._cond.notify_all()
        if isinstance(self.strategist, StrategistProcess):
            self.strategist.close()
        self.reader.close()
        self._weather_steps.shutdown(wait=False, cancel_futures=True)
        if self._thread.is_alive():
            self._thread.join(timeout=CLOSE_WAIT_S)
            if self._thread.is_alive():
                log.warning("stopping: a re-plan was still solving; abandoned")
        for job in abandoned:
            job.failure = job.failure or "abandoned: the service stopped"
            job.done.set()
        self.recorder.close()

    def _restore(self) -> None:
        """Rebuild the state from the flight log: telemetry through the estimator, the
        newest forecast, and the plan the service was serving (not merely the newest: a
        re-plan the live service refused stays refused after a restart)."""
        n = 0
        served = forecast = None
        learner = self.estimator.learner
        for m in read_log(self.settings.log_dir, report=self.log_report):
            n += 1
            if m.topic == "/telemetry":
                self.estimator.ingest(m.message)
            elif m.topic == "/estimate" and learner is not None:
                # The learner goes on from its state at the last re-plan (learned on the
                # forecasts of their day), not from the records relearned on one forecast.
                try:
                    learner.load_state(m.message.filter_state)
                except (ValueError, KeyError, TypeError) as exc:
                    log.warning("estimate in the log not used: %s", exc)
            elif m.topic == "/forecast":
                forecast = m.message
            elif m.topic == "/plan":
                rec = m.message
                self.last_replan = rec
                if _was_served(rec):
                    served = rec
                    clean = rec.status in CLEAN_STATUSES
                    self.last_failure = None if clean else f"{rec.status}: {rec.message}"
                    self.last_failure_kind = None if clean else failure_kind(rec.status)
                else:
                    self.last_failure = f"{rec.status}: {rec.message}"
                    self.last_failure_kind = failure_kind(rec.status)
        if forecast is not None:  # only the newest counts: parse that one alone
            try:
                weather = self._weather_of(forecast.body)
            except (StrategistError, BadRecord) as exc:  # a log from before a check existed
                log.warning("forecast %s in the log not used: %s", forecast.forecast_id, exc)
            else:
                # The forecast the service was planning with: the learner's bias is already
                # of it (a restart is not a new forecast).
                self.strategist.set_weather(weather)
                self.forecast_id = forecast.forecast_id
                if learner is not None:
                    learner.weather = weather
        if served is not None:
            self._serve(served, Plan.from_dict(served.plan))
        if n:
            log.info("restored %d messages from %s (%s)", n, self.settings.log_dir, self.log_report.counts)

    # ------------------------------------------------------------------ telemetry
    def _refusal(self, rec) -> tuple[str, str] | None:
        """(field, reason) if a (schema-valid) record cannot be taken: in the future by the
        server's clock, off the route or past its end."""
        now = self.clock()
        if rec.time > now + dt.timedelta(seconds=self.settings.max_future_s):
            return "time", f"{rec.time.isoformat()} is in the future (server time {now.isoformat()})"
        bad = self.estimator.check(rec)
        if bad and self.route_approximate and bad[0] in ("lat", "distance_km"):
            return bad[0], f"{bad[1]} (note: {APPROXIMATE_ROUTE_NOTE})"
        return bad

    def _placement(self, rec) -> str | None:
        """The flag of a fix placed on the approximate route though off it (None: on it)."""
        if not self.route_approximate or rec.lat is None:
            return None
        index = self.estimator.tracker.index
        if index.vertex_distance_m(rec.lat, rec.lon) <= PLACED_FLAG_M:
            return None
        off = index.nearest(rec.lat, rec.lon).offset_m
        if off <= PLACED_FLAG_M:
            return None
        return (f"placed on the route: {off / 1000:.1f} km off the embedded default route, within its accuracy "
                f"({APPROXIMATE_ROUTE_ACCURACY_M / 1000:.0f} km)")

    def ingest(self, records: list) -> IngestOutcome:
        """Take a batch record by record: each accepted one is recorded durably and updates
        the state, each refused one says why (field, reason); a bad record never costs the
        good ones."""
        now = self.clock()
        results: list[RecordResult | None] = [None] * len(records)
        good = []
        for i, rec in enumerate(records):
            bad = self._refusal(rec)
            if bad is None:
                good.append((i, rec))
            else:
                results[i] = RecordResult(index=i, status="refused", field=bad[0], reason=bad[1])
        with self._lock:
            seen = self.loop.observe([r for _, r in good], now)
            items = [("/telemetry", r, now) for r in seen.fresh]
            items += [("/gps", LocationFix.from_record(r), now) for r in seen.fresh if r.lat is not None]
            self.recorder.append_many(items)
        fresh = {id(r) for r in seen.fresh}
        for i, rec in good:
            note = self._placement(rec)
            self.placed += note is not None
            results[i] = RecordResult(index=i, status="accepted" if id(rec) in fresh else "duplicate", note=note)
        answered = cast("list[RecordResult]", results)  # (every record is refused, accepted or a duplicate)
        refused = [r for r in answered if r.status == "refused"]
        if refused:
            self.refused += len(refused)
            self.last_refusal = f"{records[refused[-1].index].time.isoformat()}: {refused[-1].field}: " \
                                f"{refused[-1].reason}"
            self.metrics.telemetry_refused.inc(len(refused))
        self.metrics.telemetry_accepted.inc(len(seen.fresh))
        self.metrics.telemetry_duplicates.inc(seen.duplicates)
        jobs = [self.request_replan(str(reason))[1] for reason in seen.reasons]
        return IngestOutcome(answered, self.estimator.count, jobs)

    def state(self) -> StateRecord:
        with self._lock:
            return StateRecord(**self.estimator.snapshot(), refused_count=self.refused, last_refusal=self.last_refusal,
                               placed_count=self.placed)

    # ------------------------------------------------------------------ forecasts
    def _weather_of(self, body: Any):
        """The weather of a forecast body, read here (a restart's newest forecast);
        StrategistError or BadRecord if it is bad."""
        from .forecast_reader import check_upload, forecast_weather

        checked = check_upload(body_bytes(body), "restored", self.clock(), self.settings.forecast_scenario)
        self._check_forecast_sites(checked.sites)
        return forecast_weather(checked.data, self.settings.forecast_scenario)

    def _check_forecast_sites(self, sites: list[tuple[float, float]]) -> None:
        """Refuse a forecast none of whose sites is near the route (e.g. Sydney's): it
        would replace a good forecast with the sun of somewhere else."""
        if not sites:
            return
        index = self.estimator.tracker.index
        offsets = [(index.nearest(lat, lon).offset_m / 1000.0, (lat, lon)) for lat, lon in sites]
        nearest_km, (lat, lon) = min(offsets, key=lambda o: o[0])
        if nearest_km > FORECAST_MAX_OFF_ROUTE_KM:
            raise BadRecord([(["body", "latitude"], (
                f"latitude/longitude: none of the forecast's {len(sites)} site(s) is within "
                f"{FORECAST_MAX_OFF_ROUTE_KM:.0f} km of the route (nearest ({lat:.4f}, {lon:.4f}), "
                f"{nearest_km:,.0f} km away): a forecast for another place? The forecast in use is kept"))])

    def _apply_next_forecast(self) -> None:
        """Give the strategist the forecast waiting for it, once its weather is read (call
        only while no solve runs: set_weather waits for a running solve)."""
        with self._cond:
            nxt, self._next_forecast = self._next_forecast, None
        if nxt is None:
            return
        future, fid = nxt
        try:
            weather = future.result(timeout=READ_DEADLINE_S + 10.0)
        except Exception as exc:  # noqa: BLE001 - a forecast that cannot be read is not used
            self.last_failure, self.last_failure_kind = f"forecast {fid} not used: {exc}", SolverError
            log.warning("%s", self.last_failure)
            return
        self.loop.set_weather(weather)
        self.forecast_id = fid

    def _record_forecast(self, raw: bytes) -> tuple[CheckedForecast, str, bool]:
        """Read, check and record a forecast upload, and queue it for the next solve
        (BadRecord on a bad one). Never waits for a running solve. Returns what was read,
        its id and whether a solve was running (the forecast applies after it)."""
        fid, received = uuid.uuid4().hex[:12], self.clock()
        checked = self.reader.check(raw, fid, received)
        self._check_forecast_sites(checked.sites)
        with self._lock:
            self.recorder.append_encoded("/forecast", checked.record, received)
        if self.reader.worker is None:  # in process: read at once
            weather: Future = Future()
            weather.set_result(self.reader.weather(checked))
        else:
            weather = self._weather_steps.submit(self.reader.weather, checked)
        with self._cond:
            self._next_forecast = (weather, fid)
            busy = self._running is not None
            self._cond.notify_all()
        return checked, fid, busy

    def upload_forecast(self, raw: bytes) -> dict[str, Any]:
        checked, fid, busy = self._record_forecast(raw)
        reason = self.loop.policy.forecast()
        if reason is not None:
            self.request_replan(str(reason))
        return {"forecast_id": fid, "format": checked.provider, "sites": len(checked.sites),
                "applies": "after the running re-plan" if busy else "at the next re-plan"}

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
            self._jobs[rid] = job
            while len(self._jobs) > REMEMBERED_REPLANS:
                self._jobs.popitem(last=False)
            self.metrics.replan_pending.set(len(job.request_ids))
            self._cond.notify_all()
        return rid, job

    def replan_status(self, rid: str) -> ReplanStatus | None:
        """Where a re-plan request is (None: no such request, or long forgotten)."""
        job = self._jobs.get(rid)
        if job is None:
            return None
        if not job.done.is_set():
            return ReplanStatus(request_id=rid, status="running" if job.running else "queued")
        rec, current = job.result, self.plan
        return ReplanStatus(request_id=rid, status="done", plan_id=rec.plan_id if rec else None,
                            plan_status=rec.status if rec else "error",
                            message=rec.message if rec else (job.failure or self.last_failure or "re-plan failed"),
                            accepted=bool(rec and current and rec.plan_id == current.plan_id),
                            current_plan_id=current.plan_id if current else None)

    def _work(self) -> None:
        if not isinstance(self.strategist, StrategistProcess):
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
                job.running = True
                self.metrics.replan_pending.set(0)
                self.metrics.replan_running.set(1)
            try:
                job.result = self._replan(job)
            except (RecorderClosed, WorkerStopped):  # stopped while solving: the plan is abandoned
                return
            except WorkerFailed as exc:  # the solver process crashed or overran: it is restarted
                self.last_failure = job.failure = str(exc)
                self.last_failure_kind = SolverError
                log.error("re-plan failed: %s", exc)
            except Exception as exc:  # noqa: BLE001 - a failed solve must not kill the worker
                log.exception("re-plan failed")
                self.last_failure = job.failure = f"{type(exc).__name__}: {exc}"
                self.last_failure_kind = SolverError
            finally:
                with self._cond:
                    self._running = None
                self.metrics.replan_running.set(0)
                job.done.set()

    def _replan(self, job: _Job) -> PlanRecord:
        with self._lock:
            state = self.estimator.race_state()
            started = StateRecord(**self.estimator.snapshot())
            learned = None if self.estimator.learner is None else self.estimator.learner.state_dict()
        out = self.loop.replan(state, max_wall_time_s=self.settings.solve_time_limit_s)
        res = out.result
        if res is None:  # e.g. the car has finished, or cannot reach a stop in time
            rec = PlanRecord(plan_id=uuid.uuid4().hex[:12], created_at=self.clock(), request_id=job.request_ids[-1],
                             status="error", message=out.failure or "", started_from=started,
                             forecast_id=self.forecast_id, served=False)
            with self._lock:
                self.recorder.append("/plan", rec, self.clock())
            self.last_replan, self.last_failure, self.last_failure_kind = rec, out.failure, self.loop.last_failure_kind
            job.failure = out.failure
            return rec
        plan = res.plan
        # Which plan to serve is the loop's rule (MPCLoop.replan): a plan that failed its
        # checks, or an infeasible one, never replaces a good one. The record says whether
        # it was served, so a restart serves the same plan (_restore).
        rec = PlanRecord(plan_id=uuid.uuid4().hex[:12], created_at=self.clock(), request_id=job.request_ids[-1],
                         status=plan.status, message=plan.message, warm_start=res.warm,
                         solve_time_s=plan.solver.solve_time_s, iterations=plan.solver.iterations,
                         started_from=started, forecast_id=self.forecast_id, plan=plan.to_dict(),
                         served=out.accepted)
        with self._lock:
            self.recorder.append("/plan", rec, self.clock())
            if state is not None and state.model is not None and learned is not None:
                self.recorder.append("/estimate", EstimateRecord(time=state.time.to_pydatetime(), plan_id=rec.plan_id,
                                                                 learned=state.model.to_json(), filter_state=learned),
                                     self.clock())
        self.metrics.replans.labels(status=plan.status, warm=str(res.warm).lower()).inc()
        self.replans_made += 1
        if plan.solver.solve_time_s is not None:
            self.metrics.solve_seconds.observe(plan.solver.solve_time_s)
        if out.accepted:
            self._serve(rec, plan)
            if plan.driving_time_h is not None:  # (a plan with totals)
                self.metrics.plan_driving_s.set(plan.driving_time_h * 3600.0)
        job.accepted = out.accepted
        self.last_replan, self.last_failure, self.last_failure_kind = rec, out.failure, self.loop.last_failure_kind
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
        if refused and last is not None:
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

    # ------------------------------------------------------------------ the closed loop's controller
    def current(self) -> tuple[str, Plan] | None:
        """The plan served now, with its id (None: none yet)."""
        served = self._served
        return None if served is None else (served[0].plan_id, served[1])

    def post(self, measurements: list) -> tuple[str, Plan] | None:
        """Take a batch of measurements as ``POST /v1/telemetry`` does (validated, recorded)
        and wait for the re-plans it sets off; the plan served after them if any (the
        closed loop's :class:`~strategist.simulator.closed_loop.Controller`). A
        :class:`TelemetryClock` follows the batch's time."""
        from .client import telemetry_record

        if isinstance(self.clock, TelemetryClock):
            self.clock.follow(measurements)
        jobs = self.ingest([telemetry_record(m) for m in measurements]).jobs
        for job in jobs:
            job.done.wait()
        return self.current() if jobs else None

    def replans(self) -> int:
        """Re-plans solved (served or refused)."""
        return self.replans_made

    def learned(self) -> dict | None:
        """What the estimator learned of the car and the sun (GET /v1/state's ``learned``)."""
        return self.state().learned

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
        tz = self.strategist.problem.calendar.opens[0].tzinfo
        today = (st.time or self.clock()).astimezone(tz).date().isoformat()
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

