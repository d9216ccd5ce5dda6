"""The closed loop: a simulated car under a TRUTH weather, its measurements into an MPC
loop, the loop's new plans back to the car (do-mpc's ``make_step`` loop)::

    loop = MPCLoop.for_race(event, vehicle, route, forecast, schedule=SCHEDULES["daily"])
    car = SimulatedCar(loop.problem, truth)
    result = run_closed_loop(InProcessController(loop), car)

:func:`run_closed_loop` drives any :class:`Controller` (``current``, ``post``,
``replans``, ``close``, ``last_failure`` and its kind): the library's own loop
(:class:`strategist.controller.loop.InProcessController`), the service's runtime (which
records the flight log) or a service over HTTP. The simulator knows the controller by
this interface only.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Callable, Protocol

import numpy as np
import pandas as pd

from strategist.errors import SolverError, StrategistError
from strategist.plan import Plan
from strategist.simulator.car import SimulatedCar

__all__ = ["run_closed_loop", "Controller", "SimulationResult"]


@dataclass
class SimulationResult:
    finished: bool
    reason: str
    driving_time_h: float | None
    finish_time: str | None
    min_soc: float
    min_soc_km: float
    replans: int
    plans_followed: int
    days: list[dict] = field(default_factory=list)
    log: str | None = None
    wall_s: float = 0.0
    battery_limited_km: float = 0.0
    """Distance the car drove slower than its plan because the pack could not deliver
    the power (the motor controller's limit, see ``simulate_profile``)."""
    ran_flat_km: float | None = None
    """Where the pack ran empty and the car stopped (None if it never did)."""
    clairvoyant_driving_time_h: float | None = None
    """The driving time of the plan made knowing the truth from the start (None: not made,
    or no such plan)."""
    regret_pct: float | None = None
    """How much longer the closed loop drove than the clairvoyant plan, % of it."""
    floor_soc: float = 0.0
    """The SoC floor the loop planned to keep (the car's ``soc_min``)."""
    below_floor_soc: float = 0.0
    """How far below the floor the car went at worst (0: never below it)."""
    below_floor_km: float | None = None
    """Where it was lowest below the floor (None: never below it)."""
    below_floor_reason: str | None = None
    """Why: the plan it was following there and what that plan expected."""
    learned: dict | None = None
    """What the loop learned of the car and the sun by the end (LearnedModel.to_json)."""

    def add_clairvoyant(self, driving_time_h: float | None) -> None:
        """Compare with the clairvoyant plan's driving time."""
        self.clairvoyant_driving_time_h = driving_time_h
        if driving_time_h and self.finished and self.driving_time_h is not None:
            self.regret_pct = 100.0 * (self.driving_time_h - driving_time_h) / driving_time_h

    def to_json(self) -> dict:
        return dict(self.__dict__)


class Controller(Protocol):
    """What the closed loop needs of an MPC loop."""

    def current(self) -> tuple[str, Plan] | None:
        """The plan to follow now, with an id that changes with the plan (None: none)."""

    def post(self, measurements: list) -> tuple[str, Plan] | None:
        """Take a batch of measurements; the plan to follow from now on if they set off
        a re-plan that gave one (None: keep the current)."""

    def replans(self) -> int: ...

    def close(self) -> None: ...

    @property
    def last_failure(self) -> str | None:
        """Why the last re-plan gave no plan to follow (None: it gave one, or not known)."""

    @property
    def last_failure_kind(self) -> type[StrategistError] | None:
        """The error that failure stands for: InfeasibleError (no plan keeps the
        constraints) or SolverError (None: no failure, or not known)."""


def run_closed_loop(controller: Controller, car: SimulatedCar, *, batch_s: float = 60.0, follow_replans: bool = True,
                    progress: Callable[[pd.Timestamp], None] | None = None) -> SimulationResult:
    """Race to the end: the car follows the controller's current plan, reports every
    ``batch_s`` of its clock, and takes each new plan from where it is then
    (``follow_replans=False``: keeps the first one, the open loop).

    Raises InfeasibleError / SolverError when the controller has no plan to start from.
    """
    t_wall = time.perf_counter()
    try:
        current = controller.current()
        if current is None:
            why = controller.last_failure or "no answer from the MPC loop"
            raise (controller.last_failure_kind or SolverError)(f"the MPC loop made no plan to start from: {why}")
        plan_id, plan = current
        if not plan.has_speeds:
            raise SolverError(f"the MPC loop's first plan has no usable speeds ({plan.status}: {plan.message})")
        car.follow(plan)
        followed = [(None, plan)]  # (since when, the plan) in the order the car followed them
        while not car.done:
            batch = car.drive(batch_s)
            if not batch:
                continue
            new = controller.post(batch)
            if car.done or not follow_replans:
                continue
            if new is not None and new[0] != plan_id and new[1].has_speeds:
                plan_id, plan = new
                car.follow(plan)
                followed.append((pd.Timestamp(batch[-1].time), plan))
            if progress:
                progress(pd.Timestamp(batch[-1].time))
        replans = controller.replans()
        learned = getattr(controller, "learned", lambda: None)()
    finally:
        controller.close()
    res = _result(car, replans, time.perf_counter() - t_wall)
    res.learned = learned
    _explain_floor(res, car, followed)
    return res


def _explain_floor(res: SimulationResult, car: SimulatedCar, followed: list) -> None:
    """Say how far below the floor the car went, where, and why: the plan it followed
    there and what that plan expected of the SoC."""
    res.floor_soc = floor = car.problem.vehicle.battery.soc_min
    if not car.soc or res.min_soc >= floor:
        return
    i = int(np.argmin(car.soc))
    when, km = pd.Timestamp(car.times[i]), car.km[i]
    since, plan = next((f for f in reversed(followed) if f[0] is None or f[0] <= when), followed[0])
    res.below_floor_soc, res.below_floor_km = float(floor - res.min_soc), float(km)
    made = f"made at {plan.start.time or 'the start'} from km {plan.start.km:.0f}"
    if plan.status == "recovery":
        res.below_floor_reason = (f"no plan could keep the floor {floor:.2f}: the car followed the recovery plan "
                                  f"{made} (SoC {plan.start.soc:.3f} there; {plan.message})")
        return
    try:
        expected = float(plan.nodes.soc_at_km(km))
    except (LookupError, ValueError):
        expected = float("nan")
    res.below_floor_reason = (f"the car followed the {plan.status} plan {made}, which expected SoC "
                              f"{expected:.3f} at km {km:.0f} where the car had {res.min_soc:.3f}: an error of "
                              f"{expected - res.min_soc:.3f} that the plan's back-off did not cover before the next "
                              "re-plan")


def _result(car: SimulatedCar, replans: int, wall_s: float) -> SimulationResult:
    p = car.problem
    cal = p.calendar
    soc = np.asarray(car.soc) if car.soc else np.array([car.state.soc])
    i_min = int(np.argmin(soc))
    finish_clock = car.trace.finish_clock_s if car.finished and car.trace is not None else None  # (finished: driven)
    return SimulationResult(
        finished=car.finished, reason=car.reason,
        driving_time_h=(finish_clock - sum(p.grid.stop_duration_s)) / 3600.0 if finish_clock is not None else None,
        finish_time=(cal.wall_time(finish_clock, arrival=True)[0].round("s").isoformat() if finish_clock is not None
                     else None),
        min_soc=float(soc[i_min]), min_soc_km=float(car.km[i_min]) if car.km else 0.0, replans=replans,
        plans_followed=car.plans_followed, days=_day_summary(car.times, car.km, car.soc, cal), wall_s=wall_s,
        battery_limited_km=car.battery_limited_m / 1000.0, ran_flat_km=car.ran_flat_km)


def _day_summary(times, km, soc, cal) -> list[dict]:
    if not times:
        return []
    df = pd.DataFrame({"time": pd.DatetimeIndex(times).tz_convert(cal.timezone), "km": km, "soc": soc})
    df = df[[cal.opens[0] <= t for t in df["time"]]]
    out = []
    for date, g in df.groupby(df["time"].dt.date):
        out.append({"date": date.isoformat(), "km_start": float(g["km"].iloc[0]), "km_end": float(g["km"].iloc[-1]),
                    "soc_start": float(g["soc"].iloc[0]), "soc_end": float(g["soc"].iloc[-1]),
                    "soc_min": float(g["soc"].min())})
    return out
