"""Closed-loop races against the service: the library's simulated car and closed loop
(:mod:`strategist.simulator.closed_loop`) with the service's runtime as the controller
(in process, writing the same MCAP flight log as the service, which ``strategist
replay`` accepts) or a running service over HTTP.
"""

from __future__ import annotations

import time
from dataclasses import asdict, replace
from pathlib import Path

import pandas as pd

from strategist.controller.loop import MPCLoop
from strategist.controller.policy import SCHEDULE_CHOICES, schedule_named
from strategist.controller.mpc import Strategist
from strategist.plan import Plan
from strategist.config import PlannerSettings
from strategist.errors import InputError, StrategistError
from strategist.estimator.state import Measurement
from strategist.model.weather import Weather
from strategist.simulator.car import SimulatedCar
from strategist.controller.clairvoyant import start_clairvoyant
from strategist.controller.loop import InProcessController
from strategist.simulator.closed_loop import SimulationResult, run_closed_loop
from telemetry import TelemetryRecord

from .runtime import RaceInputs, ServiceRuntime
from .settings import ServiceSettings

__all__ = ["simulate_race", "SimulationResult"]


def _record(m: Measurement) -> TelemetryRecord:
    return TelemetryRecord(**asdict(m))


class _RuntimeLoop:
    """The service's runtime, in process, as the closed loop's controller: the loop's
    clock is the simulated car's, every batch goes through ingestion and the flight log,
    and a re-plan it sets off is waited for."""

    def __init__(self, runtime: ServiceRuntime, clock_ref: list):
        self.rt = runtime
        self.clock_ref = clock_ref

    def current(self) -> tuple[str, Plan] | None:
        served = self.rt._served
        return None if served is None else (served[0].plan_id, served[1])

    @property
    def last_failure(self) -> str | None:
        return self.rt.last_failure

    def post(self, measurements: list[Measurement]) -> tuple[str, Plan] | None:
        self.clock_ref[0] = measurements[-1].time
        jobs = self.rt.ingest([_record(m) for m in measurements]).jobs
        for job in jobs:
            job.done.wait()
        return self.current() if jobs else None

    def replans(self) -> int:
        return int(sum(s.value for m in self.rt.metrics.replans.collect() for s in m.samples
                       if s.name.endswith("_total")))

    def learned(self) -> dict | None:
        return self.rt.state().learned

    def close(self) -> None:
        self.rt.close()


class _HttpLoop:
    """A running service as the closed loop's controller (its own grid and schedule)."""

    def __init__(self, url: str, token: str, read_token: str | None):
        import httpx

        self.url = url
        self.w = httpx.Client(base_url=url, headers={"Authorization": f"Bearer {token}"}, timeout=600)
        self.r = httpx.Client(base_url=url, headers={"Authorization": f"Bearer {read_token or token}"}, timeout=60)
        self.n = 0
        self.refused = 0
        """Records the service refused (each answered per record)."""
        self.last_refusal: str | None = None

    def _call(self, what: str, fn):
        """One request; a network or HTTP failure becomes a StrategistError (a message)."""
        import httpx

        try:
            return fn()
        except httpx.HTTPStatusError as exc:
            detail = exc.response.text[:300]
            raise StrategistError(f"the service at {self.url} refused {what}: HTTP {exc.response.status_code} "
                                  f"{detail}") from None
        except httpx.HTTPError as exc:
            raise StrategistError(f"cannot reach the service at {self.url} ({what}): {exc}") from None

    def _post(self, path: str, **kwargs):
        def send():
            resp = self.w.post(path, **kwargs)
            resp.raise_for_status()
            return resp

        return self._call(f"POST {path}", send)

    def upload_forecast(self, body) -> None:
        """Give the service the forecast the planner is to believe, and wait for its plan
        on it (the service re-plans on a forecast only if its schedule says so): wait=true
        answers within the solve time limit, else 202 and where to look."""
        self._post("/v1/forecast", json=body)
        r = self._post("/v1/replan", params={"wait": "true"})
        if r.status_code == 202:  # still solving: its outcome is at `poll`
            poll, deadline = r.json()["poll"], time.time() + 600
            while time.time() < deadline and self._call(f"GET {poll}", lambda: self.r.get(poll)).json()["status"] \
                    != "done":
                time.sleep(0.5)

    def current(self):
        r = self._call("GET /v1/plan", lambda: self.r.get("/v1/plan"))
        if r.status_code != 200:
            return None
        rec = r.json()
        return rec["plan_id"], Plan.from_dict(rec["plan"])

    def _last_replan(self) -> str | None:
        r = self._call("GET /v1/plan", lambda: self.r.get("/v1/plan"))
        last = r.json().get("last_replan") if r.status_code == 200 else None
        return None if last is None else last["plan_id"]

    def post(self, measurements):
        before, before_replan = self.current(), self._last_replan()
        r = self._post("/v1/telemetry", json=[_record(m).model_dump(mode="json") for m in measurements])
        answer = r.json()
        # Answered per record: a refused one (off the route, in the future) costs the
        # others nothing, and is said here.
        self.refused += answer.get("refused", 0)
        for res in answer.get("results", []):
            if res["status"] == "refused":
                self.last_refusal = f"record {res['index']}: {res['field']}: {res['reason']}"
        if not answer.get("replans_triggered", 0):
            return None
        deadline = time.time() + 600
        while time.time() < deadline:  # the service re-plans in the background
            now = self.current()
            if now is not None and (before is None or now[0] != before[0]):
                self.n += 1
                return now
            if before is not None and self._last_replan() not in (None, before_replan):
                return None  # re-planned, and refused the plan (it keeps serving ``before``)
            time.sleep(0.5)
        return None

    def replans(self) -> int:
        return self.n

    def learned(self) -> dict | None:
        r = self._call("GET /v1/state", lambda: self.r.get("/v1/state"))
        return r.json().get("learned") if r.status_code == 200 else None

    def close(self) -> None:
        self.w.close()
        self.r.close()


def simulate_race(inputs: RaceInputs, truth: Weather, *, replan: str = "daily", log_path: str | Path | None = None,
                  step_km: float = 3.0, nowcast_window_h: float | None = None, nowcast_decay_h: float | None = None,
                  seed: int = 0, driver_noise: float = 0.0, telemetry_period_s: float = 1.0,
                  night_period_s: float = 300.0, batch_s: float = 60.0, url: str | None = None,
                  token: str | None = None, read_token: str | None = None, risk_confidence: float | None = None,
                  scenario: str = "p50", clairvoyant: bool = True, truth_vehicle=None, sensor_noise: float = 0.0,
                  learn: bool = True, progress=None) -> SimulationResult:
    """Race the whole event in closed loop under ``truth``, re-planning on the schedule
    ``replan`` names ("event": the event config's own).

    The controller: a service at ``url`` (it plans on its own grid and schedule); else
    the service's runtime in process, recording the flight log ``log_path``; else (no
    log) the library's :class:`MPCLoop`. ``step_km``, the nowcast's hours, the risk
    confidence (PlannerSettings; None: its defaults) and the forecast's ``scenario``
    apply to the in-process loops. ``clairvoyant``: compare with the plan made knowing
    the truth (``regret_pct``: the truth weather and the true car). ``truth_vehicle``: the
    car as it really is (default: as the loop believes it); ``sensor_noise``: relative
    noise of its electrical readings; ``learn``: the loop learns the car and the sun's
    bias from the telemetry (False: the TOML and the forecast as they are).
    """
    if replan not in SCHEDULE_CHOICES:
        raise ValueError(f"replan must be one of {', '.join(SCHEDULE_CHOICES)}")
    if url is not None and replan not in ("event", "never"):
        # A running service re-plans on its own event config's schedule: the car can follow
        # its plans or keep the first one, nothing in between.
        raise InputError(f"--replan {replan} cannot apply to a running service (--url): it re-plans on its own "
                         "event config's [replan] schedule; use --replan event (follow its plans) or never")
    t_wall = time.perf_counter()
    if risk_confidence is None:  # the service's default: a closed loop guards its floor
        risk_confidence = ServiceSettings.model_fields["risk_confidence"].default
    # "event": the event config's own [replan] schedule, as the service would run it.
    event = inputs.event.model_copy(update={"replan": schedule_named(replan, inputs.event.replan)})
    inputs = RaceInputs(event, inputs.vehicle, inputs.route, inputs.forecast_body)
    log_path = Path(log_path) if log_path else None
    if url is not None:
        from strategist.model.problem import prepare

        loop = _HttpLoop(url, token or "", read_token)
        if inputs.forecast_body is not None:
            loop.upload_forecast(inputs.forecast_body)
        problem = prepare(event, inputs.vehicle, inputs.route, truth)
        deadline = time.time() + 600
        while loop.current() is None and time.time() < deadline:
            time.sleep(1.0)
    elif log_path is not None:
        settings = ServiceSettings(log_dir=log_path.parent, step_km=step_km, nowcast_window_h=nowcast_window_h,
                                   nowcast_decay_h=nowcast_decay_h, risk_confidence=risk_confidence,
                                   forecast_scenario=scenario, check_plans=True, replan_on_start=True, learn=learn,
                                   solver_process=False)
        clock_ref = [(pd.Timestamp(event.localize(event.start)).tz_convert("UTC") - pd.Timedelta(minutes=5))
                     .to_pydatetime()]
        runtime = ServiceRuntime(settings, clock=lambda: clock_ref[0], inputs=inputs, log_file=log_path.name,
                                 require_tokens=False)
        loop = _RuntimeLoop(runtime, clock_ref)
        job = runtime.start()
        if job is not None:
            job.done.wait()
        problem = runtime.strategist.problem
    else:
        weather = _forecast_weather(inputs.forecast_body, scenario)
        given = (("nowcast_window_h", nowcast_window_h), ("nowcast_decay_h", nowcast_decay_h),
                 ("risk_confidence", risk_confidence))
        planner = PlannerSettings(step_km=step_km, learn_car=learn, learn_sun=learn,
                                  **{k: v for k, v in given if v is not None})
        mpc = MPCLoop(Strategist(event, inputs.vehicle, inputs.route, weather, planner), event.replan)
        loop = InProcessController(mpc)
        loop.start()
        problem = mpc.problem
    car = SimulatedCar(problem, truth, telemetry_period_s=telemetry_period_s, night_period_s=night_period_s,
                       driver_noise=driver_noise, seed=seed, vehicle=truth_vehicle, sensor_noise=sensor_noise)
    real = problem if truth_vehicle is None else replace(problem, vehicle=truth_vehicle)
    knowing = start_clairvoyant(real, truth) if clairvoyant else None  # beside the race
    res = run_closed_loop(loop, car, batch_s=batch_s, follow_replans=replan != "never", progress=progress)
    res.log = str(log_path) if (log_path and url is None) else None
    if knowing is not None:
        res.add_clairvoyant(knowing())
    res.wall_s = time.perf_counter() - t_wall
    return res


def _forecast_weather(body, scenario: str):
    if body is None:
        from strategist.model.weather import ClearSkyWeather

        return ClearSkyWeather()
    from strategist.model.forecast import read_forecast

    return read_forecast(body, scenario=scenario)
