"""The MPC loop: measurements in through the estimator, re-plans out of the controller
when the policy says so (MODEL.md section 10).

:class:`MPCLoop` is the one place that runs the loop: the estimator reports facts, the
:class:`~strategist.controller.policy.ReplanPolicy` says which of them set a re-plan off
(the daily times, a control-stop arrival, the SoC straying from the plan), and the loop
decides *which* plan to follow (a plan that failed its checks never replaces a good one).
It is used as is by the closed-loop simulator and by replay, and wrapped by the service
(threads, HTTP, the flight log)::

    loop = MPCLoop.for_race(event, vehicle, route, forecast)
    plan = loop.replan().plan
    for batch in telemetry:               # e.g. a SimulatedCar following ``plan``
        if loop.observe(batch).reasons:
            plan = loop.replan().plan or plan
"""

from __future__ import annotations

import datetime as dt
import threading
from dataclasses import dataclass, field
from typing import Iterable

import pandas as pd

from strategist.config import EventConfig, PlannerSettings, ReplanSchedule, VehicleConfig
from strategist.controller.mpc import ReplanResult, Strategist
from strategist.controller.policy import Reason, ReplanPolicy
from strategist.errors import InfeasibleError, SolverError, StrategistError
from strategist.estimator.state import RaceEstimator, RaceState
from strategist.model.route import Route
from strategist.model.weather import Weather
from strategist.plan import CLEAN_STATUSES, Plan

__all__ = ["MPCLoop", "Observation", "ReplanOutcome", "InProcessController", "failure_kind"]

_NOW = object()


def failure_kind(status: str) -> type[StrategistError]:
    """The error a plan of ``status`` that gives the car nothing to follow stands for:
    InfeasibleError when no plan keeps the constraints, else SolverError (the CLI's exit
    codes 3 and 4 for the same statuses)."""
    return InfeasibleError if status == "infeasible" else SolverError


@dataclass
class Observation:
    """What a batch of measurements did."""

    fresh: list = field(default_factory=list)
    """The records that were new (duplicates of records already taken left out)."""
    duplicates: int = 0
    reasons: list[Reason] = field(default_factory=list)
    """Why a re-plan is due now (``schedule:07:30``, ``control-stop:Katherine``,
    ``soc-deviation:-0.052``); empty: none."""


@dataclass
class ReplanOutcome:
    result: ReplanResult | None
    """None: nothing was solved (``failure`` says why)."""
    accepted: bool
    """The loop follows this plan from now on."""
    failure: str | None = None
    """Why the plan is not a clean one (None: optimal, or the constant-speed baseline)."""

    @property
    def plan(self) -> Plan | None:
        """The plan to follow now, if this re-plan gave one."""
        return self.result.plan if self.accepted and self.result is not None else None


class MPCLoop:
    """Estimator -> controller, on a re-plan schedule.

    Parameters
    ----------
    strategist : Strategist
        The controller (the NLP, warm-started across re-plans).
    schedule : ReplanSchedule
        When to re-plan by itself (the event config's ``[replan]``), as the loop's
        :attr:`policy` on the race's calendar.
    estimator : RaceEstimator, optional
        Default: a new one on the strategist's problem.

    Thread safety: :meth:`observe` and :meth:`replan` may run on different threads (the
    service ingests while its worker solves); the caller serialises calls of each.
    """

    def __init__(self, strategist: Strategist, schedule: ReplanSchedule, *, estimator: RaceEstimator | None = None):
        self.strategist = strategist
        self.schedule = schedule
        self.estimator = estimator or RaceEstimator.for_route(strategist.problem)
        self.plan: Plan | None = None
        """The plan the car follows (None: none yet)."""
        self.last_failure: str | None = None
        self.last_failure_kind: type[StrategistError] | None = None
        """The error ``last_failure`` stands for (None: no failure), so a caller with no
        plan raises by type, not by the message's words."""
        self.replans = 0
        """Re-plans solved (accepted or not)."""
        self._solving = threading.Event()

    @classmethod
    def for_race(cls, event: EventConfig, vehicle: VehicleConfig, route: Route, weather: Weather | None = None,
                 settings: PlannerSettings | None = None, *, schedule: ReplanSchedule | None = None,
                 check: bool = True) -> "MPCLoop":
        """A loop on the given inputs, re-planning on ``schedule`` (default: the event's)."""
        return cls(Strategist(event, vehicle, route, weather, settings, check=check), schedule or event.replan)

    @property
    def policy(self) -> ReplanPolicy:
        """When the loop re-plans by itself. Its strategist's: a robust plan's back-off
        guards the floor only against the error between two of these re-plans."""
        policy = self.strategist.policy
        assert policy is not None  # (set with the schedule)
        return policy

    @property
    def schedule(self) -> ReplanSchedule:
        """The policy's rules."""
        return self.policy.schedule

    @schedule.setter
    def schedule(self, value: ReplanSchedule) -> None:
        self.strategist.policy = ReplanPolicy(value, self.problem.calendar)

    @property
    def problem(self):
        return self.strategist.problem

    def set_weather(self, weather: Weather) -> None:
        """Plan on ``weather`` (a new forecast) from the next re-plan on; the estimator learns
        its bias from then on (what it learned of the last one it keeps as far as it
        deserves: :meth:`strategist.estimator.learning.ModelLearner.new_forecast`)."""
        self.strategist.set_weather(weather)
        self.estimator.new_forecast(weather)

    # ---------------------------------------------------------------- estimator
    def observe(self, records: Iterable, now: dt.datetime | None = None) -> Observation:
        """Take a batch of (validated) measurements; say whether a re-plan is due.

        ``now``: the current time (default: the newest record's), for the deviation
        re-plans' minimum interval.
        """
        out = Observation()
        advanced = False
        policy, est = self.policy, self.estimator
        for rec in records:
            before = est.time
            res = est.ingest(rec)
            if res.duplicate:
                out.duplicates += 1
                continue
            out.fresh.append(rec)
            if res.late:
                continue
            advanced = True
            out.reasons += policy.daily(before, est.time)
            out.reasons += [r for name in res.arrivals if (r := policy.control_stop(name)) is not None]
        # Only a batch that moved the state on can reveal a new deviation (retries and
        # late records leave the state, and so the deviation, as it was).
        if advanced and not self._solving.is_set():
            at = pd.Timestamp(now or est.time)
            deviation, margin = self._against_plan()
            reason = policy.soc_deviation(deviation, at) or policy.floor_guard(deviation, margin, at)
            if reason is not None:
                out.reasons.append(reason)
        return out

    def soc_deviation(self) -> float | None:
        """Measured minus planned SoC at the car's place while driving (None: parked, no
        plan, or off it)."""
        return self._against_plan()[0]

    def _against_plan(self) -> tuple[float | None, float | None]:
        """(measured minus planned SoC at the car's place while driving, the plan's SoC over
        the floor there), both from one read of the plan, which a solve may replace
        meanwhile ((None, None): parked, no plan, or off it)."""
        plan, est = self.plan, self.estimator  # one plan throughout
        if plan is None or est.distance_m is None or est.soc is None or est.parked or est.parked_for_night:
            return None, None
        planned = plan.nodes.soc_at_km(est.distance_m / 1000.0)
        return est.soc - planned, planned - self.problem.vehicle.battery.soc_min

    # ---------------------------------------------------------------- controller
    def replan(self, state: RaceState | None = _NOW, *, max_wall_time_s: float | None = None,  # type: ignore[assignment]
               baseline: bool = False, progress=None) -> ReplanOutcome:
        """Plan from ``state`` (default: the estimator's state now; None: the race start)
        and decide whether to follow the new plan.

        Followed: an optimal plan or the constant-speed baseline; a plan that must break
        the SoC bounds (the car already below its minimum, the sun failed: the least bad
        one to follow, its status saying so); a plan that failed its forward check only
        while there is no plan at all.
        """
        if state is _NOW:
            state = self.estimator.race_state()
        self._solving.set()
        try:
            res = self.strategist.replan(state, max_wall_time_s=max_wall_time_s, baseline=baseline, progress=progress)
        except ValueError as exc:  # e.g. the car has finished
            self.last_failure, self.last_failure_kind = str(exc), SolverError
            return ReplanOutcome(None, False, str(exc))
        finally:
            self._solving.clear()
        self.replans += 1
        if res is None:
            self.last_failure = f"no feasible plan: {self.strategist.last_infeasibility}"
            self.last_failure_kind = InfeasibleError
            return ReplanOutcome(None, False, self.last_failure)
        plan = res.plan
        clean = plan.status in CLEAN_STATUSES
        # Where no plan keeps the floor from the measured state, the recovery plan (the least
        # shortfall) is followed: the last plan, made for a state the car is not in, would
        # drive the pack further down. Unless the low SoC is one reading (a glitch): then
        # it must not replace a good plan, as a plan that failed its check must not; the
        # served plan's staleness is the caller's to report.
        serving_clean = self.plan is not None and self.plan.status in CLEAN_STATUSES
        confirmed = plan.status == "recovery" and self.estimator.soc_confirmed()
        accepted = clean or confirmed or (not serving_clean and (res.solution.status == "slack"
                                                                 or plan.status == "check_failed"))
        failure = None if clean else f"{plan.status}: {plan.message}"
        if accepted:
            self.plan = plan
        self.last_failure = failure
        self.last_failure_kind = None if clean else failure_kind(plan.status)
        return ReplanOutcome(res, accepted, failure)


class InProcessController:
    """The library's :class:`MPCLoop` as the closed loop's controller: a re-plan that a
    batch sets off is solved at once, in the loop's thread."""

    def __init__(self, loop: MPCLoop, *, max_wall_time_s: float | None = None):
        self.loop = loop
        self.max_wall_time_s = max_wall_time_s
        self._id = 0

    def start(self) -> tuple[str, Plan] | None:
        """The first plan, from the race start."""
        self._made(self.loop.replan(None, max_wall_time_s=self.max_wall_time_s))
        return self.current()

    def _made(self, outcome) -> None:
        if outcome.accepted:
            self._id += 1

    def current(self) -> tuple[str, Plan] | None:
        plan = self.loop.plan
        return None if plan is None else (str(self._id), plan)

    def post(self, measurements: list) -> tuple[str, Plan] | None:
        if not self.loop.observe(measurements).reasons:
            return None
        outcome = self.loop.replan(max_wall_time_s=self.max_wall_time_s)
        self._made(outcome)
        return self.current() if outcome.accepted else None

    def replans(self) -> int:
        return self.loop.replans

    def learned(self) -> dict | None:
        """What the loop's estimator learned of the car and the sun so far (None: nothing)."""
        model = self.loop.estimator.learned()
        return None if model is None else model.to_json()

    @property
    def last_failure(self) -> str | None:
        return self.loop.last_failure

    @property
    def last_failure_kind(self) -> type[StrategistError] | None:
        return self.loop.last_failure_kind

    def close(self) -> None:
        pass
