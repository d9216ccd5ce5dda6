"""Shrinking-horizon MPC (MODEL.md section 10): the car's state in, a warm-started plan
from there to the finish out.

:class:`Strategist` holds the planning problem, the NLP (built once per forecast) and
the last solution. Each re-plan maps the measured :class:`RaceState` to the NLP's start
(the node at or behind the car, the race clock from wall time, the next departure if the
car is parked at a control stop or for the night) and warm-starts IPOPT from the previous
solution on the same full-race grid (primal values and multipliers, IPOPT's warm-start
options), so a re-plan after a day costs a fraction of a cold solve.
"""

from __future__ import annotations

import threading
import time
from dataclasses import dataclass, replace

import numpy as np
import pandas as pd

from strategist.config import EventConfig, PlannerSettings, VehicleConfig
from strategist.controller.ensemble_risk import MemberRisk, MemberSpread, explain_risk, member_risk
from strategist.controller.pipeline import (
    Progress,
    build_plan,
    drive_from,
    energy_infeasibility,
    plan_without_solution,
    remaining_driving_s,
    time_infeasibility,
)
from strategist.controller.policy import ReplanPolicy
from strategist.controller.risk import ErrorCalibration, Feedback, PlanRisk, assess, backoff, held_with
from strategist.estimator.learning import LearnedModel
from strategist.estimator.nowcast import nowcast_weather
from strategist.estimator.state import RaceState
from strategist.model.problem import PlanningProblem, prepare
from strategist.model.route import Route
from strategist.model.solar import parked_stored_energy
from strategist.model.sun_scale import SunScale, sun_scale
from strategist.model.tables import EnvironmentTables, build_tables
from strategist.model.vehicle import usable_energy_j
from strategist.model.weather import ScaledWeather, Weather
from strategist.nlp.ocp import InitialState, OCPSolution, RaceOCP
from strategist.plan import Plan, RiskSummary
from strategist.simulator.forward import BaselineResult, constant_speed_baseline, highest_speed_kmh

__all__ = ["ReplanResult", "Strategist", "SNAP_M", "plan_race"]

SNAP_M = 50.0
"""A car this close to a grid node plans from the node (no sliver of a segment)."""


ARRIVAL_WINDOW_S = 300.0
"""A car parked at a control stop for longer than this has some of the stop's charge in:
its SoC is no measure of the plan's arrival SoC."""


@dataclass
class ReplanResult:
    plan: Plan
    solution: OCPSolution
    initial: InitialState
    warm: bool
    rebuilt: bool
    """True when this re-plan had to build the tables and the NLP (a new forecast)."""
    sun_factor: float | None = None
    """Measured / modelled array power of the last hours (None: no measurement)."""


class Strategist:
    """The MPC controller: one race, re-planned as often as asked.

    Thread safety: :meth:`replan` and :meth:`set_weather` may be called from different
    threads; one solve runs at a time.
    """

    def __init__(self, event: EventConfig, vehicle: VehicleConfig, route: Route, weather: Weather | None = None,
                 settings: PlannerSettings | None = None, *, check: bool = True):
        self.problem: PlanningProblem = prepare(event, vehicle, route, weather, settings)
        self.check = check
        self._tables: EnvironmentTables | None = None
        self._ocp: RaceOCP | None = None
        self._last: OCPSolution | None = None
        self._lock = threading.RLock()
        self.baseline: BaselineResult | None = None
        self._baseline_of: tuple[Weather, float] | None = None
        """The forecast and start SoC ``baseline`` was found for."""
        self.last_infeasibility: str | None = None
        self._risk: PlanRisk | None = None
        """The risk of the last checked plan (a robust re-plan's back-off is cut from it)."""
        self._calibrated_until_s = -np.inf
        """Epoch second of the state the calibration last took its innovations from."""
        prior = self.problem.settings.risk_calibration_prior_n
        self.calibration = ErrorCalibration(prior) if prior is not None else None
        """The forecast's error as measured in this race (the robust back-off's scale)."""
        self.member_risk: MemberRisk | None = None
        """The last checked plan under each member of an ensemble forecast (None: no members)."""
        self._spread: MemberSpread | None = None
        """The members about their mean along the last checked plan (``risk_method =
        "members"``: a warm re-plan's back-off takes the sun's part from it)."""
        self.policy: ReplanPolicy | None = None
        """The re-plan policy of the loop this strategist plans for (None: no loop known):
        a robust plan guards the floor only against the error between two re-plans."""

    # ---------------------------------------------------------------- inputs
    @property
    def weather(self) -> Weather:
        return self.problem.weather

    def set_weather(self, weather: Weather) -> None:
        """Use a new forecast from the next re-plan on (its tables are built then and
        handed to the same NLP; the last solution still warm-starts it)."""
        with self._lock:
            self.problem.weather = weather
            self._tables = None

    def warm_from(self, solution: OCPSolution | None) -> None:
        """Warm-start the next re-plan from ``solution`` (None: the next solve is cold, as
        after a service restart)."""
        with self._lock:
            self._last = solution
            if solution is None:
                self._risk = None

    def _ensure_ocp(self) -> bool:
        """Build the forecast's tables if there are none, and the NLP if there is none or
        they do not fit it (True: tables built now)."""
        if self._tables is not None and self._ocp is not None:
            return False
        p = self.problem
        self._tables = build_tables(p.grid, p.calendar, p.weather, p.vehicle, p.settings)
        if self._ocp is None or not self._ocp.set_tables(self._tables):
            self._ocp = RaceOCP(p.grid, self._tables, p.vehicle, p.settings, end_clock_s=p.calendar.total_s,
                                stop_close_clock_s=p.stop_close_clock_s)
        return True

    @property
    def nlp(self) -> RaceOCP | None:
        """The NLP of the current forecast (None before the first re-plan built it)."""
        return self._ocp

    def _built(self) -> tuple[EnvironmentTables, RaceOCP]:
        """The tables and the NLP (after :meth:`_ensure_ocp`)."""
        assert self._tables is not None and self._ocp is not None
        return self._tables, self._ocp

    # ---------------------------------------------------------------- state -> NLP start
    def believed(self, model: LearnedModel | None) -> tuple[PlanningProblem, float]:
        """The problem as a learned model has it, and the factor on the tables' array
        energy: the car with its learned correction, the forecast's sun times its learned
        bias (the problem itself where there is no model)."""
        p = self.problem
        if model is None:
            return p, 1.0
        vehicle = p.vehicle.model_copy(update={"correction": model.plan_correction})
        weather = p.weather if model.sun_bias == 1.0 else ScaledWeather(p.weather, model.sun_bias)
        return replace(p, vehicle=vehicle, weather=weather), model.sun_gain / p.vehicle.correction.array_scale

    def initial_state(self, state: RaceState | None, problem: PlanningProblem | None = None) -> InitialState:
        """Where the NLP starts for a measured race state (MODEL.md section 10); the
        parked charge still to come under ``problem``'s car and sun (default: the
        strategist's)."""
        p = problem or self.problem
        g, cal, veh = p.grid, p.calendar, p.vehicle
        if state is None or state.time <= cal.start:
            soc = p.start_soc if state is None else state.soc
            return InitialState(clock_s=0.0, soc=soc, node=0, from_rest=True)
        t = pd.Timestamp(state.time)
        if t.tzinfo is None:
            raise ValueError("race state time must be timezone-aware")
        s = float(np.clip(state.distance_m, 0.0, g.node_m[-1]))
        if g.node_m[-1] - s < SNAP_M:
            raise ValueError("the car has finished: nothing to plan")
        lat, lon = p.route.position_at(s)
        if state.at_stop is not None:
            # Parked at a control stop: the plan starts at its departure, with the charge
            # the sun-facing array will still collect until then.
            j = state.at_stop
            node = g.stop_nodes[j]
            arrival = pd.Timestamp(state.stop_arrival or t)
            depart_clock = cal.clock_at(arrival) + g.stop_duration_s[j]
            depart_clock = max(depart_clock, cal.clock_at(t))
            depart_wall = cal.wall_time(depart_clock)[0]
            gain = (float(parked_stored_energy(p.weather, veh, lat, lon, t, depart_wall, step_s=120.0)[0])
                    if depart_wall > t else 0.0)
            return InitialState(clock_s=depart_clock, soc=self._charged(state.soc, gain, veh), node=node,
                                from_rest=True, stop_done=True)
        clock = cal.clock_at(t)
        k0 = g.segment_at(s)
        distance: float | None = s
        if s - g.node_m[k0] < SNAP_M:
            distance = None
        elif g.node_m[k0 + 1] - s < SNAP_M:
            k0, distance = k0 + 1, None
        served = {k for k in g.stop_nodes[: state.stops_served]}
        # Inside segment k0 the car is past node k0: a control stop there is behind it
        # (else the plan would stop there again, its time and its charge, a night's if the
        # night fell in it, counted twice).
        stop_done = k0 in served or distance is not None
        day = cal.day_index(clock)
        in_window = cal.opens[day] <= t < cal.closes[day]
        if not in_window:
            # Parked overnight (or before the day's start): plan from the next departure,
            # adding what the array collects until then.
            start_wall = cal.wall_time(clock)[0]
            gain = (float(parked_stored_energy(p.weather, veh, lat, lon, t, start_wall, step_s=120.0)[0])
                    if start_wall > t else 0.0)
            return InitialState(clock_s=clock, soc=self._charged(state.soc, gain, veh), node=k0,
                                distance_m=distance, from_rest=True, stop_done=stop_done)
        moving = state.speed_ms > 0.5 and not state.parked
        return InitialState(clock_s=clock, soc=state.soc, node=k0, distance_m=distance,
                            speed_ms=state.speed_ms if moving else None, from_rest=not moving, stop_done=stop_done)

    @staticmethod
    def _charged(soc: float, gain_j: float, vehicle: VehicleConfig) -> float:
        """SoC after a parked charge: a full pack (soc_max) takes no more."""
        bat = vehicle.battery
        return min(soc + gain_j / usable_energy_j(vehicle), max(bat.soc_max, soc))

    # ---------------------------------------------------------------- re-plan
    def replan(self, state: RaceState | None = None, *, max_wall_time_s: float | None = None,
               warm: bool = True, baseline: bool = False, progress=None) -> ReplanResult | None:
        """Plan from ``state`` (None: the race start) to the finish.

        Returns None (with ``last_infeasibility`` set) when even the fastest drive
        breaks a time constraint (a control stop's closing time, the last day's close),
        or, for the race's first plan, when no drive that finishes in time has the
        energy (:func:`energy_infeasibility`): there is nothing to solve. (A re-plan
        during the race plans a recovery instead: the least shortfall.)
        """
        say = progress or (lambda msg: None)
        with self._lock:
            t0 = time.perf_counter()
            # The car and the sun as the telemetry taught them (offset-free MPC): the NLP
            # takes them as parameters, the checks and the nowcast as the problem's.
            learned = None if state is None else state.model
            p, gain = self.believed(learned)
            initial = self.initial_state(state, p)
            self._learn_error(state)
            self.last_infeasibility = time_infeasibility(p, initial)
            if self.last_infeasibility is not None:
                return None
            issued = pd.Timestamp(state.time) if state is not None else p.calendar.start  # the plan's time
            if self._tables is None:
                say(f"building the sun tables ({p.weather.name})" + (" and the NLP" if self._ocp is None else ""))
            rebuilt = self._ensure_ocp()
            tables, ocp = self._built()
            if state is None:
                self.last_infeasibility = energy_infeasibility(p, ocp, initial)
                if self.last_infeasibility is not None:
                    return None
            p, factor = self._believe_sun(p, state, issued, gain, say)
            sol, used_warm = self._solve(p, initial, issued, learned, warm, baseline, max_wall_time_s, say)
            fwd = risk = None
            if self.check and sol.status in ("optimal", "slack"):
                say("check: forward simulation of the plan; its risk under the P10 sun")
                sol, fwd, risk, self._risk = self._checked(p, ocp, sol, initial, issued, max_wall_time_s, say, learned)
            if sol.status in ("optimal", "slack"):
                self._last = sol
            base = self._baseline(initial) if baseline else None
            plan = build_plan(p, tables, ocp, sol, initial, fwd, base, time.perf_counter() - t0,
                              recovery=state is not None)
            plan.risk = risk
            # A robust plan (the floor backed off) is not compared: the constant speed holds
            # the floor itself only, with no confidence.
            robust = risk is not None and risk.confidence > 0
            if base is not None and base.result is not None and plan.status in ("optimal", "check_failed") \
                    and not robust and plan.totals is not None \
                    and base.driving_time_s < plan.totals.driving_time_h * 3600.0 - 1.0:
                # Never behind what a team gets with one speed: follow the constant speed,
                # labelled, and say why (the NLP's plan is kept in the solver block).
                plan = self._baseline_plan(p, tables, ocp, sol, initial, base, plan, time.perf_counter() - t0)
            plan.solver.warm_start, plan.solver.sun_factor, plan.solver.sun_gain = used_warm, factor, gain
            return ReplanResult(plan, sol, initial, used_warm, rebuilt, factor)

    def _believe_sun(self, p: PlanningProblem, state: RaceState | None, issued: pd.Timestamp, gain: float,
                     say) -> tuple[PlanningProblem, float | None]:
        """Set the NLP's sun and car parameters for a re-plan at ``issued``: the learned
        car, the learned gain on the tables' array energy, and the sun the car measured
        lately on top until the day's end (a factor among the NLP's parameters: no new
        tables). Returns the problem as the checks see it and the nowcast's factor."""
        tables, ocp = self._built()
        weather, factor = (p.weather, None) if state is None else nowcast_weather(
            p.weather, state.array_samples, p.route, p.vehicle, p.settings.nowcast_decay_h * 3600.0, state.time,
            until=p.calendar.next_open(issued))
        ocp.sun, ocp.correction = None, p.vehicle.correction
        if weather is not p.weather:
            ocp.sun = sun_scale(weather, tables, p.grid, p.calendar, p.vehicle, issued, gain)
            if ocp.sun is not None:
                say(f"nowcast: {weather.name}")
                p = replace(p, weather=weather)
        if ocp.sun is None and gain != 1.0:
            ocp.sun = SunScale.constant(gain, tables.n_segment_rows)
        return p, factor

    def _solve(self, p: PlanningProblem, initial: InitialState, issued: pd.Timestamp, learned: LearnedModel | None,
               warm: bool, baseline: bool, max_wall_time_s, say) -> tuple[OCPSolution, bool]:
        """The NLP solved from ``initial``: warm from the last solution where there is one
        (a robust loop with the floor backed off at once, the back-off cut from the last
        plan's errors: the next check finds this plan's own), else cold from the last
        plan's speeds or the best constant speed. Returns the solution and whether warm."""
        ocp = self._built()[1]
        if warm and self._last is not None:
            b = self._warm_backoff(initial)
            sol = ocp.replan_warm(initial, self._last, max_wall_time_s=max_wall_time_s, floor_backoff=b)
            if b is not None and sol.status != "optimal":
                sol = ocp.replan_warm(initial, self._last, max_wall_time_s=max_wall_time_s)
            if sol.status in ("optimal", "slack"):
                return sol, True
        guess = self._last.rollout.speed_ms if self._last is not None else None
        if guess is None:
            say("baseline: searching the best constant speed (the cold guess)")
            guess = self._cold_guess(initial, precise=baseline)
        say(f"nlp: solving ({ocp.n_x} variables, {ocp.n_g} constraints)")
        b = self._cold_backoff(p, ocp, guess, initial, issued, learned)
        sol = ocp.solve_race(initial, guess, max_wall_time_s=max_wall_time_s, floor_backoff=b)
        if b is not None and sol.status != "optimal":  # the raised floor cannot be held: the nominal
            sol = ocp.solve_race(initial, guess, max_wall_time_s=max_wall_time_s)
        return sol, False

    def _checked(self, p: PlanningProblem, ocp: RaceOCP, sol: OCPSolution, initial: InitialState,
                 issued: pd.Timestamp, max_wall_time_s, say, learned: LearnedModel | None = None):
        """The solution's forward check and risk; with ``risk_confidence`` set, the
        solution re-solved with the floor backed off to hold with that confidence (half
        the back-off where the whole cannot be held; the nominal where neither can)."""
        s = p.settings
        found = assess(p, sol.rollout, initial, issued, learned)
        summary = dict(confidence=0.0, max_backoff_soc=0.0, nominal_driving_time_h=None)
        if sol.floor_backoff is not None:  # solved with the back-off already (a warm re-plan)
            summary = dict(confidence=s.risk_confidence, max_backoff_soc=float(np.max(sol.floor_backoff)),
                           nominal_driving_time_h=None)
        elif s.risk_confidence > 0 and sol.status == "optimal":
            members = self._members_along(p, sol.rollout.speed_ms, initial, learned)
            b = backoff(found, p.grid.n_segments + 1, s, feedback=self._feedback(found),
                        error_scale=self._error_scale(), sun_shortfall=self._sun_shortfall(members, found))
            nominal_h = remaining_driving_s(ocp, sol.rollout, initial) / 3600.0
            for scale in (1.0, 0.5):
                say(f"risk: the floor raised by up to {scale * b.max():.3f} for {s.risk_confidence:.0%} confidence")
                tight = ocp.tighten(initial, sol, scale * b, max_wall_time_s=max_wall_time_s)
                if tight.status == "optimal":
                    sol, found = tight, assess(p, tight.rollout, initial, issued, learned)
                    summary = dict(confidence=held_with(scale, s.risk_confidence),
                                   max_backoff_soc=float(scale * b.max()), nominal_driving_time_h=nominal_h)
                    break
        fwd = drive_from(p, sol.rollout.speed_ms, initial, p.weather)
        risk = RiskSummary.of(found, error_scale=self._error_scale(), **summary)
        self.member_risk = explain_risk(risk, p, sol.rollout, initial, fwd, found, self.problem.weather,
                                        advise=s.risk_advice)
        self._spread = None
        if self._members() and self.member_risk is not None:
            self._spread = MemberSpread.of(self.member_risk, initial.node, self._sun_bias(learned))
        return sol, fwd, risk, found

    # ---------------------------------------------------------------- a back-off from members
    def _members(self) -> bool:
        """Whether the back-off takes the sun's error from the forecast's members."""
        return self.problem.settings.risk_method == "members" and getattr(self.problem.weather, "n_members", 0) > 0

    @staticmethod
    def _sun_bias(learned: LearnedModel | None) -> float:
        return 1.0 if learned is None else float(learned.sun_bias)

    def _members_along(self, p: PlanningProblem, speeds_ms, initial: InitialState,
                       learned: LearnedModel | None) -> MemberSpread | None:
        """The members about their mean along the speeds ``speeds_ms`` driven from
        ``initial`` (None: the back-off's sun is the error model's)."""
        if not self._members():
            return None
        fwd = drive_from(p, speeds_ms, initial, p.weather)
        return MemberSpread.of(member_risk(p, fwd, initial, self.problem.weather), initial.node,
                               self._sun_bias(learned))

    def _sun_shortfall(self, spread: MemberSpread | None, risk: PlanRisk):
        """The back-off's sun from ``spread`` for a plan whose risk is ``risk`` (both from
        the same start node), at ``risk_confidence`` of the members; None: the error model's."""
        if spread is None:
            return None
        if spread.node0 != risk.node0 or spread.node_dev_soc.shape[1] != len(risk.sigma_soc):
            raise ValueError(f"the members' spread (from node {spread.node0}) is not of the plan's risk "
                             f"(from node {risk.node0})")
        share = self.problem.settings.risk_confidence
        return lambda first, k: spread.shortfall(first, k, share)

    def _learn_error(self, state: RaceState | None) -> None:
        """The calibration's innovation of the last plan: its SoC error at the car's
        checkpoints on it (one each ``risk_calibration_step_km``) and where the car is now
        if the plan says something sharp there (driving, or just arrived at a control
        stop; a car camped overnight has the night's charge half in)."""
        last, risk, cal = self._last, self._risk, self.calibration
        if state is None or last is None or risk is None or cal is None or self.problem.settings.risk_confidence <= 0:
            return
        g, r = self.problem.grid, last.rollout
        points = [self._on_plan(d, q, r) for t, d, q in state.checkpoints if t > self._calibrated_until_s]
        if state.at_stop is not None:
            # On arrival only: the stop's charge (or a night camped there) is not in the
            # plan's arrival SoC.
            just_arrived = state.stop_arrival is not None and (
                pd.Timestamp(state.time) - pd.Timestamp(state.stop_arrival)).total_seconds() <= ARRIVAL_WINDOW_S
            if just_arrived:
                node = int(g.stop_nodes[state.at_stop])
                points.append((float(node), float(state.soc) - float(r.soc[node])))
        elif not (state.parked or state.speed_ms <= 0.5 or state.distance_m is None):
            points.append(self._on_plan(state.distance_m, state.soc, r))
        cal.observe_plan(risk, points)
        self._calibrated_until_s = pd.Timestamp(state.time).timestamp()

    def _on_plan(self, distance_m: float, soc: float, rollout) -> tuple[float, float]:
        """(fractional grid node, measured less planned SoC) of the car at ``distance_m``
        with ``soc`` on the plan ``rollout``."""
        g = self.problem.grid
        s = float(np.clip(distance_m, 0.0, g.node_m[-1]))
        k = g.segment_at(s)
        frac = (s - g.node_m[k]) / max(g.node_m[k + 1] - g.node_m[k], 1e-9)
        predicted = float(rollout.soc_departure[k] + frac * (rollout.soc[k + 1] - rollout.soc_departure[k]))
        return k + frac, float(soc) - predicted

    def _error_scale(self) -> float:
        return 1.0 if self.calibration is None else self.calibration.scale

    def _feedback(self, risk: PlanRisk) -> Feedback | None:
        """What the loop's schedule does about an error on the plan ``risk`` is of."""
        if self.policy is None:
            return None
        return self.policy.feedback(self.problem.grid, risk.clock_s, risk.node0)

    def _cold_backoff(self, p: PlanningProblem, ocp: RaceOCP, guess, initial: InitialState,
                      issued: pd.Timestamp, learned: LearnedModel | None = None) -> np.ndarray | None:
        """The back-off for a cold solve on ``p`` (its weather the solve's, a nowcast's
        included), cut from the errors of its guess (the speeds it starts from drive
        through the same sun and wind as the plan it finds); None: no robust loop."""
        if p.settings.risk_confidence <= 0:
            return None
        speeds = np.minimum(p.grid.node_limit_ms, 60 / 3.6) if guess is None else guess
        found = assess(p, ocp.rollout_speeds(speeds, initial), initial, issued, learned)
        members = self._members_along(p, speeds, initial, learned)
        return backoff(found, p.grid.n_segments + 1, p.settings, feedback=self._feedback(found),
                       error_scale=self._error_scale(), sun_shortfall=self._sun_shortfall(members, found))

    def _warm_backoff(self, initial: InitialState) -> np.ndarray | None:
        """The back-off for a warm re-plan from ``initial``, from the last plan's risk
        (None: no robust loop, or no risk to cut it from)."""
        s, last = self.problem.settings, self._risk
        if (s.risk_confidence <= 0 or last is None or last.clock_s is None
                or not last.node0 <= initial.node < last.node0 + len(last.clock_s)):
            return None
        return backoff(last, self.problem.grid.n_segments + 1, s, start_node=initial.node,
                       feedback=self._feedback(last), error_scale=self._error_scale(),
                       sun_shortfall=self._sun_shortfall(self._spread, last) if self._members() else None)

    def _baseline_plan(self, p, tables, ocp, sol: OCPSolution, initial: InitialState, base, nlp_plan: Plan,
                       wall_s: float) -> Plan:
        """The constant-speed baseline as a Plan (status ``baseline``), when the NLP's own
        plan is slower: its nodes from the NLP's equations of that speed profile, its
        forward check the baseline's own simulation."""
        assert nlp_plan.totals is not None  # (the NLP's plan has totals: it was compared with the baseline's)
        v = np.minimum(p.grid.node_limit_ms, base.cruise_speed_ms)
        rollout = ocp.rollout_speeds(v, initial)
        as_solution = replace(sol, status="baseline", rollout=rollout, x=ocp.pack(rollout))
        plan = build_plan(p, tables, ocp, as_solution, initial, base.result, base, wall_s)
        why = ("NLP's plan failed its forward check" if nlp_plan.status == "check_failed"
               else "NLP converged to a local optimum that the constant speed beats")
        plan.status = "baseline"
        plan.message = (f"following the best constant speed, {base.cruise_speed_ms * 3.6:.1f} km/h "
                        f"({base.driving_time_s / 3600:.2f} h of driving): the NLP's plan took "
                        f"{nlp_plan.totals.driving_time_h:.2f} h ({why}"
                        + (f": {nlp_plan.message}" if nlp_plan.message else "") + ")")
        plan.solver.nlp_driving_time_h, plan.solver.nlp_status = nlp_plan.totals.driving_time_h, nlp_plan.status
        return plan

    def _cold_guess(self, initial: InitialState, precise: bool) -> np.ndarray | None:
        """Speeds to start a cold solve from: the best constant speed, to 2 km/h, driven
        through the NLP's own equations (:meth:`RaceOCP.rollout_speeds`: milliseconds a
        speed, where a forward simulation takes a third of a second), or the baseline
        itself where it is wanted anyway (``precise``)."""
        p = self.problem
        if precise:
            base = self._baseline(initial)
            if base is not None and base.result is not None:
                return np.minimum(p.grid.node_limit_ms, base.cruise_speed_ms)
        limit, soc_min, ocp = p.grid.node_limit_ms, p.vehicle.battery.soc_min, self._built()[1]

        def ok(v_kmh: float) -> bool:
            r = ocp.rollout_speeds(np.minimum(limit, v_kmh / 3.6), initial)
            return bool(r.soc[initial.node:].min() >= soc_min and r.clock_s[-1] <= p.calendar.total_s)

        v = highest_speed_kmh(ok, p.vehicle.body.max_speed_kmh, tol_kmh=2.0)
        return None if v is None else np.minimum(limit, v / 3.6)

    def _baseline(self, initial: InitialState):
        if initial.node != 0:
            return None
        p = self.problem
        # The search (seconds of forward simulations) runs once per race to compare with:
        # a new forecast or another SoC at the start is another race.
        of = self._baseline_of
        if of is None or of[0] is not p.weather or of[1] != initial.soc:
            self.baseline = constant_speed_baseline(p.route, p.grid, p.calendar, p.weather, p.vehicle,
                                                    start_soc=initial.soc, final_step_m=p.settings.forward_step_m)
            self._baseline_of = (p.weather, initial.soc)
        return self.baseline


def plan_race(event: EventConfig, vehicle: VehicleConfig, route: Route, weather: Weather | None = None,
              settings: PlannerSettings | None = None, *, baseline: bool = True, check: bool = True,
              progress: Progress | None = None) -> Plan:
    """Plan the whole race from the start, on the given inputs: the first plan of the
    MPC loop (:class:`strategist.controller.mpc.Strategist`), with the constant-speed baseline."""
    say = progress or (lambda msg: None)
    t0 = time.perf_counter()
    strategist = Strategist(event, vehicle, route, weather, settings, check=check)
    say(f"grid: {strategist.problem.grid.n_segments} segments of about {strategist.problem.settings.step_km:g} km")
    res = strategist.replan(baseline=baseline, progress=say)
    if res is None:
        return plan_without_solution(strategist.problem, strategist.last_infeasibility or "",  # (set: why no plan)
                                     time.perf_counter() - t0)
    return res.plan
