"""Forward simulation of a speed profile, and the constant-speed baseline.

The independent check of a plan (issue: "a plan must agree with it"): drive the planned
speed profile in steps of ``step_m`` (100 m by default) through the same physics
(:mod:`strategist.model.vehicle`, :mod:`strategist.model.solar`) but none of the NLP's devices: the
route's own elevation at every step, the sun from pvlib at every step's place and time
(no tables), the car parked at the exact place where each driving day ends with the
night's charge computed there, control-stop charge integrated minute by minute, the
battery's resistance switched exactly, and charge curtailed when the pack is full.

A car's measured tables enter through the same functions as in the NLP: C_r and the
drive-loss map at each step's speed, the drag area at its apparent wind's yaw, the regen
cap exactly (the NLP's is smoothed), and R and V_oc at the SoC of each step. The SoC
depends on the battery's losses and they on the SoC, so with a battery table the drive
is integrated twice, the second time with the first pass's SoC (a fixed point: the
losses change by far less than a percent from one pass to the next).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import pandas as pd

from strategist.config import VehicleConfig
from strategist.model.racetime import RaceCalendar
from strategist.model.route import PlanningGrid, Route
from strategist.model.solar import array_power_driving, parked_stored_energy_spans, sky_at
from strategist.model.vehicle import (
    air_density,
    auxiliary_power_w,
    battery_internal_power,
    drag_force,
    drive_power,
    grade_accel,
    max_battery_output_w,
    rolling_accel,
    usable_energy_j,
)
from strategist.model.weather import Weather, crosswind, tailwind, wind_components

__all__ = ["ForwardResult", "simulate_profile", "constant_speed_baseline", "highest_speed_kmh", "BaselineResult",
           "POWER_TERMS", "power_frame"]

POWER_TERMS = {
    "aero_w": "aerodynamic drag power, F_drag v (positive: against the car)",
    "rolling_w": "rolling resistance power, C_r(v) m g cos(theta) v",
    "gravity_w": "climbing power, m g sin(theta) v (negative downhill)",
    "kinetic_w": "rate of change of kinetic energy, m a v",
    "wheel_w": "mechanical power at the wheel (the sum of the four above)",
    "motor_loss_w": "motor and controller losses (electrical less wheel less standing load; regen's too)",
    "standing_load_w": "standing electrical load (motor.auxiliary_power_w)",
    "motor_w": "electrical power of the motor and load (negative: regen)",
    "array_w": "array power",
    "battery_loss_w": "battery resistive losses (internal less terminal power)",
    "battery_w": "battery internal power (positive: discharging)",
    "curtailed_j": "array energy spilled by a full pack at the step's start (a stop's or camp's included), J",
}
"""The columns of :attr:`ForwardResult.power_terms`."""


@dataclass(frozen=True)
class Camp:
    day: int
    distance_m: float
    lat: float
    lon: float
    soc_evening: float
    soc_morning: float
    energy_j: float
    point: int = 0
    """Fine point at which the night's charge is applied (the first one after the camp,
    or the control stop's point if the night falls inside a stop)."""
    in_stop: bool = False


@dataclass(frozen=True)
class StopVisit:
    name: str
    distance_m: float
    arrival_clock_s: float
    departure_clock_s: float
    soc_arrival: float
    soc_departure: float
    energy_j: float
    point: int = 0


@dataclass(frozen=True)
class ForwardResult:
    """A simulated drive: fine-step arrays and what happened at nodes, stops and camps."""

    distance_m: np.ndarray
    clock_s: np.ndarray
    """Race clock on reaching each fine point (a stop's time is added after its point)."""
    soc: np.ndarray
    speed_ms: np.ndarray
    solar_power_w: np.ndarray
    """Per fine step (length n - 1)."""
    battery_power_w: np.ndarray
    node_clock_s: np.ndarray
    node_soc: np.ndarray
    finished: bool
    finish_clock_s: float
    driving_time_s: float
    stops: tuple[StopVisit, ...]
    camps: tuple[Camp, ...]
    curtailed_j: float
    power_limit_exceeded_m: float
    """Distance over which the profile needed more than the motor's peak power, m."""
    battery_limited_m: float = 0.0
    """Distance driven slower than the profile because the pack could not deliver the
    power it needed (:func:`strategist.model.vehicle.max_battery_output_w`), m."""
    battery_limited: np.ndarray | None = None
    """Per fine step (length n - 1): True where the pack limited the speed."""
    step_speed_ms: np.ndarray | None = None
    """Per fine step: the mean speed actually driven (the profile's, or the limited one)."""
    curtailed_clock_s: np.ndarray = field(default_factory=lambda: np.zeros(0))
    """Race clock of each curtailment (a full pack spilling), with ..."""
    curtailed_event_j: np.ndarray = field(default_factory=lambda: np.zeros(0))
    """... the energy spilled there, J."""
    ran_flat_m: float | None = None
    """Where the pack ran empty (SoC 0), m: the car stops there and does not finish (the
    SoC arrays carry on below 0, the deficit of the profile). None if it never did."""
    power_terms: dict[str, np.ndarray] | None = None
    """Per fine step (length n - 1), W unless named _j: every term of the power balance
    (:data:`POWER_TERMS`), for ``strategist plan --export-power``."""
    wind_along_ms: np.ndarray | None = None
    """Per fine step: the wind along the track (positive: tailwind), m/s."""

    @property
    def min_soc(self) -> float:
        return float(np.min(self.soc))


def _fine_points(start_m: float, end_m: float, step_m: float, must: np.ndarray) -> np.ndarray:
    n = max(1, int(np.ceil((end_m - start_m) / step_m)))
    pts = np.linspace(start_m, end_m, n + 1)
    must = must[(must >= start_m) & (must <= end_m)]
    return np.unique(np.concatenate([pts, must]))


def simulate_profile(route: Route, grid: PlanningGrid, calendar: RaceCalendar, weather: Weather,
                     vehicle: VehicleConfig, node_speed_ms, *, start_node: int = 0, start_clock_s: float = 0.0,
                     start_soc: float = 0.95, from_rest: bool = True, step_m: float = 100.0,
                     start_distance_m: float | None = None, stop_done: bool = False) -> ForwardResult:
    """Drive the speed profile given at the grid's nodes (kinetic energy linear in
    distance between nodes, as the NLP assumes) from ``start_node`` to the finish.

    ``start_distance_m`` starts part way along segment ``start_node`` (the speed given at
    the node is the speed there); ``stop_done`` skips a control stop at the start node.
    """
    veh, bat = vehicle, vehicle.battery
    e_pack = usable_energy_j(veh)
    nodes = grid.node_m[start_node:].copy()
    if start_distance_m is not None:
        nodes[0] = start_distance_m
    e_nodes = 0.5 * np.asarray(node_speed_ms, dtype=float)[start_node:] ** 2
    stops = [(j, k) for j, k in enumerate(grid.stop_nodes)
             if k > start_node or (k == start_node and not stop_done and start_distance_m is None)]
    stop_m = np.array([grid.node_m[k] for _, k in stops])
    s = _fine_points(nodes[0], nodes[-1], step_m, np.concatenate([nodes, stop_m]))
    v = np.sqrt(2.0 * np.interp(s, nodes, e_nodes))
    ds = np.diff(s)
    vbar = 0.5 * (v[:-1] + v[1:])
    dt = ds / vbar
    mid = 0.5 * (s[:-1] + s[1:])
    stop_idx = np.searchsorted(s, stop_m)
    pause = np.zeros(len(s))
    for (j, _), i in zip(stops, stop_idx):
        pause[i] += grid.stop_duration_s[j]
    # Race clock at each point: driving time plus the stops already made (a stop's time
    # runs after its point).
    clock = start_clock_s + np.concatenate([[0.0], np.cumsum(dt + pause[:-1])])
    # Weather along the drive, at each step's midpoint and mid-time.
    lat, lon = route.position_at(mid)
    t_mid = clock[:-1] + pause[:-1] + 0.5 * dt
    times = calendar.wall_time(t_mid)
    heading = route.heading_between(s[:-1], s[1:])
    sky = sky_at(weather, lat, lon, times)
    p_sun = array_power_driving(sky, veh, heading)
    w = weather.wind(lat, lon, times)
    wind_cross = None
    if w is None:
        wind_along = np.zeros(len(mid))
    else:
        wind_along = tailwind(*wind_components(*w), heading)
        if veh.body.yaw_table is not None:
            wind_cross = crosswind(*wind_components(*w), heading)
    temp = weather.air_temperature(lat, lon, times)
    rho = None if temp is None else air_density(np.asarray(temp, dtype=float), route.altitude_at(mid))
    slope = np.diff(route.altitude_at(s)) / ds
    accel = (v[1:] ** 2 - v[:-1] ** 2) / (2.0 * ds)

    def motor_power(u, sel=slice(None)):
        """Electrical power of steps ``sel`` driven at mean speed ``u`` (the steps' own
        change of kinetic energy and grade), W; and their traction per unit mass."""
        pick = lambda a: None if a is None else np.broadcast_to(a, accel.shape)[sel]  # noqa: E731
        return drive_power(u, accel[sel], slope[sel], veh, wind_along_ms=pick(wind_along), air_density_kg_m3=pick(rho),
                           wind_cross_ms=pick(wind_cross))

    p_motor, ap = motor_power(vbar)
    over = veh.body.mass_kg * ap * vbar > veh.motor.peak_power_w * (1 + 1e-6)
    # A demand beyond what the pack delivers is limited, as the motor controller does:
    # the step is driven at the (lower) mean speed at which motor power minus array
    # power equals the pack's maximum, found by bisection (the power rises with speed
    # wherever the pack discharges). The step keeps its change of kinetic energy and
    # takes longer; the clock behind it moves on (the weather stays the one sampled at
    # the profile's own times, a shift of seconds to minutes).
    p_avail = max_battery_output_w(veh)
    limited = p_motor - p_sun > p_avail
    if limited.any():
        idx = np.flatnonzero(limited)
        sun_idx = np.broadcast_to(p_sun, accel.shape)[idx]
        lo, hi = np.zeros(len(idx)), vbar[idx].copy()
        for _ in range(50):
            u = 0.5 * (lo + hi)
            ok = motor_power(u, idx)[0] - sun_idx <= p_avail
            lo, hi = np.where(ok, u, lo), np.where(ok, hi, u)
        # Where not even a crawl fits (an auxiliary load beyond the pack): 0.1 m/s.
        vbar = vbar.copy()
        vbar[idx] = np.maximum(lo, 0.1)
        delay = ds / vbar - dt
        dt = dt + delay
        clock = clock + np.concatenate([[0.0], np.cumsum(delay)])
        p_motor = p_motor.copy()
        p_motor[idx] = motor_power(vbar[idx], idx)[0]
    battery_limited_m = float(ds[limited].sum())
    p_batt = battery_internal_power(p_motor - p_sun, veh)  # at the reference SoC; see below

    # Discrete events: standing start, control stops, nights (the car parks where the
    # race clock reaches each night's T_d).
    events: dict[int, list] = {}
    if from_rest:
        events.setdefault(0, []).append(("start", -veh.body.mass_kg * e_nodes[0] / veh.motor.efficiency))
    kin_loss = 1.0 / veh.motor.efficiency - veh.motor.regen_efficiency
    stop_of_point = {}
    for (j, k), i in zip(stops, stop_idx):
        stop_of_point[int(i)] = j
    nights = calendar.nights()
    finish_clock = clock[-1]
    finished = finish_clock <= calendar.total_s + 1e-6
    # What the parked array stores at each camp and control stop, all in one evaluation
    # of the sky: a span (place, start, end) per camp, then one per stop and day it covers.
    camp_list, stop_list, stop_of_span = [], [], []
    spans = []  # (lat, lon, start, end)
    for n in nights:
        if not clock[0] < n.clock_s < clock[-1]:
            continue
        # Point i is reached at clock[i]; the car pauses there (a control stop), then
        # drives step i. The night falls in the pause or in the step.
        i = int(np.searchsorted(clock, n.clock_s, side="right")) - 1
        in_pause = n.clock_s < clock[i] + pause[i]
        if in_pause:
            at, s_camp = i, s[i]
        else:
            at = i + 1
            s_camp = s[i] + (n.clock_s - clock[i] - pause[i]) / dt[i] * ds[i]
        la, lo = (float(c) for c in route.position_at(s_camp))
        spans.append((la, lo, n.start, n.end))
        camp_list.append((at, n.day, float(s_camp), la, lo, bool(in_pause)))
    for i, j in stop_of_point.items():
        # Sun-facing charge over the stop, minute by minute in race clock (a stop that
        # runs into the evening continues next morning; the night itself is a camp).
        sub = clock[i] + np.arange(30.0, grid.stop_duration_s[j], 60.0)
        if len(sub):
            la, lo = grid.node_lat[grid.stop_nodes[j]], grid.node_lon[grid.stop_nodes[j]]
            day_of = calendar.day_index(sub)
            for day in np.unique(day_of):
                tt = calendar.wall_time(sub[day_of == day])
                spans.append((la, lo, tt[0] - pd.Timedelta(seconds=30), tt[-1] + pd.Timedelta(seconds=30)))
                stop_of_span.append(len(stop_list))
        stop_list.append((i, j))
    stored = parked_stored_energy_spans(weather, veh, *zip(*spans), step_s=60.0) if spans else np.zeros(0)
    stop_gain = np.bincount(np.asarray(stop_of_span, dtype=int), weights=stored[len(camp_list):], minlength=len(stop_list))
    for (at, day, s_camp, la, lo, in_pause), e in zip(camp_list, stored[:len(camp_list)]):
        events.setdefault(at, []).append(("camp", float(e), day, s_camp, la, lo, in_pause))
    for (i, j), e in zip(stop_list, stop_gain):
        events.setdefault(i, []).append(("stop", float(e) - veh.body.mass_kg * 0.5 * v[i] ** 2 * kin_loss, j))

    def integrate(p_batt):
        """The SoC along the drive for the steps' battery powers ``p_batt``, with the
        events (start, stops, camps) and curtailment; returns what it recorded."""
        # Integrate the state of charge; charge beyond soc_max is curtailed (a full pack).
        soc = np.empty(len(s))
        soc_now, curtailed = start_soc, 0.0
        visits, camps = [], []
        spilled_at = np.zeros(len(s))
        spill_clock, spill_j = [], []
        point = 0  # the fine point being integrated (where a curtailment happens)

        def charge(energy_j: float) -> float:
            nonlocal soc_now, curtailed
            cap = max(bat.soc_max, soc_now)
            new = min(soc_now + energy_j / e_pack, cap) if energy_j > 0 else soc_now + energy_j / e_pack
            lost = max(0.0, soc_now + energy_j / e_pack - new) * e_pack
            if lost > 0.0:  # curtailed: where and when, for the plan's per-day comparison
                curtailed += lost
                spill_clock.append(float(clock[point]))
                spill_j.append(lost)
                spilled_at[point] += lost
            soc_now = new
            return new

        def visit(i: int) -> None:
            nonlocal point
            point = i
            evs = events.get(i, [])
            for ev in evs:
                if ev[0] == "camp" and not ev[6]:
                    evening = soc_now
                    camps.append(Camp(ev[2], ev[3], ev[4], ev[5], evening, charge(ev[1]), ev[1], i, False))
            soc[i] = soc_now  # on arrival at point i
            for ev in evs:
                if ev[0] == "start":  # a standing start draws the first speed's kinetic energy
                    charge(ev[1])
            for ev in evs:
                if ev[0] == "stop":
                    j = ev[2]
                    arrival = soc_now
                    visits.append(StopVisit(grid.stop_names[j], float(s[i]), float(clock[i]),
                                            float(clock[i] + pause[i]), float(arrival), float(charge(ev[1])),
                                            float(ev[1]), i))
            for ev in evs:
                if ev[0] == "camp" and ev[6]:  # the night falls inside a control stop
                    evening = soc_now
                    camps.append(Camp(ev[2], ev[3], ev[4], ev[5], evening, charge(ev[1]), ev[1], i, True))
            if i < len(dt):
                charge(-p_batt[i] * dt[i])

        # Between events, a run of steps whose SoC stays below soc_max curtails nothing: its
        # SoC is a cumulative sum (30 000 steps of Python were a third of a forward run).
        marks = np.array(sorted(events) + [len(s)], dtype=int)
        i = 0
        while i < len(s):
            if i in events:
                visit(i)
                i += 1
                continue
            end = int(marks[np.searchsorted(marks, i)])
            steps = np.arange(i, min(end, len(dt)))
            path = soc_now - np.concatenate([[0.0], np.cumsum(p_batt[steps] * dt[steps] / e_pack)])
            if path[1:].max(initial=-np.inf) <= bat.soc_max:
                soc[i:end] = path[: end - i]
                soc_now = float(path[-1])
            else:  # a full pack somewhere in the run: step by step, curtailing
                for k in range(i, end):
                    visit(k)
            i = end
        return soc, curtailed, spill_clock, spill_j, visits, camps, spilled_at

    soc, curtailed, spill_clock, spill_j, visits, camps, spilled_at = integrate(p_batt)
    if bat.table is not None:  # R and V_oc by SoC: again with the first pass's SoC at each step
        p_batt = battery_internal_power(p_motor - p_sun, veh, soc=np.clip(soc[:-1], 0.0, 1.0))
        soc, curtailed, spill_clock, spill_j, visits, camps, spilled_at = integrate(p_batt)
    terms = _power_terms(veh, vbar, accel, slope, wind_along, wind_cross, rho, p_motor, p_sun, p_batt, spilled_at)
    # An empty pack stops the car: where the SoC first falls below 0 it ran flat.
    ran_flat_m = None
    empty = np.flatnonzero(soc < 0.0)
    if len(empty):
        i = int(empty[0])
        ran_flat_m = float(s[i])
        if i > 0 and soc[i - 1] > 0.0 and soc[i - 1] - soc[i] > 0:  # inside step i - 1
            ran_flat_m = float(s[i - 1] + ds[i - 1] * soc[i - 1] / (soc[i - 1] - soc[i]))
        finished = False
    node_idx = np.searchsorted(s, nodes)
    total_pause = float(pause[:-1].sum())
    return ForwardResult(
        distance_m=s, clock_s=clock, soc=soc, speed_ms=v, solar_power_w=p_sun, battery_power_w=p_batt,
        node_clock_s=clock[node_idx], node_soc=soc[node_idx], finished=bool(finished),
        finish_clock_s=float(finish_clock), driving_time_s=float(finish_clock - start_clock_s - total_pause),
        stops=tuple(visits), camps=tuple(sorted(camps, key=lambda c: c.day)), curtailed_j=float(curtailed),
        power_limit_exceeded_m=float(ds[over].sum()), battery_limited_m=battery_limited_m,
        battery_limited=limited, step_speed_ms=vbar, ran_flat_m=ran_flat_m,
        curtailed_clock_s=np.asarray(spill_clock), curtailed_event_j=np.asarray(spill_j), power_terms=terms,
        wind_along_ms=np.broadcast_to(np.asarray(wind_along, dtype=float), vbar.shape).copy(),
    )


def _power_terms(veh: VehicleConfig, u, accel, slope, wind_along, wind_cross, rho, p_motor, p_sun, p_batt,
                 spilled_at) -> dict[str, np.ndarray]:
    """Every term of the power balance per step (:data:`POWER_TERMS`), through the same
    functions as the drive itself."""
    m, n = veh.body.mass_kg, len(u)
    full = lambda a: np.broadcast_to(np.asarray(a, dtype=float), (n,)).copy()  # noqa: E731
    aero = drag_force(u, full(wind_along), veh, None if rho is None else full(rho),
                      None if wind_cross is None else full(wind_cross)) * u
    rolling = m * rolling_accel(slope, veh, u) * u
    gravity = m * grade_accel(slope, veh) * u
    kinetic = m * accel * u
    wheel = aero + rolling + gravity + kinetic
    aux = full(auxiliary_power_w(veh))
    curtailed = spilled_at[:-1].copy()
    curtailed[-1] += spilled_at[-1]
    return {"aero_w": full(aero), "rolling_w": full(rolling), "gravity_w": full(gravity), "kinetic_w": full(kinetic),
            "wheel_w": full(wheel), "motor_loss_w": full(p_motor) - aux - wheel, "standing_load_w": aux,
            "motor_w": full(p_motor), "array_w": full(p_sun), "battery_loss_w": full(p_batt) - (full(p_motor) - p_sun),
            "battery_w": full(p_batt), "curtailed_j": curtailed}


def power_frame(fwd: ForwardResult, calendar: RaceCalendar) -> pd.DataFrame:
    """The forward simulation's power balance, one row per fine step (100 m): where and
    when (race clock and wall time at the step's start), the speed driven, the SoC on
    reaching it, and every term of :data:`POWER_TERMS` (W, curtailment in J), as teams
    compare a model with their logger."""
    if fwd.power_terms is None:
        raise ValueError("this forward result has no power terms")
    s, n = fwd.distance_m, len(fwd.distance_m) - 1
    speed = fwd.step_speed_ms if fwd.step_speed_ms is not None else 0.5 * (fwd.speed_ms[:-1] + fwd.speed_ms[1:])
    wall = calendar.wall_time(fwd.clock_s[:-1])
    out = {"from_km": s[:-1] / 1000.0, "to_km": s[1:] / 1000.0, "clock_h": fwd.clock_s[:-1] / 3600.0,
           "time": [t.isoformat() for t in wall], "speed_kmh": speed * 3.6, "dt_s": np.diff(s) / speed,
           "soc": fwd.soc[:-1]}
    out.update({name: fwd.power_terms[name][:n] for name in POWER_TERMS})
    return pd.DataFrame(out)


@dataclass(frozen=True)
class BaselineResult:
    """The best constant cruise speed (capped by each segment's limit)."""

    cruise_speed_ms: float
    result: ForwardResult | None
    """None when no constant speed finishes within the SoC bounds."""

    @property
    def driving_time_s(self) -> float:
        return self.result.driving_time_s if self.result is not None else float("nan")


def highest_speed_kmh(ok, v_max_kmh: float, tol_kmh: float) -> float | None:
    """The highest cruise speed (km/h) that ``ok(v_kmh)`` accepts, to ``tol_kmh``: a scan
    down from ``v_max_kmh`` by 10 km/h from 20 km/h up, then a bisection above the fastest
    accepted (None: not even 20 km/h)."""
    lo = next((float(v) for v in np.arange(20.0, v_max_kmh + 1e-9, 10.0)[::-1] if ok(float(v))), None)
    if lo is None or lo == v_max_kmh:
        return lo
    hi = min(lo + 10.0, v_max_kmh)
    while hi - lo > tol_kmh:
        mid = 0.5 * (lo + hi)
        lo, hi = (mid, hi) if ok(mid) else (lo, mid)
    return lo


def constant_speed_baseline(route: Route, grid: PlanningGrid, calendar: RaceCalendar, weather: Weather,
                            vehicle: VehicleConfig, *, start_soc: float, start_clock_s: float = 0.0,
                            start_node: int = 0, from_rest: bool = True, search_step_m: float = 500.0,
                            final_step_m: float = 100.0, tol_kmh: float = 0.1) -> BaselineResult:
    """Highest constant cruise speed (capped by the limits) that finishes in the event's
    days without the simulated SoC dropping below ``soc_min``: the strategy of a team
    that picks one speed. Found by a scan and bisection on :func:`simulate_profile`."""
    limit = grid.node_limit_ms
    soc_min = vehicle.battery.soc_min

    def run(v_kmh: float, step: float) -> ForwardResult:
        return simulate_profile(route, grid, calendar, weather, vehicle, np.minimum(limit, v_kmh / 3.6),
                                start_node=start_node, start_clock_s=start_clock_s, start_soc=start_soc,
                                from_rest=from_rest, step_m=step)

    def ok(r: ForwardResult) -> bool:
        return r.finished and r.min_soc >= soc_min - 1e-9

    v_max = vehicle.body.max_speed_kmh
    lo = highest_speed_kmh(lambda v: ok(run(v, search_step_m)), v_max, tol_kmh)
    if lo is None:
        return BaselineResult(float("nan"), None)
    if lo == v_max:
        return BaselineResult(v_max / 3.6, run(v_max, final_step_m))
    # Confirm at the fine step; step down if the coarse search was optimistic.
    for _ in range(20):
        r = run(lo, final_step_m)
        if ok(r):
            return BaselineResult(lo / 3.6, r)
        lo -= tol_kmh
    return BaselineResult(float("nan"), None)
