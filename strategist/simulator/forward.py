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

from dataclasses import dataclass, field, replace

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


@dataclass
class _Drive:
    """A speed profile on the fine points: where, how fast, when (the stops' pauses in)."""

    s: np.ndarray
    v: np.ndarray
    ds: np.ndarray
    vbar: np.ndarray
    dt: np.ndarray
    pause: np.ndarray
    """Stop time at each point, s (the stop's time runs after its point)."""
    clock: np.ndarray
    nodes: np.ndarray
    e_start: float
    """Kinetic energy per unit mass at the start, J/kg."""
    stops: list[tuple[int, int]]
    """(stop, point) of the control stops ahead."""


def _drive(grid: PlanningGrid, node_speed_ms, start_node: int, start_clock_s: float, step_m: float,
           start_distance_m: float | None, stop_done: bool) -> _Drive:
    """The profile on points ``step_m`` apart (and at every node and stop), kinetic energy
    linear in distance between nodes as the NLP assumes."""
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
    stop_idx = np.searchsorted(s, stop_m)
    pause = np.zeros(len(s))
    for (j, _), i in zip(stops, stop_idx):
        pause[i] += grid.stop_duration_s[j]
    # Race clock at each point: driving time plus the stops already made.
    clock = start_clock_s + np.concatenate([[0.0], np.cumsum(dt + pause[:-1])])
    return _Drive(s, v, ds, vbar, dt, pause, clock, nodes, float(e_nodes[0]),
                  [(j, int(i)) for (j, _), i in zip(stops, stop_idx)])


@dataclass
class _Conditions:
    """What the road and the weather ask of each step."""

    p_sun: np.ndarray
    wind_along: np.ndarray
    wind_cross: np.ndarray | None
    rho: np.ndarray | None
    slope: np.ndarray
    accel: np.ndarray


def _conditions(route: Route, calendar: RaceCalendar, weather: Weather, veh: VehicleConfig, d: _Drive) -> _Conditions:
    """The weather along the drive, at each step's midpoint and mid-time; the grade and
    the acceleration of each step."""
    mid = 0.5 * (d.s[:-1] + d.s[1:])
    lat, lon = route.position_at(mid)
    times = calendar.wall_time(d.clock[:-1] + d.pause[:-1] + 0.5 * d.dt)
    heading = route.heading_between(d.s[:-1], d.s[1:])
    p_sun = array_power_driving(sky_at(weather, lat, lon, times), veh, heading)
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
    return _Conditions(p_sun, wind_along, wind_cross, rho, np.diff(route.altitude_at(d.s)) / d.ds,
                       (d.v[1:] ** 2 - d.v[:-1] ** 2) / (2.0 * d.ds))


def _motor_power(veh: VehicleConfig, c: _Conditions, u, sel=slice(None)):
    """Electrical power of steps ``sel`` driven at mean speed ``u`` (the steps' own change
    of kinetic energy and grade), W; and their traction per unit mass."""
    pick = lambda a: None if a is None else np.broadcast_to(a, c.accel.shape)[sel]  # noqa: E731
    return drive_power(u, c.accel[sel], c.slope[sel], veh, wind_along_ms=pick(c.wind_along),
                       air_density_kg_m3=pick(c.rho), wind_cross_ms=pick(c.wind_cross))


def _limit_by_pack(veh: VehicleConfig, d: _Drive, c: _Conditions, p_motor: np.ndarray) -> tuple[_Drive, np.ndarray,
                                                                                                 np.ndarray]:
    """A demand beyond what the pack delivers is limited, as the motor controller does: the
    step is driven at the (lower) mean speed at which motor power minus array power equals
    the pack's maximum, found by bisection (the power rises with speed wherever the pack
    discharges). The step keeps its change of kinetic energy and takes longer; the clock
    behind it moves on (the weather stays the one sampled at the profile's own times, a
    shift of seconds to minutes). Returns the drive as driven, the motor power and the
    limited steps."""
    p_avail = max_battery_output_w(veh)
    limited = p_motor - c.p_sun > p_avail
    if not limited.any():
        return d, p_motor, limited
    idx = np.flatnonzero(limited)
    sun_idx = np.broadcast_to(c.p_sun, c.accel.shape)[idx]
    lo, hi = np.zeros(len(idx)), d.vbar[idx].copy()
    for _ in range(50):
        u = 0.5 * (lo + hi)
        ok = _motor_power(veh, c, u, idx)[0] - sun_idx <= p_avail
        lo, hi = np.where(ok, u, lo), np.where(ok, hi, u)
    # Where not even a crawl fits (an auxiliary load beyond the pack): 0.1 m/s.
    vbar = d.vbar.copy()
    vbar[idx] = np.maximum(lo, 0.1)
    delay = d.ds / vbar - d.dt
    d = replace(d, vbar=vbar, dt=d.dt + delay, clock=d.clock + np.concatenate([[0.0], np.cumsum(delay)]))
    p_motor = p_motor.copy()
    p_motor[idx] = _motor_power(veh, c, vbar[idx], idx)[0]
    return d, p_motor, limited


@dataclass(frozen=True)
class _Start:
    """A standing start: the first speed's kinetic energy drawn, J."""

    energy_j: float


@dataclass(frozen=True)
class _StopCharge:
    """A control stop's parked charge (the stop-and-go kinetic loss taken off), J."""

    energy_j: float
    stop: int


@dataclass(frozen=True)
class _Night:
    """A camp: the night's parked charge, J, where the car parks when the clock reaches the
    night (inside a control stop, or on the road)."""

    energy_j: float
    day: int
    distance_m: float
    lat: float
    lon: float
    in_stop: bool


def _parked_events(route: Route, grid: PlanningGrid, calendar: RaceCalendar, weather: Weather, veh: VehicleConfig,
                   d: _Drive, from_rest: bool) -> dict[int, list]:
    """The drive's discrete events by fine point: a standing start, the control stops and
    the nights (the car parks where the race clock reaches each night's T_d). What the
    parked array stores at each camp and stop comes from one evaluation of the sky: a span
    (place, start, end) per camp, then one per stop and day it covers."""
    events: dict[int, list] = {}
    # A control stop still to serve at the start charges its own stop-and-go (the
    # restart included, below): a standing start on top would count the restart twice.
    if from_rest and not any(i == 0 for _, i in d.stops):
        events.setdefault(0, []).append(_Start(-veh.body.mass_kg * d.e_start / veh.motor.efficiency))
    kin_loss = 1.0 / veh.motor.efficiency - veh.motor.regen_efficiency
    clock, pause, s = d.clock, d.pause, d.s
    camps: list[tuple] = []
    stops: list[tuple[int, int]] = []
    stop_of_span: list[int] = []
    spans: list[tuple] = []  # (lat, lon, start, end)
    for n in calendar.nights():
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
            s_camp = s[i] + (n.clock_s - clock[i] - pause[i]) / d.dt[i] * d.ds[i]
        la, lo = (float(x) for x in route.position_at(s_camp))
        spans.append((la, lo, n.start, n.end))
        camps.append((at, n.day, float(s_camp), la, lo, bool(in_pause)))
    for j, i in d.stops:
        # Sun-facing charge over the stop, minute by minute in race clock (a stop that
        # runs into the evening continues next morning; the night itself is a camp).
        sub = clock[i] + np.arange(30.0, grid.stop_duration_s[j], 60.0)
        if len(sub):
            la, lo = grid.node_lat[grid.stop_nodes[j]], grid.node_lon[grid.stop_nodes[j]]
            day_of = calendar.day_index(sub)
            for day in np.unique(day_of):
                tt = calendar.wall_time(sub[day_of == day])
                spans.append((la, lo, tt[0] - pd.Timedelta(seconds=30), tt[-1] + pd.Timedelta(seconds=30)))
                stop_of_span.append(len(stops))
        stops.append((i, j))
    if spans:
        span_lat, span_lon, start, end = zip(*spans)
        stored = parked_stored_energy_spans(weather, veh, span_lat, span_lon, start, end, step_s=60.0)
    else:
        stored = np.zeros(0)
    stop_gain = np.bincount(np.asarray(stop_of_span, dtype=int), weights=stored[len(camps):], minlength=len(stops))
    for (at, day, s_camp, la, lo, in_pause), e in zip(camps, stored[:len(camps)]):
        events.setdefault(at, []).append(_Night(float(e), day, s_camp, la, lo, in_pause))
    for (i, j), e in zip(stops, stop_gain):
        events.setdefault(i, []).append(_StopCharge(float(e) - veh.body.mass_kg * 0.5 * d.v[i] ** 2 * kin_loss, j))
    return events


@dataclass
class _Integration:
    """The SoC along a drive and what happened to the pack on the way."""

    soc: np.ndarray
    curtailed_j: float
    spill_clock_s: list[float]
    spill_j: list[float]
    visits: list[StopVisit]
    camps: list[Camp]
    spilled_at: np.ndarray
    """Curtailed energy at each fine point, J."""


class _Pack:
    """The SoC integrated along a drive, event by event: charge beyond soc_max is
    curtailed (a full pack)."""

    def __init__(self, grid: PlanningGrid, veh: VehicleConfig, d: _Drive, events: dict[int, list], start_soc: float):
        self.grid, self.d, self.events = grid, d, events
        self.soc_max, self.e_pack = veh.battery.soc_max, usable_energy_j(veh)
        self.out = _Integration(np.empty(len(d.s)), 0.0, [], [], [], [], np.zeros(len(d.s)))
        self.soc_now = start_soc
        self.point = 0  # the fine point being integrated (where a curtailment happens)

    def charge(self, energy_j: float) -> float:
        soc_now, e_pack = self.soc_now, self.e_pack
        cap = max(self.soc_max, soc_now)
        new = min(soc_now + energy_j / e_pack, cap) if energy_j > 0 else soc_now + energy_j / e_pack
        lost = max(0.0, soc_now + energy_j / e_pack - new) * e_pack
        if lost > 0.0:  # curtailed: where and when, for the plan's per-day comparison
            self.out.curtailed_j += lost
            self.out.spill_clock_s.append(float(self.d.clock[self.point]))
            self.out.spill_j.append(lost)
            self.out.spilled_at[self.point] += lost
        self.soc_now = new
        return new

    def visit(self, i: int, p_batt: np.ndarray) -> None:
        """Point ``i``: a night on the road, the arrival, a standing start, a control stop
        (and a night inside it), then step ``i``'s drain."""
        self.point = i
        d, out = self.d, self.out
        evs = self.events.get(i, [])
        for ev in evs:
            if isinstance(ev, _Night) and not ev.in_stop:
                self._camp(ev, i)
        out.soc[i] = self.soc_now  # on arrival at point i
        for ev in evs:
            if isinstance(ev, _Start):  # a standing start draws the first speed's kinetic energy
                self.charge(ev.energy_j)
        for ev in evs:
            if isinstance(ev, _StopCharge):
                arrival = self.soc_now
                out.visits.append(StopVisit(self.grid.stop_names[ev.stop], float(d.s[i]), float(d.clock[i]),
                                            float(d.clock[i] + d.pause[i]), float(arrival),
                                            float(self.charge(ev.energy_j)), float(ev.energy_j), i))
        for ev in evs:
            if isinstance(ev, _Night) and ev.in_stop:  # the night falls inside a control stop
                self._camp(ev, i)
        if i < len(d.dt):
            self.charge(-p_batt[i] * d.dt[i])

    def _camp(self, ev: _Night, i: int) -> None:
        evening = self.soc_now
        self.out.camps.append(Camp(ev.day, ev.distance_m, ev.lat, ev.lon, evening, self.charge(ev.energy_j),
                                   ev.energy_j, i, ev.in_stop))

    def integrate(self, p_batt: np.ndarray) -> _Integration:
        """Between events, a run of steps whose SoC stays below soc_max curtails nothing:
        its SoC is a cumulative sum (30 000 steps of Python were a third of a forward run)."""
        d, soc = self.d, self.out.soc
        n = len(d.s)
        marks = np.array(sorted(self.events) + [n], dtype=int)
        i = 0
        while i < n:
            if i in self.events:
                self.visit(i, p_batt)
                i += 1
                continue
            end = int(marks[np.searchsorted(marks, i)])
            steps = np.arange(i, min(end, len(d.dt)))
            path = self.soc_now - np.concatenate([[0.0], np.cumsum(p_batt[steps] * d.dt[steps] / self.e_pack)])
            if path[1:].max(initial=-np.inf) <= self.soc_max:
                soc[i:end] = path[: end - i]
                self.soc_now = float(path[-1])
            else:  # a full pack somewhere in the run: step by step, curtailing
                for k in range(i, end):
                    self.visit(k, p_batt)
            i = end
        return self.out


def _ran_flat_m(soc: np.ndarray, d: _Drive) -> float | None:
    """Where the SoC first falls below 0 (the pack ran empty and the car stopped), m."""
    empty = np.flatnonzero(soc < 0.0)
    if not len(empty):
        return None
    i = int(empty[0])
    if i > 0 and soc[i - 1] > 0.0 and soc[i - 1] - soc[i] > 0:  # inside step i - 1
        return float(d.s[i - 1] + d.ds[i - 1] * soc[i - 1] / (soc[i - 1] - soc[i]))
    return float(d.s[i])


def simulate_profile(route: Route, grid: PlanningGrid, calendar: RaceCalendar, weather: Weather,
                     vehicle: VehicleConfig, node_speed_ms, *, start_node: int = 0, start_clock_s: float = 0.0,
                     start_soc: float = 0.95, from_rest: bool = True, step_m: float = 100.0,
                     start_distance_m: float | None = None, stop_done: bool = False) -> ForwardResult:
    """Drive the speed profile given at the grid's nodes (kinetic energy linear in
    distance between nodes, as the NLP assumes) from ``start_node`` to the finish.

    ``start_distance_m`` starts part way along segment ``start_node`` (the speed given at
    the node is the speed there); ``stop_done`` skips a control stop at the start node.
    """
    veh = vehicle
    d = _drive(grid, node_speed_ms, start_node, start_clock_s, step_m, start_distance_m, stop_done)
    c = _conditions(route, calendar, weather, veh, d)
    p_motor, ap = _motor_power(veh, c, d.vbar)
    over = veh.body.mass_kg * ap * d.vbar > veh.motor.peak_power_w * (1 + 1e-6)
    d, p_motor, limited = _limit_by_pack(veh, d, c, p_motor)
    finished = d.clock[-1] <= calendar.total_s + 1e-6
    events = _parked_events(route, grid, calendar, weather, veh, d, from_rest)
    p_batt = battery_internal_power(p_motor - c.p_sun, veh)  # at the reference SoC; see below
    run = _Pack(grid, veh, d, events, start_soc).integrate(p_batt)
    if veh.battery.table is not None:  # R and V_oc by SoC: again with the first pass's SoC at each step
        p_batt = battery_internal_power(p_motor - c.p_sun, veh, soc=np.clip(run.soc[:-1], 0.0, 1.0))
        run = _Pack(grid, veh, d, events, start_soc).integrate(p_batt)
    terms = _power_terms(veh, d.vbar, c.accel, c.slope, c.wind_along, c.wind_cross, c.rho, p_motor, c.p_sun, p_batt,
                         run.spilled_at)
    ran_flat_m = _ran_flat_m(run.soc, d)
    node_idx = np.searchsorted(d.s, d.nodes)
    finish_clock = float(d.clock[-1])
    return ForwardResult(
        distance_m=d.s, clock_s=d.clock, soc=run.soc, speed_ms=d.v, solar_power_w=c.p_sun, battery_power_w=p_batt,
        node_clock_s=d.clock[node_idx], node_soc=run.soc[node_idx], finished=bool(finished and ran_flat_m is None),
        finish_clock_s=finish_clock, driving_time_s=float(finish_clock - start_clock_s - d.pause[:-1].sum()),
        stops=tuple(run.visits), camps=tuple(sorted(run.camps, key=lambda x: x.day)),
        curtailed_j=float(run.curtailed_j),
        power_limit_exceeded_m=float(d.ds[over].sum()), battery_limited_m=float(d.ds[limited].sum()),
        battery_limited=limited, step_speed_ms=d.vbar, ran_flat_m=ran_flat_m,
        curtailed_clock_s=np.asarray(run.spill_clock_s), curtailed_event_j=np.asarray(run.spill_j), power_terms=terms,
        wind_along_ms=np.broadcast_to(np.asarray(c.wind_along, dtype=float), d.vbar.shape).copy(),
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
