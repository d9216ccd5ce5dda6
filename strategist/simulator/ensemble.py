"""A plan's speeds driven under every member of an ensemble forecast at once.

Along a fixed speed profile the members differ only in the sun: where and when the car
is, its motor power, the wind and the air are those of the profile's own forward run
(:func:`strategist.simulator.forward.simulate_profile`, under the ensemble's mean).
What each member changes is the array's energy while driving, at the control stops and
overnight, the battery's losses on it (eq. 6, per member) and what a full pack spills.
So one forward run gives the kinematics, and the members are integrated on its fine
points together:

- **driving:** the array's power is linear in the sky's three components (the isotropic
  transposition, the array table on the beam), so its coefficients per fine step come
  from :func:`strategist.model.solar.array_power_driving` once (a sky of unit DNI, of
  unit DHI, of unit GHI), and each member's power is their sum with the member's
  irradiance (:meth:`strategist.model.forecast.ForecastWeather.member_irradiance`);
- **parked:** each stop's and night's stored energy on the forward run's own samples
  (:func:`strategist.model.solar.parked_samples`), the sun-facing array's power linear
  in the sky likewise (:func:`strategist.model.solar.array_power_sun_facing`), stored
  through the charging resistance per member (:func:`strategist.model.solar.stored_charge_energy`);
- **the SoC:** ``soc <- min(soc + d, soc_max)`` for every increment ``d`` (a step's
  battery energy, a stop's charge, a night's) is a reflected walk: with ``S`` the
  cumulative sum, ``soc = S - max(0, running max of (S - soc_max))``, all members and
  steps in a few array operations; what was cut off is the curtailed energy.

The members keep the forward run's speeds where the pack limited them, and its speeds
everywhere else: a member whose pack would limit the power elsewhere is not slowed
(the SoC it would need is what this reports). A start above ``soc_max`` may recharge to
where it started (the forward run: never above ``soc_max`` again once below it).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
import pandas as pd

from strategist.config import VehicleConfig
from strategist.model.racetime import RaceCalendar
from strategist.model.route import Route
from strategist.model.solar import (
    Sky,
    array_power_driving,
    array_power_sun_facing,
    parked_samples,
    solar_position,
    stored_charge_energy,
)
from strategist.model.vehicle import battery_internal_power, usable_energy_j
from strategist.simulator.forward import ForwardResult

__all__ = ["MemberRuns", "simulate_members", "CHUNK_MEMBERS"]

CHUNK_MEMBERS = 32
"""Members integrated together (the arrays are members x fine steps)."""


@dataclass(frozen=True)
class MemberRuns:
    """The members' SoC along one forward run of a speed profile.

    The SoC is kept at every *state* of the integration: after each fine step, and
    before and after each stop's, camp's and standing start's change (a camp's evening
    SoC, before the night's charge, is one of them). ``state_point`` is the fine point
    each state is at; ``record`` the state of each fine point as the forward run records
    it (on arrival, after a camp's night)."""

    names: tuple[str, ...]
    distance_m: np.ndarray
    """Fine points, m (the forward run's)."""
    clock_s: np.ndarray
    """Race clock on reaching each fine point, s."""
    state_soc: np.ndarray
    """Shape (members, states)."""
    state_point: np.ndarray
    record: np.ndarray
    node_point: np.ndarray
    """The fine point of each node of the plan, from its start node."""
    curtailed_j: np.ndarray
    """Per member: what a full pack spilled, J."""
    finish_clock_s: float
    """The run's finish (the same for every member that does not run flat)."""
    finished: bool
    """Whether the run itself finishes in the event's days."""

    @property
    def n_members(self) -> int:
        return len(self.names)

    @property
    def soc(self) -> np.ndarray:
        """Shape (members, fine points): the SoC on reaching each point."""
        return self.state_soc[:, self.record]

    @property
    def node_soc(self) -> np.ndarray:
        """Shape (members, nodes): the SoC on reaching each node of the plan."""
        return self.state_soc[:, self.record[self.node_point]]

    @property
    def segment_min_soc(self) -> np.ndarray:
        """Shape (members, segments): the lowest SoC from reaching each node to reaching the
        next, both included (camps' evenings too): what a plan's floor must hold there."""
        first = self.record[self.node_point]
        inside = np.minimum.reduceat(self.state_soc[:, : first[-1]], first[:-1], axis=1)
        return np.minimum(inside, self.node_soc[:, 1:])

    @property
    def min_soc(self) -> np.ndarray:
        return self.state_soc.min(axis=1)

    @property
    def final_soc(self) -> np.ndarray:
        return self.state_soc[:, -1]

    def first_below(self, floor: float) -> np.ndarray:
        """Per member, the first state below ``floor`` (-1: never)."""
        below = self.state_soc < floor - 1e-9
        return np.where(below.any(axis=1), below.argmax(axis=1), -1)

    def at_state(self, state: np.ndarray, values: np.ndarray) -> np.ndarray:
        """``values`` (one per fine point) at each member's state index (NaN where -1)."""
        state = np.asarray(state)
        out = np.asarray(values, dtype=float)[self.state_point[np.clip(state, 0, None)]]
        return np.where(state >= 0, out, np.nan)


def _step_times(route: Route, calendar: RaceCalendar, fwd: ForwardResult):
    """Where and when the forward run sampled each fine step's weather: the step's middle
    at the profile's own times (before a pack's limit slowed it), and its duration as
    driven, s."""
    s, v = fwd.distance_m, fwd.speed_ms
    ds = np.diff(s)
    dt_profile = ds / (0.5 * (v[:-1] + v[1:]))
    dt = ds / fwd.step_speed_ms
    clock = fwd.clock_s - np.concatenate([[0.0], np.cumsum(dt - dt_profile)])  # without the limits' delays
    pause = np.diff(clock) - dt_profile
    mid = 0.5 * (s[:-1] + s[1:])
    lat, lon = route.position_at(mid)
    times = calendar.wall_time(clock[:-1] + pause + 0.5 * dt_profile)
    return lat, lon, times, route.heading_between(s[:-1], s[1:]), dt


def _coefficients(lat, lon, times, power) -> tuple[pd.DataFrame, tuple[np.ndarray, ...]]:
    """The sun's position, and the array's power ``power(sky)`` per W/m2 of DNI, DHI and
    GHI at each place and time, W/(W/m2)."""
    pos = solar_position(lat, lon, times)
    zen, az = pos["apparent_zenith"].to_numpy(), pos["azimuth"].to_numpy()
    one, zero = np.ones(len(times)), np.zeros(len(times))
    unit = ((one, zero, zero), (zero, one, zero), (zero, zero, one))  # (dni, dhi, ghi)
    return pos, tuple(power(Sky(zen, az, ghi=g, dni=b, dhi=d)) for b, d, g in unit)


def _member_power(ensemble, lat, lon, times, pos, coeff, rows=None) -> np.ndarray:
    """The members' array power (shape (members, n)), W."""
    irr = ensemble.member_irradiance(lat, lon, times, pos, rows=rows)
    return coeff[0] * irr["dni"] + coeff[1] * irr["dhi"] + coeff[2] * irr["ghi"]


def _parked_energy(ensemble, vehicle: VehicleConfig, spans) -> np.ndarray:
    """Each member's stored energy over each parked span (shape (members, spans)), J."""
    out = np.zeros((ensemble.n_members, len(spans)))
    if not spans:
        return out
    step_s = 60.0
    span_lat, span_lon, start, end = zip(*spans)
    lat, lon, times, owner = parked_samples(span_lat, span_lon, start, end, step_s=step_s)
    if not len(times):
        return out
    pos, coeff = _coefficients(lat, lon, times, lambda sky: array_power_sun_facing(sky, vehicle))
    power = _member_power(ensemble, lat, lon, times, pos, coeff)
    stored = stored_charge_energy(power[..., None], step_s, vehicle, axis=-1)
    np.add.at(out.T, owner, stored.T)
    return out


def _parked_spans(grid, calendar: RaceCalendar, fwd: ForwardResult):
    """The forward run's parked spans (lat, lon, start, end), the event each belongs to,
    as the forward run takes them: each camp's night, then each stop's per day."""
    nights = {n.day: n for n in calendar.nights()}
    spans: list[tuple] = []
    owner: list[tuple[str, Any]] = []  # ("camp", Camp) or ("stop", StopVisit)
    for c in fwd.camps:
        n = nights[c.day]
        spans.append((c.lat, c.lon, n.start, n.end))
        owner.append(("camp", c))
    for v in fwd.stops:
        j = list(grid.stop_names).index(v.name)
        sub = v.arrival_clock_s + np.arange(30.0, grid.stop_duration_s[j], 60.0)
        la, lo = grid.node_lat[grid.stop_nodes[j]], grid.node_lon[grid.stop_nodes[j]]
        day_of = calendar.day_index(sub)
        for day in np.unique(day_of):
            tt = calendar.wall_time(sub[day_of == day])
            spans.append((la, lo, tt[0] - pd.Timedelta(seconds=30), tt[-1] + pd.Timedelta(seconds=30)))
            owner.append(("stop", v))
    return spans, owner


def _sequence(n_points: int, pre: set[int], post: set[int]):
    """The increments' layout: per fine point i a camp's charge before its record (if in
    ``pre``), its record, the start's, stops' and in-stop camps' changes (if in ``post``),
    then its step. Returns each point's pre, post and step columns (-1: none), each
    point's record state, each state's point and the number of increments."""
    has_pre = np.isin(np.arange(n_points), list(pre)).astype(int)
    has_post = np.isin(np.arange(n_points), list(post)).astype(int)
    has_step = (np.arange(n_points) < n_points - 1).astype(int)
    width = has_pre + has_post + has_step
    off = np.concatenate([[0], np.cumsum(width)[:-1]])
    col_pre = np.where(has_pre > 0, off, -1)
    col_post = np.where(has_post > 0, off + has_pre, -1)
    col_step = np.where(has_step > 0, off + has_pre + has_post, -1)
    n_inc = int(width.sum())
    record = off + has_pre
    state_point = np.zeros(n_inc + 1, dtype=int)  # state k: after k increments
    state_point[1:] = np.repeat(np.arange(n_points), width)
    state_point[1 + col_step[has_step > 0]] = np.arange(n_points - 1) + 1  # after the step: at the next point
    return col_pre, col_post, col_step, record, state_point, n_inc


def _reflected(start_soc: float, increments: np.ndarray, cap: float) -> tuple[np.ndarray, np.ndarray]:
    """``soc <- min(soc + d, cap)`` over each row's increments: the states (one more
    than increments) and the total cut off, SoC."""
    total = start_soc + np.concatenate([np.zeros((len(increments), 1)), np.cumsum(increments, axis=1)], axis=1)
    cut = np.maximum(np.maximum.accumulate(total - cap, axis=1), 0.0)
    return total - cut, cut[:, -1]


def simulate_members(route: Route, grid, calendar: RaceCalendar, ensemble, vehicle: VehicleConfig,
                     fwd: ForwardResult, *, start_soc: float, start_node: int = 0,
                     start_distance_m: float | None = None, from_rest: bool = True) -> MemberRuns:
    """Every member of ``ensemble`` (a forecast with members,
    :attr:`strategist.model.forecast.ForecastWeather.n_members`) along the speed profile
    the forward run ``fwd`` drove, from the same start (see the module docstring).

    ``fwd`` must be :func:`strategist.simulator.forward.simulate_profile` of the profile
    with these start arguments (``start_node``, ``start_distance_m``, ``from_rest``,
    ``start_soc``) and its power terms.
    """
    if not getattr(ensemble, "n_members", 0):
        raise ValueError("the weather has no members: not an ensemble forecast")
    bat, e_pack = vehicle.battery, usable_energy_j(vehicle)
    s = fwd.distance_m
    n = len(s)
    lat, lon, times, heading, dt = _step_times(route, calendar, fwd)
    pos, coeff = _coefficients(lat, lon, times, lambda sky: array_power_driving(sky, vehicle, heading))
    if fwd.power_terms is None:
        raise ValueError("the forward result has no power terms")
    p_motor = np.asarray(fwd.power_terms["motor_w"], dtype=float)
    spans, owner = _parked_spans(grid, calendar, fwd)
    m_count = ensemble.n_members
    parked = _parked_energy(ensemble, vehicle, spans)
    kin_loss = 1.0 / vehicle.motor.efficiency - vehicle.motor.regen_efficiency
    pre: dict[int, np.ndarray] = {}  # fine point -> per-member energy, J
    post: dict[int, np.ndarray] = {}
    for (kind, ev), e in zip(owner, parked.T):
        if kind == "camp":
            into = post if ev.in_stop else pre
            into[ev.point] = into.get(ev.point, 0.0) + e
        else:
            post[ev.point] = post.get(ev.point, 0.0) + e - vehicle.body.mass_kg * 0.5 * fwd.speed_ms[ev.point] ** 2 \
                * kin_loss
    if from_rest:
        post[0] = post.get(0, 0.0) - vehicle.body.mass_kg * 0.5 * fwd.speed_ms[0] ** 2 / vehicle.motor.efficiency
    col_pre, col_post, col_step, record, state_point, n_inc = _sequence(n, set(pre), set(post))
    cap = max(bat.soc_max, start_soc)

    states, curtailed = np.empty((m_count, n_inc + 1)), np.empty(m_count)
    for lo in range(0, m_count, CHUNK_MEMBERS):
        rows = np.arange(lo, min(lo + CHUNK_MEMBERS, m_count))
        p_net = p_motor - _member_power(ensemble, lat, lon, times, pos, coeff, rows=rows)
        inc = np.zeros((len(rows), n_inc))
        for point, e in pre.items():
            inc[:, col_pre[point]] = e[rows] / e_pack
        for point, e in post.items():
            inc[:, col_post[point]] = np.broadcast_to(e, (m_count,))[rows] / e_pack
        steps = col_step[:-1]
        inc[:, steps] = -battery_internal_power(p_net, vehicle) * dt / e_pack
        st, cut = _reflected(start_soc, inc, cap)
        if bat.table is not None:  # R and V_oc by SoC: again at the first pass's SoC of each step
            soc_steps = np.clip(st[:, record[:-1]], 0.0, 1.0)
            inc[:, steps] = -battery_internal_power(p_net, vehicle, soc=soc_steps) * dt / e_pack
            st, cut = _reflected(start_soc, inc, cap)
        states[rows], curtailed[rows] = st, cut * e_pack
    nodes = grid.node_m[start_node:].copy()
    if start_distance_m is not None:
        nodes[0] = start_distance_m
    return MemberRuns(names=tuple(ensemble.member_names), distance_m=s, clock_s=fwd.clock_s, state_soc=states,
                      state_point=state_point, record=record, node_point=np.searchsorted(s, nodes),
                      curtailed_j=curtailed, finish_clock_s=float(fwd.finish_clock_s),
                      finished=bool(fwd.finish_clock_s <= calendar.total_s + 1e-6))
