"""Closed-loop races against the service: the library's simulated car and closed loop
(:mod:`strategist.simulator.closed_loop`) with the service's runtime as the controller
(in process, writing the same MCAP flight log as the service, which ``strategist
replay`` accepts; its clock the telemetry's), a running service over HTTP
(:class:`service.client.ServiceClient`), or the library's loop alone.
"""

from __future__ import annotations

import time
from dataclasses import replace
from pathlib import Path
from typing import Any

import pandas as pd

from strategist.config import PlannerSettings
from strategist.controller.clairvoyant import start_clairvoyant
from strategist.controller.loop import InProcessController, MPCLoop
from strategist.controller.mpc import Strategist
from strategist.controller.policy import SCHEDULE_CHOICES, schedule_named
from strategist.errors import InputError
from strategist.model.weather import Weather
from strategist.simulator.car import SimulatedCar
from strategist.simulator.closed_loop import SimulationResult, run_closed_loop

from .client import ServiceClient
from .runtime import RaceInputs, ServiceRuntime, TelemetryClock
from .settings import ServiceSettings

__all__ = ["simulate_race", "SimulationResult"]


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
    loop: ServiceClient | ServiceRuntime | InProcessController  # the controller
    if url is not None:
        from strategist.model.problem import prepare

        loop = ServiceClient(url, token or "", read_token)
        if inputs.forecast_body is not None:
            loop.upload_forecast(inputs.forecast_body)
        problem = prepare(event, inputs.vehicle, inputs.route, truth)
        deadline = time.time() + 600
        while loop.current() is None and time.time() < deadline:
            time.sleep(1.0)
    elif log_path is not None:
        settings = ServiceSettings(log_dir=log_path.parent, step_km=step_km, nowcast_window_h=nowcast_window_h,
                                   nowcast_decay_h=nowcast_decay_h, risk_confidence=risk_confidence,
                                   forecast_scenario=scenario,  # type: ignore[arg-type]  # (pydantic checks it)
                                   check_plans=True, replan_on_start=True, learn=learn,
                                   solver_process=False)
        start = (pd.Timestamp(event.localize(event.start)).tz_convert("UTC") - pd.Timedelta(minutes=5)).to_pydatetime()
        runtime = ServiceRuntime(settings, clock=TelemetryClock(start), inputs=inputs, log_file=log_path.name,
                                 require_tokens=False)
        loop = runtime
        job = runtime.start()
        if job is not None:
            job.done.wait()
        problem = runtime.strategist.problem
    else:
        weather = _forecast_weather(inputs.forecast_body, scenario)
        given = (("nowcast_window_h", nowcast_window_h), ("nowcast_decay_h", nowcast_decay_h),
                 ("risk_confidence", risk_confidence))
        overrides: dict[str, Any] = {k: v for k, v in given if v is not None}
        planner = PlannerSettings(step_km=step_km, learn_car=learn, learn_sun=learn, **overrides)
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
