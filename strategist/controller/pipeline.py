"""From a solution to a checked Plan: the planning pipeline.

``build_plan`` turns a solution and its checks into the Plan value object (the problem
it solves: :mod:`strategist.model.problem`). The MPC loop of :mod:`strategist.controller.mpc`
(and its ``plan_race``, the whole race's first plan) builds the tables and the NLP,
solves it, checks it by forward simulation and compares it with the best constant speed.
"""

from __future__ import annotations

from typing import Callable

import numpy as np
import pandas as pd

from strategist.model.problem import PlanningProblem
from strategist.model.tables import EnvironmentTables
from strategist.model.vehicle import usable_energy_j
from strategist.nlp.ocp import InitialState, OCPSolution, RaceOCP
from strategist.plan import (
    BaselineSummary,
    CampPlan,
    ControlStopPlan,
    ForwardCheck,
    Plan,
    PlanNodes,
    PlanSegments,
    PlanStart,
    PlanTotals,
    SolverStats,
)
from strategist.simulator.forward import BaselineResult, ForwardResult, highest_speed_kmh, simulate_profile

__all__ = ["build_plan", "drive_from", "plan_without_solution", "time_infeasibility", "energy_infeasibility",
           "remaining_driving_s", "FORWARD_CLOCK_TOL_PCT",
           "FORWARD_SOC_TOL", "FORWARD_MIN_SOC_TOL"]

FORWARD_CLOCK_TOL_PCT = 0.5
FORWARD_SOC_TOL = 0.02
FORWARD_MIN_SOC_TOL = 0.01
"""The forward simulation's lowest SoC may lie at most this far below soc_min (it sees
every 100 m; the NLP's bounds hold at the nodes)."""

Progress = Callable[[str], None]


def time_infeasibility(problem: PlanningProblem, initial: InitialState) -> str | None:
    """Why even the fastest drive (at every limit, stops included) breaks a time
    constraint; None if it does not."""
    g = problem.grid
    k0 = initial.node
    v = g.seg_limit_ms[k0:]
    fastest = initial.clock_s + np.concatenate([[0.0],
                                                np.cumsum(g.seg_length_m[k0:] / v + g.stop_duration_at_node_s[k0:-1])])
    cal = problem.calendar
    for j, node in enumerate(g.stop_nodes):
        if node >= k0 and fastest[node - k0] > problem.stop_close_clock_s[j]:
            return (f"control stop {g.stop_names[j]!r} (km {g.node_m[node] / 1000:.0f}) closes at "
                    f"{cal.wall_time(problem.stop_close_clock_s[j], arrival=True)[0]:%a %d %b %H:%M}, but even at the "
                    f"speed limits the car arrives at "
                    f"{cal.wall_time(fastest[node - k0], arrival=True)[0]:%a %d %b %H:%M}")
    if fastest[-1] > cal.total_s:
        return (f"the finish needs {(fastest[-1] - initial.clock_s) / 3600:.1f} h of race clock even at the speed "
                f"limits, but only {(cal.total_s - initial.clock_s) / 3600:.1f} h of driving windows remain")
    return None


def energy_infeasibility(problem: PlanningProblem, ocp: RaceOCP, initial: InitialState) -> str | None:
    """Why no plan can reach the finish in time on the energy there is; None if one may.

    The slowest constant speed that still finishes by the last day's close is (nearly)
    the least energy any plan of that time needs: the drive's power is convex in the
    speed, and the sun collected hardly depends on how the day is driven. When even it
    ends ``settings.refuse_shortfall_soc`` below the floor, the race cannot finish; the
    reason names the driving time the energy allows against the time the windows give.
    Each trial speed runs through the NLP's own equations (milliseconds)."""
    g, cal, s = problem.grid, problem.calendar, problem.settings
    soc_min, k0, v_max = problem.vehicle.battery.soc_min, initial.node, problem.vehicle.body.max_speed_kmh

    def rollout(v_kmh: float):
        return ocp.rollout_speeds(np.minimum(g.node_limit_ms, v_kmh / 3.6), initial)

    def in_time(v_kmh: float) -> bool:
        return bool(rollout(v_kmh).clock_s[-1] <= cal.total_s)

    if not in_time(v_max):
        return None  # the time check's to say (speed limits, stops)
    lo, hi = 1.0, v_max  # bisection for the slowest speed in time (the clock falls with the speed)
    while hi - lo > 0.5:
        mid = 0.5 * (lo + hi)
        lo, hi = (lo, mid) if in_time(mid) else (mid, hi)
    r = rollout(hi)
    shortfall = soc_min - float(np.min(r.soc[k0:]))
    if shortfall < s.refuse_shortfall_soc:
        return None
    available_h = (cal.total_s - initial.clock_s) / 3600.0
    where_km = g.node_m[k0 + int(np.flatnonzero(r.soc[k0:] < soc_min)[0])] / 1000.0
    short_kwh = shortfall * usable_energy_j(problem.vehicle) / 3.6e6

    def holds_while_open(v_kmh: float) -> bool:
        """The floor holds on every node the speed reaches before the last close."""
        ro = rollout(v_kmh)
        return bool(np.all(ro.soc[k0:][ro.clock_s[k0:] <= cal.total_s] >= soc_min))

    v_energy = highest_speed_kmh(holds_while_open, v_max, tol_kmh=1.0)
    rest_km = (g.node_m[-1] - g.node_m[k0]) / 1000.0
    needs = ("the energy does not allow even 20 km/h" if v_energy is None else
             f"at the fastest constant speed the energy allows, about {v_energy:.0f} km/h, the {rest_km:.0f} km left "
             f"need {(rollout(v_energy).clock_s[-1] - initial.clock_s) / 3600.0:.1f} h of driving (stops included)")
    return (f"the finish cannot be reached on the energy there is: {available_h:.1f} h of driving windows remain "
            f"(to the close on {cal.wall_time(cal.total_s, arrival=True)[0]:%a %d %b %H:%M}), which needs at least "
            f"{hi:.0f} km/h on average, and that drive runs below the floor {soc_min:g} from km {where_km:.0f}, "
            f"{short_kwh:.1f} kWh short at its lowest; {needs}")


def _violations(problem: PlanningProblem, sol: OCPSolution, tol: float) -> str:
    """Where the plan breaks the SoC bounds: 'SoC below minimum 0.15 from km A to B
    (by x at km C)'."""
    g, bat = problem.grid, problem.vehicle.battery
    km = g.node_m / 1000.0
    parts = []
    for amount, bound, word in ((sol.violation_lo, bat.soc_min, "below minimum"),
                                (sol.violation_hi, bat.soc_max, "above maximum")):
        assert amount is not None  # (every solve sets them)
        used = np.nonzero(amount > tol)[0]
        if used.size == 0:
            continue
        runs = np.split(used, np.nonzero(np.diff(used) > 1)[0] + 1)
        for r in runs[:4]:
            worst = r[np.argmax(amount[r])]
            parts.append(f"SoC {word} {bound:.2f} from km {km[r[0]]:.0f} to {km[r[-1]]:.0f} "
                         f"(by {amount[worst]:.3f} at km {km[worst]:.0f})")
        if len(runs) > 4:
            parts.append(f"and {len(runs) - 4} more stretches")
    return "; ".join(parts) or "the SoC bounds (no single stretch stands out)"


def _status_message(problem: PlanningProblem, sol: OCPSolution, recovery: bool = False) -> tuple[str, str]:
    if sol.status in ("optimal", "baseline"):
        return sol.status, ""
    if sol.status == "slack" and recovery:
        return "recovery", ("no plan keeps the SoC floor from here: these speeds minimise the shortfall ("
                            + _violations(problem, sol, problem.settings.slack_tolerance) + ")")
    if sol.status == "slack":
        return "infeasible", ("no plan keeps the SoC bounds: "
                              + _violations(problem, sol, problem.settings.slack_tolerance))
    if sol.status == "infeasible":
        return "infeasible", ("no plan keeps the SoC bounds; closest IPOPT got: "
                              + _violations(problem, sol, problem.settings.slack_tolerance))
    if sol.status == "iteration_limit":
        return "iteration_limit", f"IPOPT stopped after {sol.iterations} iterations ({sol.return_status})"
    return "error", f"IPOPT failed: {sol.return_status}"


def _iso(ts) -> str:
    """ISO 8601 with the event's offset, to the second."""
    return ts.round("s").isoformat()


def _iso_all(times: pd.DatetimeIndex) -> list[str]:
    """:func:`_iso` of every instant, through Python's datetimes (a pandas timestamp per
    node was a third of assembling a plan)."""
    return [t.isoformat() for t in times.round("s").to_pydatetime()]


def remaining_driving_s(ocp: RaceOCP, rollout, initial: InitialState) -> float:
    """Driving time of a rollout from ``initial`` to the finish, s: its race clock less
    the control-stop time still ahead."""
    k0 = initial.node
    return float(rollout.clock_s[-1] - rollout.clock_s[k0] - ocp.setup(initial).dur[k0:].sum())


def _place_km(problem: PlanningProblem, initial: InitialState) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(km, lat, lon) of the grid's nodes, the start node where the car is (inside its
    segment, where the plan starts part way along it)."""
    g = problem.grid
    km, lat, lon = g.node_m / 1000.0, g.node_lat.copy(), g.node_lon.copy()
    if initial.distance_m is not None:
        km = km.copy()
        km[initial.node] = initial.distance_m / 1000.0
        lat[initial.node], lon[initial.node] = problem.route.position_at(initial.distance_m)
    return km, lat, lon


def _nodes_and_segments(problem: PlanningProblem, r, k0: int, km, lat, lon) -> tuple[PlanNodes, PlanSegments]:
    g, cal = problem.grid, problem.calendar
    sl = slice(k0, None)
    seg_p = lambda a: np.concatenate([a, a[-1:]])  # noqa: E731 (segment value at its start node)
    nodes = PlanNodes(
        distance_km=km[sl], lat=lat[sl], lon=lon[sl], speed_kmh=r.speed_ms[sl] * 3.6,
        speed_limit_kmh=g.node_limit_ms[sl] * 3.6, soc=r.soc[sl], race_clock_h=r.clock_s[sl] / 3600.0,
        wall_time=_iso_all(cal.wall_time(r.clock_s, arrival=True)[sl]), solar_power_w=seg_p(r.solar_power_w)[sl],
        battery_power_w=seg_p(r.battery_power_w)[sl])
    vbar = 0.5 * (r.speed_ms[:-1] + r.speed_ms[1:])
    segments = PlanSegments(
        start_km=km[:-1][sl], end_km=km[1:][sl], mean_speed_kmh=vbar[sl] * 3.6,
        speed_limit_kmh=g.seg_limit_ms[sl] * 3.6, slope_pct=g.seg_slope[sl] * 100.0,
        solar_power_w=r.solar_power_w[sl], battery_power_w=r.battery_power_w[sl],
        motor_power_w=r.motor_power_w[sl], wind_along_ms=r.wind_along_ms[sl])
    return nodes, segments


def _control_stops(problem: PlanningProblem, r, initial: InitialState, km) -> list[ControlStopPlan]:
    """The control stops still ahead: arrival, departure, SoC and the charge collected."""
    g, cal, k0 = problem.grid, problem.calendar, initial.node
    stops = []
    for j, node in enumerate(g.stop_nodes):
        if node < k0 or (node == k0 and initial.stop_done):
            continue
        close = problem.stop_close_clock_s[j]
        stops.append(ControlStopPlan(
            name=g.stop_names[j], km=float(km[node]), arrival=_iso(cal.wall_time(r.clock_s[node], arrival=True)[0]),
            departure=_iso(cal.wall_time(r.clock_s[node] + g.stop_duration_s[j])[0]), soc_arrival=float(r.soc[node]),
            soc_departure=float(r.soc_departure[node]) if node < g.n_segments else float(r.soc[node]),
            energy_kwh=float(r.stop_energy_j[j]) / 3.6e6,
            closes=_iso(cal.wall_time(close, arrival=True)[0]) if np.isfinite(close) else None))
    return stops


def _totals(problem: PlanningProblem, ocp: RaceOCP, r, initial: InitialState, km, camps: list[CampPlan]) -> PlanTotals:
    g, cal, veh, k0 = problem.grid, problem.calendar, problem.vehicle, initial.node
    sl = slice(k0, None)
    vbar = 0.5 * (r.speed_ms[:-1] + r.speed_ms[1:])
    dt = np.diff(km) * 1000.0 / np.maximum(vbar, 1e-9)
    race_clock = float(r.clock_s[-1])
    driving = remaining_driving_s(ocp, r, initial)
    dist = km[-1] - km[k0]
    i_min = k0 + int(np.argmin(r.soc[sl]))
    return PlanTotals(
        distance_km=float(dist), driving_time_h=driving / 3600.0, race_clock_h=race_clock / 3600.0,
        finish_time=_iso(cal.wall_time(race_clock, arrival=True)[0]),
        average_speed_kmh=float(dist / (driving / 3600.0)) if driving > 0 else None,
        min_soc=float(r.soc[i_min]), min_soc_km=float(km[i_min]), final_soc=float(r.soc[-1]),
        max_soc=float(max(r.soc[sl].max(), r.soc_departure[k0:].max(initial=0.0))),
        soc_min_bound=veh.battery.soc_min, soc_max_bound=veh.battery.soc_max,
        energy_solar_driving_j=float(np.sum(r.solar_power_w[sl] * dt[sl])),
        energy_solar_stops_j=float(sum(r.stop_energy_j[j] for j, n in enumerate(g.stop_nodes) if n >= k0)),
        energy_solar_nights_j=float(sum(c.energy_kwh for c in camps) * 3.6e6),
        energy_motor_j=float(np.sum(r.motor_power_w[sl] * dt[sl])),
        energy_battery_out_j=float(np.sum(np.maximum(r.battery_power_w[sl], 0.0) * dt[sl])),
        energy_battery_in_j=float(np.sum(np.maximum(-r.battery_power_w[sl], 0.0) * dt[sl])),
        energy_curtailed_j=float(np.sum(r.spill[k0:]) * usable_energy_j(veh)),
        curtailed_by_day_j=_spill_by_day(problem, r, k0))


def drive_from(problem: PlanningProblem, speeds_ms, initial: InitialState, weather,
               step_m: float | None = None) -> ForwardResult:
    """The speeds at the grid's nodes driven forward from ``initial`` under ``weather``, in
    ``step_m`` steps (default: the plan's check's, ``forward_step_m``)."""
    p = problem
    return simulate_profile(p.route, p.grid, p.calendar, weather, p.vehicle, speeds_ms, start_node=initial.node,
                            start_clock_s=initial.clock_s, start_soc=initial.soc, from_rest=initial.from_rest,
                            step_m=p.settings.forward_step_m if step_m is None else step_m,
                            start_distance_m=initial.distance_m, stop_done=initial.stop_done)


def forward_check(problem: PlanningProblem, r, initial: InitialState, km, totals: PlanTotals,
                  fwd: ForwardResult) -> ForwardCheck:
    """The plan against its forward simulation: the finish clock within
    FORWARD_CLOCK_TOL_PCT, the SoC at every node within FORWARD_SOC_TOL, the simulated
    car's lowest SoC at most FORWARD_MIN_SOC_TOL below the floor."""
    veh, k0 = problem.vehicle, initial.node
    sl = slice(k0, None)
    race_clock = float(r.clock_s[-1])
    soc_err = np.abs(fwd.node_soc - r.soc[sl])
    worst = int(np.argmax(soc_err))
    check = ForwardCheck(
        step_m=problem.settings.forward_step_m, finish_clock_h=fwd.finish_clock_s / 3600.0,
        clock_error_pct=100.0 * abs(fwd.finish_clock_s - race_clock) / (race_clock - r.clock_s[k0]),
        max_soc_error=float(soc_err[worst]), max_soc_error_km=float(km[sl][worst]), min_soc=fwd.min_soc,
        final_soc=float(fwd.soc[-1]), curtailed_j=fwd.curtailed_j, power_limit_exceeded_m=fwd.power_limit_exceeded_m,
        battery_limited_m=fwd.battery_limited_m,
        curtailed_by_day_j=_energy_by_date(problem, fwd.curtailed_clock_s, fwd.curtailed_event_j),
        curtailed_error_pct=(100.0 * abs(totals.energy_curtailed_j - fwd.curtailed_j) / fwd.curtailed_j
                             if fwd.curtailed_j > 1e4 else None))
    if check.clock_error_pct > FORWARD_CLOCK_TOL_PCT:
        check.failures.append(f"finish clock {check.clock_error_pct:.2f} % off (allowed {FORWARD_CLOCK_TOL_PCT} %)")
    if check.max_soc_error > FORWARD_SOC_TOL:
        check.failures.append(f"SoC {check.max_soc_error:.3f} off at km {check.max_soc_error_km:.0f} "
                              f"(allowed {FORWARD_SOC_TOL})")
    if fwd.min_soc < veh.battery.soc_min - FORWARD_MIN_SOC_TOL:
        i = int(np.argmin(fwd.soc))
        check.failures.append(f"the simulated car goes down to SoC {fwd.min_soc:.3f} at km "
                              f"{fwd.distance_m[i] / 1000:.0f} (minimum {veh.battery.soc_min:.2f}, allowed "
                              f"{FORWARD_MIN_SOC_TOL} below)")
    check.passed = not check.failures
    return check


def build_plan(problem: PlanningProblem, tables: EnvironmentTables, ocp: RaceOCP, sol: OCPSolution,
               initial: InitialState, fwd: ForwardResult | None, base: BaselineResult | None,
               wall_s: float, recovery: bool = False) -> Plan:
    """Assemble the Plan value object from a solution and its checks. ``recovery``: the
    plan starts from a measured state, so one that cannot keep the SoC bounds is the
    recovery (status ``recovery``: the least shortfall), not merely ``infeasible``."""
    cal, veh, r, k0 = problem.calendar, problem.vehicle, sol.rollout, initial.node
    km, lat, lon = _place_km(problem, initial)
    status, message = _status_message(problem, sol, recovery)
    nodes, segments = _nodes_and_segments(problem, r, k0, km, lat, lon)
    camps = _camps(problem, tables, ocp.night_energy_j(), r, k0)
    totals = _totals(problem, ocp, r, initial, km, camps)
    solver = SolverStats(iterations=sol.iterations, solve_time_s=sol.solve_time_s, build_time_s=ocp.build_time_s,
                         return_status=sol.return_status, max_slack=sol.max_slack, objective=sol.objective,
                         planning_time_s=wall_s, variables=ocp.n_x, constraints=ocp.n_g)
    check = None if fwd is None else forward_check(problem, r, initial, km, totals, fwd)
    if check is not None and check.failures and status == "optimal":
        # The solver's optimum is not what the car would do: never report it as optimal.
        status = "check_failed"
        message = "the forward simulation disagrees with the plan: " + "; ".join(check.failures)
    bl = None
    if base is not None:
        found = base.result is not None
        bl = BaselineSummary(cruise_speed_kmh=base.cruise_speed_ms * 3.6 if found else None,
                             driving_time_h=base.driving_time_s / 3600.0 if found else None,
                             min_soc=base.result.min_soc if base.result is not None else None)
    start = PlanStart(race_clock_h=float(r.clock_s[k0]) / 3600.0, soc=float(r.soc[k0]), km=float(km[k0]),
                      speed_kmh=None if initial.speed_ms is None else initial.speed_ms * 3.6,
                      time=_iso(cal.wall_time(r.clock_s[k0])[0]))
    return Plan(status=status, message=message, event=problem.event.name, vehicle=veh.name, route=problem.route.name,
                weather=problem.weather.name, timezone=cal.timezone, step_km=problem.settings.step_km, start=start,
                nodes=nodes, segments=segments, control_stops=_control_stops(problem, r, initial, km), camps=camps,
                totals=totals, solver=solver, forward_check=check, baseline=bl)


def _energy_by_date(problem: PlanningProblem, clock_s, energy_j, floor_j: float = 0.0) -> dict[str, float]:
    """Energies summed per local date of their race clocks (a night's to the morning
    after), J; entries of ``floor_j`` or less left out."""
    out: dict[str, float] = {}
    clock_s, energy_j = np.asarray(clock_s, dtype=float), np.asarray(energy_j, dtype=float)
    if len(clock_s):
        for w, v in zip(problem.calendar.wall_time(clock_s), energy_j):
            if v > floor_j:
                out[w.date().isoformat()] = out.get(w.date().isoformat(), 0.0) + float(v)
    return out


def _spill_by_day(problem: PlanningProblem, r, k0: int) -> dict[str, float]:
    """The plan's curtailed (spilled) energy per local date, J: what a full pack could not
    take (overnight and stop charge, the array's surplus), at the clock of the node the
    car leaves when it spills; the softplus's sub-joule trickle left out."""
    return _energy_by_date(problem, r.clock_s[k0:-1], r.spill[k0:] * usable_energy_j(problem.vehicle), floor_j=1.0)


def _camps(problem: PlanningProblem, tables: EnvironmentTables, night_energy_j: np.ndarray, r,
           k0: int) -> list[CampPlan]:
    """Where each driving day ends in the plan, and the SoC there and next morning
    (``night_energy_j``: per table row and night, the plan's, :meth:`RaceOCP.night_energy_j`)."""
    g, cal = problem.grid, problem.calendar
    t = r.clock_s
    out = []
    for j, night in enumerate(cal.nights()):
        T = night.clock_s
        if not t[k0] < T < t[-1]:
            continue
        # The segment (or control stop) during which the clock reaches T.
        k = int(np.searchsorted(t, T, side="right")) - 1
        dep = t[k] + g.stop_duration_at_node_s[k]
        if T < dep:  # the night falls inside a control stop at node k
            s_camp, soc_eve = g.node_m[k], r.soc[k]
            e = night_energy_j[tables.stop_row(g.stop_nodes.index(k)), j]
        else:
            frac = (T - dep) / (t[k + 1] - dep)
            s_camp = g.node_m[k] + frac * (g.node_m[k + 1] - g.node_m[k])
            # The SoC the car leaves node k with, less the segment's drive before the camp.
            drain = r.battery_power_w[k] * (t[k + 1] - dep) / usable_energy_j(problem.vehicle)
            soc_eve = r.soc_departure[k] - frac * drain
            e = night_energy_j[k, j]
        lat, lon = problem.route.position_at(s_camp)
        out.append(CampPlan(day=night.day + 1, date=night.start.date().isoformat(), km=float(s_camp / 1000.0),
                            lat=float(lat), lon=float(lon), soc=float(soc_eve),
                            soc_morning=float(min(soc_eve + e / usable_energy_j(problem.vehicle),
                                                  max(problem.vehicle.battery.soc_max, soc_eve))),
                            energy_kwh=float(e) / 3.6e6))
    return out


def plan_without_solution(problem: PlanningProblem, message: str, wall_s: float) -> Plan:
    """An infeasible plan with nothing solved: no nodes, the reason."""
    return Plan(status="infeasible", message=message, event=problem.event.name, vehicle=problem.vehicle.name,
                route=problem.route.name, weather=problem.weather.name, timezone=problem.calendar.timezone,
                step_km=problem.settings.step_km, start=PlanStart(race_clock_h=0.0, soc=problem.start_soc, km=0.0),
                nodes=PlanNodes.empty(), segments=PlanSegments.empty(), control_stops=[], camps=[], totals=None,
                solver=SolverStats(planning_time_s=wall_s))
