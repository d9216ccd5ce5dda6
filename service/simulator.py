"""Closed-loop race simulation: a "truth" weather drives the car, the MPC loop plans.

The car follows the current plan's speed profile (with optional driver noise) through
the forward simulation's physics under the TRUTH weather; its telemetry goes into the
same MPC loop as the service (in process, through :class:`ServiceRuntime`, or to a
running service over HTTP); when the loop makes a new plan (at 07:30 each morning, on
arriving at a control stop, as chosen), the car follows that one from where it is. The
in-process loop writes the same MCAP flight log as the service, which ``strategist
replay`` accepts.
"""

from __future__ import annotations

import datetime as dt
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Iterator

import numpy as np
import pandas as pd

from strategist.config import ReplanSchedule
from strategist.controller.plan import Plan
from strategist.errors import InfeasibleError, InputError, SolverError, StrategistError
from strategist.model.solar import array_power_sun_facing, sky_at, stored_charge_energy
from strategist.model.weather import Weather
from strategist.nlp.ocp import InitialState
from strategist.simulator.forward import ForwardResult, simulate_profile
from telemetry import TelemetryRecord

from .runtime import RaceInputs, ServiceRuntime
from .settings import ServiceSettings

__all__ = ["simulate_race", "SimulationResult", "REPLAN_MODES"]

REPLAN_MODES = {
    "never": ReplanSchedule(daily_times=[], on_control_stop_arrival=False, on_forecast=False),
    "daily": ReplanSchedule(daily_times=[dt.time(7, 30)], on_control_stop_arrival=False, on_forecast=False),
    "stops": ReplanSchedule(daily_times=[dt.time(7, 30)], on_control_stop_arrival=True, on_forecast=False),
    # Closing the loop tighter: also whenever the SoC strays 4 % from the plan.
    "adaptive": ReplanSchedule(daily_times=[dt.time(7, 30)], on_control_stop_arrival=True, on_forecast=False,
                               soc_deviation=0.04, min_interval_min=20.0),
}


@dataclass
class Sample:
    time: pd.Timestamp
    distance_m: float
    speed_ms: float
    soc: float
    phase: str
    """'drive', 'stop' (parked at a control stop) or 'night'."""
    ref: int
    """Index of the stop visit or camp for 'stop'/'night', of the fine point for 'drive'."""
    array_power_w: float | None = None
    """What the array delivers while driving, W (None when parked)."""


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

    def to_json(self) -> dict:
        return dict(self.__dict__)


# ------------------------------------------------------------------ the MPC loop
class _InProcessLoop:
    def __init__(self, runtime: ServiceRuntime, clock_ref: list):
        self.rt = runtime
        self.clock_ref = clock_ref

    def current(self) -> tuple[str, Plan] | None:
        rec = self.rt.plan
        return None if rec is None else (rec.plan_id, Plan.from_dict(rec.plan))

    def post(self, records: list[TelemetryRecord]) -> list:
        self.clock_ref[0] = records[-1].time
        return self.rt.ingest(records).jobs

    def wait(self, jobs) -> None:
        for job in jobs:
            job.done.wait()

    def replans(self) -> int:
        return int(sum(s.value for m in self.rt.metrics.replans.collect() for s in m.samples
                       if s.name.endswith("_total")))

    def close(self) -> None:
        self.rt.close()


class _HttpLoop:
    def __init__(self, url: str, token: str, read_token: str | None):
        import httpx

        self.url = url
        self.w = httpx.Client(base_url=url, headers={"Authorization": f"Bearer {token}"}, timeout=600)
        self.r = httpx.Client(base_url=url, headers={"Authorization": f"Bearer {read_token or token}"}, timeout=60)
        self.n = 0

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
        on it (the service re-plans on a forecast only if its schedule says so)."""
        self._post("/v1/forecast", json=body)
        self._post("/v1/replan", params={"wait": "true"})

    def current(self):
        r = self._call("GET /v1/plan", lambda: self.r.get("/v1/plan"))
        if r.status_code != 200:
            return None
        rec = r.json()
        return rec["plan_id"], Plan.from_dict(rec["plan"])

    def post(self, records):
        r = self._post("/v1/telemetry", json=[rec.model_dump(mode="json") for rec in records])
        return [None] * r.json().get("replans_triggered", 0)

    def wait(self, jobs) -> None:
        if not jobs:
            return
        before = self.current()
        deadline = time.time() + 600
        while time.time() < deadline:  # the service re-plans in the background
            now = self.current()
            if now is not None and (before is None or now[0] != before[0]):
                self.n += 1
                return
            time.sleep(0.5)

    def replans(self) -> int:
        return self.n

    def close(self) -> None:
        self.w.close()
        self.r.close()


# ------------------------------------------------------------------ truth telemetry
def _night_fractions(truth: Weather, vehicle, lat: float, lon: float, start: pd.Timestamp, end: pd.Timestamp,
                     times: pd.DatetimeIndex) -> np.ndarray:
    """Share of the night's charge collected by each of ``times`` (0 at start, 1 at end)."""
    step = 60.0
    grid = pd.DatetimeIndex(start + pd.to_timedelta(np.arange(0.0, (end - start).total_seconds() + step, step), unit="s"))
    p = array_power_sun_facing(sky_at(truth, np.full(len(grid), lat), np.full(len(grid), lon), grid), vehicle)
    e = np.concatenate([[0.0], np.cumsum(stored_charge_energy(p[:-1, None], step, vehicle, axis=1))])
    total = e[-1]
    if total <= 0:
        return np.zeros(len(times))
    x = (times - start).total_seconds().to_numpy()
    return np.interp(x, (grid - start).total_seconds().to_numpy(), e / total)


def truth_samples(fwd: ForwardResult, route, calendar, truth: Weather, vehicle, *, period_s: float,
                  night_period_s: float, start_clock_s: float) -> Iterator[Sample]:
    """The car's telemetry along a forward simulation, in time order: every
    ``period_s`` of race clock while driving or at a control stop, every
    ``night_period_s`` overnight (parked at the camp, charging)."""
    s, clock, soc, v = fwd.distance_m, fwd.clock_s, fwd.soc, fwd.speed_ms
    # The SoC without the nights' jumps is continuous in race clock; add them back below.
    jumps = np.zeros(len(s))
    for c in fwd.camps:
        jumps[c.point + (1 if c.in_stop else 0):] += c.soc_morning - c.soc_evening
    base = soc - jumps
    # A control stop holds the car at its point for the stop's time.
    tl_c, tl_s, tl_q, tl_v = list(clock), list(s), list(base), list(v)
    for st in fwd.stops:
        tl_c.append(st.departure_clock_s)
        tl_s.append(st.distance_m)
        tl_q.append(st.soc_departure - jumps[st.point])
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
            solar = fwd.solar_power_w[np.clip(point - 1, 0, len(fwd.solar_power_w) - 1)] if len(fwd.solar_power_w) else \
                np.zeros(len(grid))
            for k in range(len(grid)):
                if phase[k] >= 0:
                    yield Sample(walls[k], float(dist[k]), 0.0, float(q[k]), "stop", int(phase[k]))
                else:
                    yield Sample(walls[k], float(dist[k]), float(speed[k]), float(q[k]), "drive", int(point[k]),
                                 max(float(solar[k]), 0.0))
        # The night after day d, if the car camps before the finish.
        night = nights.get(d)
        if night is None or d not in camp_of_night or night.clock_s >= finish:
            continue
        k, camp = camp_of_night[d]
        times = pd.DatetimeIndex(night.start + pd.to_timedelta(np.arange(0.0, (night.end - night.start).total_seconds(),
                                                                         night_period_s), unit="s"))[1:]
        frac = _night_fractions(truth, vehicle, camp.lat, camp.lon, night.start, night.end, times)
        for t, f in zip(times, frac):
            yield Sample(t, camp.distance_m, 0.0, camp.soc_evening + f * (camp.soc_morning - camp.soc_evening), "night", k)


def _state_after(sample: Sample, fwd: ForwardResult, grid, calendar) -> InitialState:
    """Where the truth car continues after a re-plan made at ``sample``."""
    node_of = lambda m: int(np.clip(np.searchsorted(grid.node_m, m, side="right") - 1, 0, grid.n_segments - 1))  # noqa: E731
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
        k = node_of(c.distance_m)
        dist = None if c.distance_m - grid.node_m[k] < 1.0 else c.distance_m
        night_clock = calendar.nights()[c.day].clock_s
        return InitialState(clock_s=night_clock, soc=c.soc_morning, node=k, distance_m=dist, from_rest=True)
    i = min(sample.ref, len(fwd.distance_m) - 1)
    k = node_of(fwd.distance_m[i])
    dist = None if fwd.distance_m[i] - grid.node_m[k] < 1.0 else float(fwd.distance_m[i])
    return InitialState(clock_s=float(fwd.clock_s[i]), soc=float(fwd.soc[i]), node=k, distance_m=dist,
                        speed_ms=max(float(fwd.speed_ms[i]), 1.0), from_rest=False)


def _has_speeds(plan: Plan) -> bool:
    """A plan the car can follow: a finite speed at every node (else it keeps the last one)."""
    sp = np.asarray(plan.nodes.get("speed_kmh", []), dtype=float) if plan.nodes else np.array([])
    return len(sp) > 0 and bool(np.all(np.isfinite(sp)))


def _grid_speeds(plan: Plan, grid, noise: float, rng) -> np.ndarray:
    """The plan's speeds at the car's grid nodes, m/s, interpolated by distance: a running
    service plans on its own grid (its step, its route's snaps), not the car's. Nodes
    behind the node at or before the plan's start are unused."""
    v = np.full(len(grid.node_m), 15.0)
    km = np.asarray(plan.nodes["distance_km"], dtype=float)
    sp = np.asarray(plan.nodes["speed_kmh"], dtype=float) / 3.6
    node_km = grid.node_m / 1000.0
    k0 = max(int(np.searchsorted(node_km, km[0], side="right")) - 1, 0)
    v[k0:] = np.interp(node_km[k0:], km, sp)
    if noise > 0:
        v[k0:] *= 1.0 + noise * rng.standard_normal(len(v) - k0)
    return np.clip(v, 1.0, grid.node_limit_ms)


def simulate_race(inputs: RaceInputs, truth: Weather, *, replan: str = "daily", log_path: str | Path | None = None,
                  step_km: float = 3.0, nowcast_window_h: float | None = None, nowcast_decay_h: float | None = None,
                  seed: int = 0, driver_noise: float = 0.0, telemetry_period_s: float = 1.0,
                  night_period_s: float = 300.0, batch_s: float = 60.0, url: str | None = None,
                  token: str | None = None, read_token: str | None = None, progress=None) -> SimulationResult:
    """Race the whole event in closed loop; see the module docstring. ``step_km`` and the
    nowcast's hours (PlannerSettings; None: its defaults) apply to the in-process loop: a
    service at ``url`` plans with its own."""
    if replan != "event" and replan not in REPLAN_MODES:
        raise ValueError(f"replan must be 'event' or one of {sorted(REPLAN_MODES)}")
    if url is not None and replan not in ("event", "never"):
        # A running service re-plans on its own event config's schedule: the car can follow
        # its plans or keep the first one, nothing in between.
        raise InputError(f"--replan {replan} cannot apply to a running service (--url): it re-plans on its own "
                         "event config's [replan] schedule; use --replan event (follow its plans) or never")
    t_wall = time.perf_counter()
    rng = np.random.default_rng(seed)
    # "event": the event config's own [replan] schedule, as the service would run it.
    event = inputs.event if replan == "event" else inputs.event.model_copy(update={"replan": REPLAN_MODES[replan]})
    inputs = RaceInputs(event, inputs.vehicle, inputs.route, inputs.forecast_body)
    clock_ref = [None]
    log_path = Path(log_path) if log_path else None
    if url is None:
        log_dir = log_path.parent if log_path else Path(".")
        settings = ServiceSettings(log_dir=log_dir, step_km=step_km, nowcast_window_h=nowcast_window_h,
                                   nowcast_decay_h=nowcast_decay_h, check_plans=True, replan_on_start=True)
        start_wall = pd.Timestamp(event.localize(event.start)).tz_convert("UTC") - pd.Timedelta(minutes=5)
        clock_ref[0] = start_wall.to_pydatetime()
        runtime = ServiceRuntime(settings, clock=lambda: clock_ref[0], inputs=inputs,
                                 log_file=log_path.name if log_path else "simulation.mcap", require_tokens=False)
        loop = _InProcessLoop(runtime, clock_ref)
        job = runtime.start()
        if job is not None:
            job.done.wait()
        problem = runtime.strategist.problem
    else:
        from strategist.controller.pipeline import prepare

        loop = _HttpLoop(url, token or "", read_token)
        if inputs.forecast_body is not None:
            loop.upload_forecast(inputs.forecast_body)
        problem = prepare(event, inputs.vehicle, inputs.route, truth)
        deadline = time.time() + 600
        while loop.current() is None and time.time() < deadline:
            time.sleep(1.0)
    route, grid, cal, vehicle = problem.route, problem.grid, problem.calendar, problem.vehicle
    current = loop.current()
    if current is None:
        why = getattr(getattr(loop, "rt", None), "last_failure", None) or "no answer from the MPC loop"
        loop.close()
        error = InfeasibleError if "feasib" in why.lower() else SolverError
        raise error(f"the MPC loop made no plan to start from: {why}")
    plan_id, plan = current
    if not _has_speeds(plan):
        loop.close()
        raise SolverError(f"the MPC loop's first plan has no usable speeds ({plan.status}: {plan.message})")
    state = InitialState(clock_s=0.0, soc=problem.start_soc, node=0, from_rest=True)
    followed = 1
    soc_trace, km_trace, times = [], [], []
    reason = ""
    finished = False
    fwd = None
    limited_m = 0.0
    ran_flat_km = None
    try:  # the service loop is closed whatever happens
        while True:
            speeds = _grid_speeds(plan, grid, driver_noise, rng)
            fwd = simulate_profile(route, grid, cal, truth, vehicle, speeds, start_node=state.node,
                                   start_clock_s=state.clock_s, start_soc=state.soc, from_rest=state.from_rest,
                                   start_distance_m=state.distance_m, stop_done=state.stop_done)
            batch: list[TelemetryRecord] = []
            cut = None
            batch_end = None
            for smp in truth_samples(fwd, route, cal, truth, vehicle, period_s=telemetry_period_s,
                                     night_period_s=night_period_s, start_clock_s=state.clock_s):
                if not (np.isfinite(smp.soc) and np.isfinite(smp.distance_m) and np.isfinite(smp.speed_ms)):
                    # Never posted: the simulated car's state is broken, not the car's battery.
                    raise StrategistError(f"the simulated car's state is not finite at km {smp.distance_m / 1000:.0f} "
                                          f"({smp.time.isoformat()}: SoC {smp.soc}, speed {smp.speed_ms} m/s)")
                if smp.soc < 0.0:
                    # The pack is empty: the car stops where it ran flat (SoC 0), and is out.
                    flat_m = fwd.ran_flat_m if fwd.ran_flat_m is not None else smp.distance_m
                    ran_flat_km = min(flat_m, smp.distance_m) / 1000.0
                    soc_trace.append(0.0)
                    km_trace.append(ran_flat_km)
                    times.append(smp.time)
                    reason = f"ran flat: battery empty at km {ran_flat_km:.0f} ({smp.time.isoformat()})"
                    break
                soc_trace.append(smp.soc)
                km_trace.append(smp.distance_m / 1000.0)
                times.append(smp.time)
                lat, lon = route.position_at(smp.distance_m)
                array_w = None if smp.array_power_w is None else float(np.clip(smp.array_power_w, 0.0, 10000.0))
                batch.append(TelemetryRecord(time=smp.time.round("us").to_pydatetime(), lat=float(lat), lon=float(lon),
                                             speed_kmh=float(np.clip(smp.speed_ms * 3.6, 0.0, 250.0)),
                                             soc=float(np.clip(smp.soc, 0.0, 1.0)), array_power_w=array_w))
                batch_end = batch_end or smp.time + pd.Timedelta(seconds=batch_s)
                if smp.time >= batch_end:
                    jobs = loop.post(batch)
                    batch, batch_end = [], None
                    if jobs and replan != "never":
                        loop.wait(jobs)
                        now = loop.current()
                        if now is not None and now[0] != plan_id and _has_speeds(now[1]):
                            cut = smp
                            plan_id, plan = now
                            break
                    if progress:
                        progress(smp.time)
            # The distance of this drive the pack held the car back on (up to where the car
            # left this plan, or stopped).
            if fwd.battery_limited is not None and fwd.battery_limited.any():
                upto = ran_flat_km * 1000.0 if reason else (cut.distance_m if cut is not None else np.inf)
                steps = fwd.battery_limited & (fwd.distance_m[:-1] < upto)
                limited_m += float(np.sum(np.diff(fwd.distance_m)[steps]))
            if reason:
                break
            if cut is None:
                if batch:
                    loop.post(batch)
                finished = fwd.finished
                if fwd.ran_flat_m is not None:  # empty between two samples
                    ran_flat_km = fwd.ran_flat_m / 1000.0
                    reason = f"ran flat: battery empty at km {ran_flat_km:.0f}"
                else:
                    reason = "finished" if finished else "out of driving days before the finish"
                break
            followed += 1
            state = _state_after(cut, fwd, grid, cal)
        replans = loop.replans()
    finally:
        loop.close()
    soc_arr = np.asarray(soc_trace) if soc_trace else np.array([state.soc])
    i_min = int(np.argmin(soc_arr))
    stop_time = sum(grid.stop_duration_s)
    driving = (fwd.finish_clock_s - stop_time) / 3600.0 if finished else None
    days = _day_summary(times, km_trace, soc_trace, cal)
    return SimulationResult(
        finished=finished, reason=reason, driving_time_h=driving,
        finish_time=cal.wall_time(fwd.finish_clock_s, arrival=True)[0].round("s").isoformat() if finished else None,
        min_soc=float(soc_arr[i_min]), min_soc_km=float(km_trace[i_min]) if km_trace else 0.0, replans=replans,
        plans_followed=followed, days=days, log=str(log_path) if (log_path and url is None) else None,
        wall_s=time.perf_counter() - t_wall, battery_limited_km=limited_m / 1000.0, ran_flat_km=ran_flat_km)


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
