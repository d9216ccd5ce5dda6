"""The simulated car of the closed loop: it follows a plan through the forward
simulation's physics under a TRUTH weather and says what its telemetry would.

:class:`SimulatedCar` is the plant of the loop (do-mpc's ``simulator``): give it a plan
(:meth:`~SimulatedCar.follow`), take its measurements a batch at a time
(:meth:`~SimulatedCar.drive`); a new plan is followed from where the car is. It drives
the whole remaining race through :func:`simulate_profile` at each new plan and reads its
telemetry off that trace, so a measurement costs an interpolation, not a time step.
"""

from __future__ import annotations

import datetime as dt
import math
from dataclasses import dataclass
from typing import Iterator, Sequence

import numpy as np
import pandas as pd

from strategist.errors import StrategistError
from strategist.estimator.state import Measurement
from strategist.model.problem import PlanningProblem
from strategist.model.solar import array_power_sun_facing, sky_at, stored_charge_energy
from strategist.model.vehicle import usable_energy_j
from strategist.model.weather import Weather
from strategist.nlp.ocp import InitialState
from strategist.plan import Plan
from strategist.simulator.forward import ForwardResult, simulate_profile

__all__ = ["SimulatedCar", "Sample", "truth_samples", "grid_speeds"]


@dataclass
class Sample:
    wall: dt.datetime
    """When (timezone-aware, to the microsecond, as the car's clock reports it)."""
    distance_m: float
    speed_ms: float
    soc: float
    phase: str
    """'drive', 'stop' (parked at a control stop) or 'night'."""
    ref: int
    """Index of the stop visit or camp for 'stop'/'night', of the fine point for 'drive'."""
    array_power_w: float | None = None
    """What the array delivers while driving, W (None when parked)."""
    lat: float = math.nan
    lon: float = math.nan
    """Where (degrees): the route at ``distance_m``."""
    power: "_Power | None" = None
    """What the car's BMS, MPPTs and motor controller say while driving (None when parked)."""

    @property
    def time(self) -> pd.Timestamp:
        return pd.Timestamp(self.wall)

    def measurement(self) -> Measurement:
        """What the car's telemetry says of this sample (readings within their valid ranges)."""
        pw = self.power
        return Measurement(time=self.wall, lat=self.lat, lon=self.lon,
                           speed_kmh=min(max(self.speed_ms * 3.6, 0.0), 250.0),
                           soc=min(max(self.soc, 0.0), 1.0),
                           array_power_w=(None if self.array_power_w is None
                                          else min(max(self.array_power_w, 0.0), 10000.0)),
                           battery_power_w=None if pw is None else pw.battery_power_w,
                           battery_current_a=None if pw is None else pw.battery_current_a,
                           battery_voltage_v=None if pw is None else pw.battery_voltage_v,
                           motor_power_w=None if pw is None else pw.motor_power_w,
                           air_speed_kmh=None if pw is None else pw.air_speed_kmh)


@dataclass(frozen=True)
class _Power:
    """The electrical readings of a driving sample."""

    battery_power_w: float
    battery_current_a: float
    battery_voltage_v: float
    motor_power_w: float
    air_speed_kmh: float


def _electrical(fwd: ForwardResult, vehicle, step: np.ndarray, soc: np.ndarray, rng, noise: float) -> list[_Power]:
    """The readings at fine steps ``step`` of a drive (its SoC ``soc``): the pack's terminal
    power, current and voltage (eq. 6: ``I = P_b / V_oc``, ``V = V_oc - I R``), the motor
    controller's power without the standing load, the speed through the air; each with a
    relative noise of ``noise`` (seeded)."""
    from strategist.model.vehicle import auxiliary_power_w, battery_parameters

    terms, v_step, wind_along = fwd.power_terms, fwd.step_speed_ms, fwd.wind_along_ms
    if terms is None or v_step is None or wind_along is None:
        raise ValueError("this forward result has no power terms")
    motor = terms["motor_w"][step]
    terminal = motor - fwd.solar_power_w[step]
    internal = fwd.battery_power_w[step]
    r_dis, r_chg, v_oc = battery_parameters(vehicle, np.clip(soc, 0.0, 1.0))
    v_oc = np.broadcast_to(np.asarray(v_oc, dtype=float), step.shape)
    current = internal / v_oc
    voltage = v_oc - current * np.where(current > 0, r_dis, r_chg)
    speed = v_step[step]
    air = speed - vehicle.body.wind_altitude_coefficient * wind_along[step]
    jitter = (lambda k=1.0: 1.0 + k * noise * rng.standard_normal(len(step))) if noise > 0 else (lambda k=1.0: 1.0)  # noqa: E731
    # A pack's voltage is read ten times more precisely than its current or power.
    cols = (terminal * jitter(), current * jitter(), voltage * jitter(0.1),
            (motor - auxiliary_power_w(vehicle)) * jitter(), np.maximum(air * 3.6 * jitter(), 0.0))
    return [_Power(*row) for row in zip(*(np.broadcast_to(c, step.shape).tolist() for c in cols))]


def _samples(walls: pd.DatetimeIndex, route, dist, speed, soc, phase: str, ref, solar=None,
             power: Sequence[_Power | None] | None = None) -> Iterator[Sample]:
    """Samples of one phase at once: the times, places and values as arrays (a pandas
    timestamp and a route lookup per sample were most of a closed loop's car)."""
    if len(walls) == 0:
        return
    when = walls.round("us").to_pydatetime()
    dist = np.broadcast_to(np.asarray(dist, dtype=float), (len(walls),))
    lat, lon = route.position_at(dist)
    speed, soc = (np.broadcast_to(np.asarray(a, dtype=float), (len(walls),)).tolist() for a in (speed, soc))
    ref = np.broadcast_to(np.asarray(ref, dtype=int), (len(walls),)).tolist()
    array = [None] * len(walls) if solar is None else np.maximum(solar, 0.0).tolist()
    power = power or [None] * len(walls)
    for k, (w, d, la, lo) in enumerate(zip(when, dist.tolist(), lat.tolist(), lon.tolist())):
        yield Sample(w, d, speed[k], soc[k], phase, ref[k], array[k], la, lo, power[k])


def _night_fractions(truth: Weather, vehicle, lat: float, lon: float, start: pd.Timestamp, end: pd.Timestamp,
                     times: pd.DatetimeIndex) -> np.ndarray:
    """Share of the night's charge collected by each of ``times`` (0 at start, 1 at end)."""
    step = 60.0
    grid = pd.DatetimeIndex(start + pd.to_timedelta(np.arange(0.0, (end - start).total_seconds() + step, step),
                                                    unit="s"))
    p = array_power_sun_facing(sky_at(truth, np.full(len(grid), lat), np.full(len(grid), lon), grid), vehicle)
    e = np.concatenate([[0.0], np.cumsum(stored_charge_energy(p[:-1, None], step, vehicle, axis=1))])
    total = e[-1]
    if total <= 0:
        return np.zeros(len(times))
    x = (times - start).total_seconds().to_numpy()
    return np.interp(x, (grid - start).total_seconds().to_numpy(), e / total)


def truth_samples(fwd: ForwardResult, route, calendar, truth: Weather, vehicle, *, period_s: float,
                  night_period_s: float, start_clock_s: float, rng=None, sensor_noise: float = 0.0) -> Iterator[Sample]:
    """The car's telemetry along a forward simulation, in time order: every
    ``period_s`` of race clock while driving or at a control stop, every
    ``night_period_s`` overnight (parked at the camp, charging). Driving samples carry
    the electrical readings (:func:`_electrical`, ``sensor_noise`` relative)."""
    rng = rng or np.random.default_rng(0)
    s, clock, soc, v = fwd.distance_m, fwd.clock_s, fwd.soc, fwd.speed_ms
    # The SoC without the nights' jumps is continuous in race clock; add them back below.
    jumps = np.zeros(len(s))
    for c in fwd.camps:
        jumps[c.point + (1 if c.in_stop else 0):] += c.soc_morning - c.soc_evening
    base = soc - jumps
    # A control stop holds the car at its point for the stop's time. The forward run
    # lumps its stop-and-go kinetic loss into the stop; the pack sees it as the car does:
    # the braking's regeneration on arrival, the restart's draw after the departure (a
    # re-plan made at the stop measures the first and plans the second).
    e_pack = usable_energy_j(vehicle)
    tl_c, tl_s, tl_q, tl_v = list(clock), list(s), list(base), list(v)
    for st in fwd.stops:
        kinetic = 0.5 * vehicle.body.mass_kg * float(v[st.point]) ** 2 / e_pack
        tl_c.append(st.arrival_clock_s + 1e-3)
        tl_s.append(st.distance_m)
        tl_q.append(st.soc_arrival + kinetic * vehicle.motor.regen_efficiency - jumps[st.point])
        tl_v.append(0.0)
        tl_c.append(st.departure_clock_s)
        tl_s.append(st.distance_m)
        tl_q.append(st.soc_departure + kinetic / vehicle.motor.efficiency - jumps[st.point])
        tl_v.append(0.0)
        tl_v[st.point] = 0.0
    order = np.argsort(np.asarray(tl_c), kind="stable")
    tc, ts, tq, tv = (np.asarray(a, dtype=float)[order] for a in (tl_c, tl_s, tl_q, tl_v))
    camp_of_night = {c.day: (k, c) for k, c in enumerate(fwd.camps)}
    nights = {n.day: n for n in calendar.nights()}
    finish = float(tc[-1])
    starts, lengths = calendar.day_starts_s, calendar.day_lengths_s
    for d in range(calendar.n_days):
        lo, hi = max(starts[d], start_clock_s), min(starts[d] + lengths[d], finish)
        if hi > lo:
            grid = np.arange(lo, hi, period_s)
            if hi == finish:
                grid = np.append(grid, finish)
            walls = calendar.wall_time_in_day(d, grid)
            dist, speed = np.interp(grid, tc, ts), np.interp(grid, tc, tv)
            q = np.interp(grid, tc, tq)
            for c in fwd.camps:  # the nights' charge behind each sample
                q = q + (grid >= nights[c.day].clock_s) * (c.soc_morning - c.soc_evening)
            phase = np.full(len(grid), -1)
            for j, st in enumerate(fwd.stops):
                phase[(grid >= st.arrival_clock_s) & (grid < st.departure_clock_s)] = j
            speed[phase >= 0] = 0.0
            point = np.searchsorted(s, dist)
            step = np.clip(point - 1, 0, max(len(fwd.solar_power_w) - 1, 0))
            solar = fwd.solar_power_w[step] if len(fwd.solar_power_w) else np.zeros(len(grid))
            # Runs of samples in one phase (driving, or parked at one stop), in time order.
            edges = np.flatnonzero(np.diff(phase)) + 1
            for a, b in zip(np.concatenate([[0], edges]), np.concatenate([edges, [len(grid)]])):
                run = slice(int(a), int(b))
                if phase[a] >= 0:
                    yield from _samples(walls[run], route, dist[run], 0.0, q[run], "stop", phase[run])
                else:
                    power = _electrical(fwd, vehicle, step[run], q[run], rng, sensor_noise) if len(fwd.solar_power_w) \
                        else None
                    solar_read = solar[run] * (1.0 + sensor_noise * rng.standard_normal(len(solar[run]))) \
                        if sensor_noise > 0 else solar[run]
                    yield from _samples(walls[run], route, dist[run], speed[run], q[run], "drive", point[run],
                                        solar_read, power)
        # The night after day d, if the car camps before the finish.
        night = nights.get(d)
        if night is None or d not in camp_of_night or night.clock_s >= finish:
            continue
        k, camp = camp_of_night[d]
        times = pd.DatetimeIndex(night.start + pd.to_timedelta(np.arange(0.0, (night.end - night.start).total_seconds(),
                                                                         night_period_s), unit="s"))[1:]
        frac = _night_fractions(truth, vehicle, camp.lat, camp.lon, night.start, night.end, times)
        yield from _samples(times, route, camp.distance_m, 0.0,
                            camp.soc_evening + frac * (camp.soc_morning - camp.soc_evening)
                            - _stop_charge_after_night(fwd, camp, night.clock_s), "night", k)


def _stop_charge_after_night(fwd: ForwardResult, camp, night_clock_s: float) -> float:
    """The share of a control stop's charge that its minutes after the night collect, SoC
    (0: the camp is not inside a stop). The forward simulation books a stop's whole
    charge at its point, before the night; the telemetry overnight must not show the
    morning's minutes of it already."""
    if not camp.in_stop:
        return 0.0
    st = next((v for v in fwd.stops if v.point == camp.point), None)
    if st is None or st.departure_clock_s <= st.arrival_clock_s:
        return 0.0
    after = np.clip((st.departure_clock_s - night_clock_s) / (st.departure_clock_s - st.arrival_clock_s), 0.0, 1.0)
    return float(after * (st.soc_departure - st.soc_arrival))


def _state_after(sample: Sample, fwd: ForwardResult, grid, calendar) -> InitialState:
    """Where the truth car continues after a re-plan made at ``sample``."""
    if sample.phase == "stop":
        st = fwd.stops[sample.ref]
        k = int(np.argmin(np.abs(grid.node_m - st.distance_m)))
        return InitialState(clock_s=st.arrival_clock_s, soc=st.soc_arrival, node=k, from_rest=True)
    if sample.phase == "night":
        c = fwd.camps[sample.ref]
        if c.in_stop:
            st = next(v for v in fwd.stops if v.point == c.point)
            k = int(np.argmin(np.abs(grid.node_m - st.distance_m)))
            return InitialState(clock_s=st.departure_clock_s, soc=c.soc_morning, node=k, from_rest=True, stop_done=True)
        k = grid.segment_at(c.distance_m)
        dist = None if c.distance_m - grid.node_m[k] < 1.0 else c.distance_m
        night_clock = calendar.nights()[c.day].clock_s
        return InitialState(clock_s=night_clock, soc=c.soc_morning, node=k, distance_m=dist, from_rest=True)
    i = min(sample.ref, len(fwd.distance_m) - 1)
    k = grid.segment_at(fwd.distance_m[i])
    dist = None if fwd.distance_m[i] - grid.node_m[k] < 1.0 else float(fwd.distance_m[i])
    return InitialState(clock_s=float(fwd.clock_s[i]), soc=float(fwd.soc[i]), node=k, distance_m=dist,
                        speed_ms=max(float(fwd.speed_ms[i]), 1.0), from_rest=False)


def grid_speeds(plan: Plan, grid, noise: float, rng) -> np.ndarray:
    """The plan's speeds at the car's grid nodes, m/s, interpolated by distance: a running
    service plans on its own grid (its step, its route's snaps), not the car's. Nodes
    behind the node at or before the plan's start are unused."""
    v = np.full(len(grid.node_m), 15.0)
    km, sp = plan.nodes.distance_km, plan.nodes.speed_kmh / 3.6
    node_km = grid.node_m / 1000.0
    k0 = max(int(np.searchsorted(node_km, km[0], side="right")) - 1, 0)
    v[k0:] = np.interp(node_km[k0:], km, sp)
    if noise > 0:
        v[k0:] *= 1.0 + noise * rng.standard_normal(len(v) - k0)
    return np.clip(v, 1.0, grid.node_limit_ms)




class SimulatedCar:
    """The car under the TRUTH weather, following one plan after another.

    Parameters
    ----------
    problem : PlanningProblem
        The race (route, grid, calendar, car); its weather is not used: ``truth`` is.
    truth : Weather
        The weather that really happens.
    telemetry_period_s, night_period_s : float
        A measurement every this many seconds while driving or at a control stop, and
        overnight (parked at the camp, charging).
    driver_noise : float
        Relative speed noise of the driver (0.03: 3 % rms about the plan), seeded.
    vehicle : VehicleConfig, optional
        The car as it really is (its physics drives the car; default: the problem's, the
        car the planner believes).
    sensor_noise : float
        Relative noise of the electrical readings (power, current, voltage, air speed), seeded.
    """

    def __init__(self, problem: PlanningProblem, truth: Weather, *, telemetry_period_s: float = 1.0,
                 night_period_s: float = 300.0, driver_noise: float = 0.0, seed: int = 0, vehicle=None,
                 sensor_noise: float = 0.0):
        self.problem, self.truth = problem, truth
        self.vehicle = vehicle or problem.vehicle
        self.telemetry_period_s, self.night_period_s = telemetry_period_s, night_period_s
        self.driver_noise = driver_noise
        self.sensor_noise = sensor_noise
        self.rng = np.random.default_rng(seed)
        self._sensor_rng = np.random.default_rng([seed, 1])
        self.state = InitialState(clock_s=0.0, soc=problem.start_soc, node=0, from_rest=True)
        """Where the car drives the current plan from."""
        self.plans_followed = 0
        self.done = False
        self.finished = False
        self.reason = ""
        self.ran_flat_km: float | None = None
        """Where the pack ran empty and the car stopped (None if it never did)."""
        self.battery_limited_m = 0.0
        """Distance driven slower than planned because the pack could not deliver the power."""
        self.times: list[dt.datetime] = []
        self.km: list[float] = []
        self.soc: list[float] = []
        self.trace: ForwardResult | None = None
        """The drive of the current plan to the finish (or where the pack runs flat)."""
        self._samples: Iterator[Sample] | None = None
        self._last: Sample | None = None

    def follow(self, plan: Plan) -> None:
        """Drive ``plan`` from where the car is now."""
        if not plan.has_speeds:
            raise ValueError(f"the plan has no usable speeds ({plan.status}: {plan.message})")
        p = self.problem
        if self.trace is not None and self._last is not None:
            self._count_limited(upto_m=self._last.distance_m)
            self.state = _state_after(self._last, self.trace, p.grid, p.calendar)
        s = self.state
        speeds = grid_speeds(plan, p.grid, self.driver_noise, self.rng)
        self.trace = simulate_profile(p.route, p.grid, p.calendar, self.truth, self.vehicle, speeds,
                                      start_node=s.node, start_clock_s=s.clock_s, start_soc=s.soc,
                                      from_rest=s.from_rest, start_distance_m=s.distance_m, stop_done=s.stop_done)
        self._samples = truth_samples(self.trace, p.route, p.calendar, self.truth, self.vehicle,
                                      period_s=self.telemetry_period_s, night_period_s=self.night_period_s,
                                      start_clock_s=s.clock_s, rng=self._sensor_rng, sensor_noise=self.sensor_noise)
        self._last = None
        self.plans_followed += 1

    def drive(self, seconds: float) -> list[Measurement]:
        """The car's measurements over the next ``seconds`` of its clock (fewer at the
        finish or where the pack runs flat: then :attr:`done` is set)."""
        if self._samples is None:
            raise RuntimeError("give the car a plan to follow first")
        assert self.trace is not None  # (set with the samples)
        out: list[Measurement] = []
        end = None
        for smp in self._samples:
            if not (math.isfinite(smp.soc) and math.isfinite(smp.distance_m) and math.isfinite(smp.speed_ms)):
                # Never reported: the simulated car's state is broken, not the car's battery.
                raise StrategistError(f"the simulated car's state is not finite at km {smp.distance_m / 1000:.0f} "
                                      f"({smp.wall.isoformat()}: SoC {smp.soc}, speed {smp.speed_ms} m/s)")
            if smp.soc < 0.0:
                # The pack is empty: the car stops where it ran flat (SoC 0), and is out.
                flat_m = self.trace.ran_flat_m if self.trace.ran_flat_m is not None else smp.distance_m
                self.ran_flat_km = min(flat_m, smp.distance_m) / 1000.0
                self._log(smp.wall, self.ran_flat_km, 0.0)
                self._end(f"ran flat: battery empty at km {self.ran_flat_km:.0f} ({smp.wall.isoformat()})",
                          upto_m=self.ran_flat_km * 1000.0)
                return out
            self._log(smp.wall, smp.distance_m / 1000.0, smp.soc)
            self._last = smp
            out.append(smp.measurement())
            end = end or smp.wall + dt.timedelta(seconds=seconds)
            if smp.wall >= end:
                return out
        # The trace is driven to its end: the finish, the last day's close, or empty.
        tr = self.trace
        if tr.ran_flat_m is not None:  # empty between two samples
            self.ran_flat_km = tr.ran_flat_m / 1000.0
            self._end(f"ran flat: battery empty at km {self.ran_flat_km:.0f}", upto_m=tr.ran_flat_m)
        else:
            self.finished = tr.finished
            self._end("finished" if tr.finished else "out of driving days before the finish", upto_m=np.inf)
        return out

    def _log(self, time: dt.datetime, km: float, soc: float) -> None:
        self.times.append(time)
        self.km.append(km)
        self.soc.append(soc)

    def _end(self, reason: str, upto_m: float) -> None:
        self.done, self.reason = True, reason
        self._count_limited(upto_m)

    def _count_limited(self, upto_m: float) -> None:
        """Add the distance of the current trace, up to ``upto_m``, that the pack held
        the car back on."""
        tr = self.trace
        if tr is not None and tr.battery_limited is not None and tr.battery_limited.any():
            steps = tr.battery_limited & (tr.distance_m[:-1] < upto_m)
            self.battery_limited_m += float(np.sum(np.diff(tr.distance_m)[steps]))
