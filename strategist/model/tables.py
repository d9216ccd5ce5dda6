"""Environment tables for the NLP: sun, night charge, wind and air on (place, race clock).

MODEL.md section 4 asks for ``P_drive(s, t)`` through a smooth interpolant. We tabulate
*cumulative* quantities instead, one row per planning segment (and one per control stop),
as functions of the race clock ``t``:

- ``solar``: ``int_0^t P(s, wall(t')) dt'``, J; array flat while driving (segment rows)
  or facing the sun (stop rows);
- ``night``: overnight energy stored at the row's place, released by a smooth ramp of
  width ``night_ramp_s`` just after each night's clock ``T_d`` (eq. 29-30), J; this is
  what the NLP's charge dynamics see (a wide ramp keeps IPOPT's Newton steps good);
- ``night_late`` and ``night_early``: the same energy released over only
  ``night_step_s``, just after and just before ``T_d``. The state of charge the car
  really has is the dynamics' SoC plus the charge still in the ramp; the NLP bounds the
  SoC from below with the late step and from above with the early one, so both bounds
  hold for the car whatever the grid (else it could plan to use, during the ramp,
  energy it cannot store at the camp);
- ``night_next``: the correction that makes the ramp deliver the camp's own energy where
  it changes along the road (see :func:`_next_row_difference`), J;
- ``nights_begun`` and ``time_after_nights``: how many nights have begun (a step of
  :data:`CAMP_STEP_S` centred on each night's clock, unitless) and the time since each
  began (its integral, s); the difference over a segment says which part of it lies
  after a camp inside it (the pack full of the night's charge spills *at the camp*,
  before the rest of the segment's drive; the SoC minimum holds *at* the camp);
- ``night_centred``: the night energy on that centred step, J (the spill at the camp
  and the minimum there, both seen where the camp is);
- ``wind``: ``int_0^t w_eff dt'`` along the segment's heading, m (only if the weather
  has wind);
- ``crosswind``: the same across the heading, m (only if the weather has wind and the
  car a yaw table: the drag area by the apparent wind's yaw);
- ``density``: ``int_0^t rho dt'``, kg s/m3 (only if the weather has temperatures).

A segment's mean of any of them is the difference of its row at the two node times over
the segment's duration: energy is conserved exactly whatever the table resolution, and
the night ramp telescopes, so each night delivers its full energy.

Each row is a cubic B-spline in ``t`` whose coefficients are the function's values at the
Greville abscissae (Schoenberg's variation-diminishing spline): shape-preserving, so flat
stretches stay flat and cumulative energy never decreases. All rows are laid end to end
on one axis (row ``r`` at ``r * span + t``): one spline, every row on the same knots less
its offset, which :meth:`EnvironmentTables.evaluate` uses to find a point's knots.
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from functools import cached_property

import numpy as np
import pandas as pd
from scipy.interpolate import BSpline, CubicHermiteSpline
from scipy.sparse.linalg import splu

from strategist.config import PlannerSettings, VehicleConfig
from strategist.model.racetime import RaceCalendar
from strategist.model.route import PlanningGrid
from strategist.model.solar import array_power_driving, array_power_sun_facing, parked_stored_energy, sky_at
from strategist.model.vehicle import air_density
from strategist.model.weather import Weather, crosswind, tailwind, wind_components

__all__ = ["EnvironmentTables", "build_tables", "night_energy_rows", "night_ramp"]

DEGREE = 3
INTERPOLATED = ("solar", "wind", "crosswind", "density")
"""Outputs whose spline passes through their values at the knots. Schoenberg's spline
(the others: the night family's steps must stay monotone and flat where they are flat)
is off a cumulative by about ``h^2/6`` times its second derivative, the power's slope:
under clouds that change by the half hour, 20 kJ in a segment's energy near each change
of trend, which added up to 0.015 SoC over a race."""
NIGHT_STATION_KM = 3.0
"""Spacing of the places where the overnight charge is evaluated, km (see build_tables)."""
CAMP_STEP_S = 60.0
"""Width of the step that says which part of a segment lies after a camp inside it, s."""


def night_ramp(x, lib=np):
    """Smooth step from 0 (x <= 0) to 1 (x >= 1), C2 (quintic smootherstep); ``lib``:
    NumPy, or CasADi for the NLP's symbols."""
    x = np.clip(x, 0.0, 1.0) if lib is np else lib.fmin(lib.fmax(x, 0.0), 1.0)
    return x**3 * (10.0 - 15.0 * x + 6.0 * x**2)


@dataclass(frozen=True)
class EnvironmentTables:
    """Cumulative environment tables; see the module docstring."""

    outputs: tuple[str, ...]
    clock_knots_s: np.ndarray
    """Race-clock sample points of every row."""
    values: np.ndarray
    """Cumulative values at the knots, shape (n_rows, n_knots, n_outputs)."""
    n_segment_rows: int
    night_clock_s: np.ndarray
    """Race clock T_d of each night."""
    night_energy_j: np.ndarray
    """Stored overnight energy at each row's place, shape (n_rows, n_nights), J."""
    night_ramp_s: float
    weather_name: str
    span_s: float
    spline_knots: np.ndarray
    spline_coeffs: np.ndarray
    """Concatenated B-spline: knots and coefficients, shape (n_coeffs, n_outputs)."""

    @property
    def n_rows(self) -> int:
        return self.values.shape[0]

    def stop_row(self, k: int) -> int:
        """Row index of the k-th control stop."""
        return self.n_segment_rows + k

    def output_index(self, name: str) -> int:
        return self.outputs.index(name)

    def clamp_clock(self, clock_s):
        return np.clip(clock_s, self.clock_knots_s[0], self.clock_knots_s[-1])

    @cached_property
    def _splines(self) -> list[BSpline]:
        """The concatenated spline, then its derivatives in the clock as asked for."""
        return [BSpline(self.spline_knots, self.spline_coeffs, DEGREE, extrapolate=False)]

    def spline(self, order: int = 0) -> BSpline:
        """The concatenated spline's derivative ``order`` in the clock (SciPy)."""
        while len(self._splines) <= order:
            self._splines.append(self._splines[-1].derivative(1))
        return self._splines[order]

    def evaluate(self, rows, clock_s, order: int = 0) -> np.ndarray:
        """The splines (exactly what the NLP sees) at table rows and clocks (s, held to
        the tables' span), their derivative ``order`` in the clock; shape (...,
        n_outputs).

        De Boor's recursion over all points at once (Cox-de Boor basis, Piegl and
        Tiller's A2.2), each point's knot interval found among its own row's knots
        (every row has the same, less its offset): SciPy's evaluation walks from the
        last point's interval to the next one's, and the NLP's points, departures then
        arrivals, had it walk back over a million knots at every call (most of a solve).
        """
        spline = self.spline(order)
        t, c, k = spline.t, spline.c, spline.k
        shape = np.broadcast_shapes(np.shape(rows), np.shape(clock_s))
        rows, clock = (a.ravel() for a in np.broadcast_arrays(np.asarray(rows, dtype=int),
                                                               self.clamp_clock(np.asarray(clock_s, dtype=float))))
        per_row = len(self.spline_knots) // self.n_rows
        local = t[:per_row]  # row 0's knots of this derivative: row r's less r x span
        i = np.clip(rows * per_row + np.searchsorted(local, clock, side="right") - 1, k, len(t) - k - 2)
        x = rows * self.span_s + clock
        left = [x - t[i + 1 - j] for j in range(k + 1)]
        right = [t[i + j] - x for j in range(k + 1)]
        basis = [np.ones_like(x)]
        for j in range(1, k + 1):
            saved = np.zeros_like(x)
            for r in range(j):
                temp = basis[r] / (right[r + 1] + left[j - r])
                basis[r] = saved + right[r + 1] * temp
                saved = left[j - r] * temp
            basis.append(saved)
        coeffs = np.take(c, i[:, None] + np.arange(-k, 1)[None, :], axis=0)  # (points, k + 1, outputs)
        out = np.einsum("pj,pjo->po", np.stack(basis, axis=1), coeffs)
        return out.reshape(*shape, len(self.outputs))

    def with_segment_rows(self, rows) -> EnvironmentTables:
        """The tables of a grid whose segments read these segment rows (a coarsened grid,
        see :meth:`PlanningGrid.coarsened`); stop rows kept. The rows' splines are
        unchanged: whole rows of the concatenated spline are picked."""
        keep = np.concatenate([np.asarray(rows, dtype=int), np.arange(self.n_segment_rows, self.n_rows)])
        k, m = len(self.spline_knots) // self.n_rows, len(self.outputs)
        blocks = np.concatenate([self.spline_coeffs, np.zeros((DEGREE + 1, m))]).reshape(self.n_rows, k, m)[keep]
        values = self.values[keep].copy()
        n_seg = len(rows)
        i_next, i_ramp, i_ref = (self.output_index(x) for x in ("night_next", "night", "night_centred"))
        for arr in (values, blocks):  # the next row is another one here: recompute (linear in the rows)
            arr[..., i_next] = _next_row_difference(arr[..., i_ramp] - arr[..., i_ref], n_seg)
        return replace(self, values=values, n_segment_rows=len(keep) - (self.n_rows - self.n_segment_rows),
                       night_energy_j=self.night_energy_j[keep], spline_knots=self.spline_knots[: len(keep) * k],
                       spline_coeffs=blocks.reshape(-1, m)[: -(DEGREE + 1)])


def _day_knots(calendar: RaceCalendar, step_s: float, ramp_s: float, step_ramp_s: float):
    """Per day: the coarse knots (every ``step_s``, both ends included) where the weather
    is sampled, and all knots: ten times denser over the morning's night ramp and denser
    still over its short step."""
    coarse, full = [], []
    fine = step_s / 10.0
    finest = step_ramp_s / 12.0
    for d, (t0, L) in enumerate(zip(calendar.day_starts_s, calendar.day_lengths_s)):
        k = np.linspace(t0, t0 + L, max(2, int(np.ceil(L / step_s)) + 1))
        coarse.append(k)
        if d > 0:
            k = np.union1d(k, t0 + np.arange(0.0, min(L, ramp_s + 2 * step_s) + fine / 2, fine))
            k = np.union1d(k, t0 + np.arange(0.0, min(L, step_ramp_s + 2 * fine) + finest / 2, finest))
        if d < calendar.n_days - 1:  # the early step ends at the next day's start
            end = t0 + L
            k = np.union1d(k, end - np.arange(0.0, min(L, step_ramp_s + 2 * fine) + finest / 2, finest))
        full.append(k)
    return coarse, full


def _with_breakpoints(coarse, full, calendar: RaceCalendar, weather: Weather, step_s: float):
    """The day knots plus the weather's own breakpoints (``weather.breakpoints()``, if it
    has them: a forecast's period midpoints), where its power changes slope. Sampled on
    a plain 10-minute grid, a power that turns at a half-hourly midpoint between two
    samples is integrated as a straight line: up to 30 kJ off in one segment's energy
    under clouds that change by the half hour. Breakpoints closer than a tenth of a step
    to a knot are left out (the knot already catches them)."""
    points = getattr(weather, "breakpoints", None)
    if points is None:
        return coarse, full
    wall = (pd.DatetimeIndex(points()) - pd.Timestamp(0, tz="UTC")) / pd.Timedelta(seconds=1)
    wall = np.asarray(wall, dtype=float)
    out_c, out_f = [], []
    for d, (kc, kf) in enumerate(zip(coarse, full)):
        t_open = (calendar.opens[d] - pd.Timestamp(0, tz="UTC")) / pd.Timedelta(seconds=1)
        clock = calendar.day_starts_s[d] + (wall - t_open)
        extra = clock[(clock > kc[0]) & (clock < kc[-1])]
        if extra.size:
            extra = extra[np.abs(extra[:, None] - kc[None, :]).min(axis=1) >= step_s / 10.0]
        out_c.append(np.union1d(kc, extra))
        out_f.append(np.union1d(kf, extra))
    return out_c, out_f


def _cumulative(coarse, values, full) -> np.ndarray:
    """Integrate per-day power samples into one cumulative series on the full knots.

    ``values[d]`` (n_places, len(coarse[d])) are rates at the coarse knots of day ``d``
    (its last sample is the rate at the day's close). The integral runs by trapezoid
    between coarse knots and is evaluated on the finer knots by cubic Hermite
    interpolation with the rate as slope.
    """
    knots = np.unique(np.concatenate(full))
    out = np.zeros((values[0].shape[0], len(knots)))
    base = np.zeros(values[0].shape[0])
    for kc, v, kf in zip(coarse, values, full):
        cum = np.concatenate([np.zeros((v.shape[0], 1)),
                              np.cumsum(0.5 * (v[:, 1:] + v[:, :-1]) * np.diff(kc), axis=1)], axis=1)
        cum += base[:, None]
        sel = np.searchsorted(knots, kf)
        out[:, sel] = CubicHermiteSpline(kc, cum, v, axis=1)(kf)
        base = cum[:, -1]
    return out


def _ramp_integral(x):
    """Integral of :func:`night_ramp` from -inf to ``x`` (in the ramp's widths)."""
    xc = np.clip(x, 0.0, 1.0)
    return xc**4 * (2.5 - 3.0 * xc + xc**2) + np.maximum(x - 1.0, 0.0)


def _next_row_difference(ramp_lead, n_segment_rows: int) -> np.ndarray:
    """``night_next``: per segment row ``k``, the ramp's lead over the centred step
    (``night - night_centred``) of row ``k + 1`` less that of row ``k`` (zero for the
    last segment and the stop rows).

    Why: the ramp credits each segment with *its own* row's overnight energy while it
    runs (the first minutes of the next morning), so where that energy changes along the
    road (clouds differ from town to town; Linke turbidity) the dynamics collect a mix
    of the rows the car drives through after its camp, not the camp's energy. Summed by
    parts, the sum of ``E_k (R(t_k+1) - R(t_k))`` over segments differs from the
    near-step's ``E_k (S(t_k+1) - S(t_k))`` by the sum of ``(R - S)(t_k+1) (E_k+1 - E_k)``:
    adding this column at each segment's arrival clock makes the night's total the
    energy of the row where the step falls, the camp's, whatever the ramp's width. The
    step is the centred one (the camp's place within a minute): on the late step, a
    node half a minute after the camp took the next row's energy (0.002 SoC where clouds
    change the evening's charge from one 3 km row to the next).
    Linear in the rows, so a coarsened grid recomputes it from its own rows
    (:meth:`EnvironmentTables.with_segment_rows`)."""
    out = np.zeros_like(ramp_lead)
    out[: n_segment_rows - 1] = ramp_lead[1:n_segment_rows] - ramp_lead[: n_segment_rows - 1]
    return out


def _to_rows(grid: PlanningGrid, per_place: np.ndarray, stations: np.ndarray) -> np.ndarray:
    """Values at stations (segment indices; their places first, then the control stops')
    to every segment row, linear in distance; stop rows stay as they are."""
    s_st, n = grid.seg_mid_m[stations], len(stations)
    seg = np.zeros((grid.n_segments, per_place.shape[1]))
    for j in range(per_place.shape[1]):
        seg[:, j] = np.interp(grid.seg_mid_m, s_st, per_place[:n, j])
    return np.concatenate([seg, per_place[n:]], axis=0)


def night_energy_rows(grid: PlanningGrid, calendar: RaceCalendar, weather: Weather, vehicle: VehicleConfig,
                      nights=None) -> np.ndarray:
    """The overnight energy a parked car stores at each table row, J, shape (n_rows,
    n_nights): the sun-facing array from each night's close to the next open (``nights``:
    indices into ``calendar.nights()``; default all).

    At stations of their own, :data:`NIGHT_STATION_KM` apart: a forecast's sites make
    bull's-eyes in its cloud field a few km wide (inverse-distance weights), and a low
    sun's charge, interpolated over the day stations' 10 km, was 0.002 SoC off at camps.
    """
    all_nights = calendar.nights()
    picked = [all_nights[j] for j in (range(len(all_nights)) if nights is None else nights)]
    n_seg, stops = grid.n_segments, np.asarray(grid.stop_nodes, dtype=int)
    st_night = _station_indices(n_seg, max(1, int(round(NIGHT_STATION_KM * 1000.0 / max(grid.step_m, 1.0)))))
    lat_n = np.concatenate([grid.seg_mid_lat[st_night], grid.node_lat[stops]])
    lon_n = np.concatenate([grid.seg_mid_lon[st_night], grid.node_lon[stops]])
    e_n = np.zeros((len(lat_n), len(picked)))
    for j, n in enumerate(picked):
        e_n[:, j] = parked_stored_energy(weather, vehicle, lat_n, lon_n, n.start, n.end, step_s=300.0)
    e_rows = _to_rows(grid, e_n, st_night)
    # A night that falls inside a control stop charges, in the NLP, at the row of the
    # segment leaving the stop (its node's place, 1-2 km on): the ramp then runs on one
    # row through the stop and on, and the correction (night_next) stays a
    # segment-to-segment one.
    e_rows[n_seg:] = e_rows[np.minimum(stops, n_seg - 1)]
    return e_rows


def _station_indices(n_segments: int, every: int) -> np.ndarray:
    idx = np.arange(0, n_segments, max(1, every))
    if idx[-1] != n_segments - 1:
        idx = np.append(idx, n_segments - 1)
    return idx


@dataclass(frozen=True)
class _Places:
    """Where the tables sample the weather: a station every ``table_station_km`` (segment
    midpoints), then each control stop (the sun-facing array's row)."""

    stations: np.ndarray
    lat: np.ndarray
    lon: np.ndarray
    heading_deg: np.ndarray
    alt_m: np.ndarray

    def grid_of(self, times: pd.DatetimeIndex):
        """Every place at every time, place-major: results reshape to (places, times)."""
        n = len(self.lat)
        tt = times[np.tile(np.arange(len(times)), n)]
        return np.repeat(self.lat, len(times)), np.repeat(self.lon, len(times)), tt


def _places(grid: PlanningGrid, settings: PlannerSettings) -> _Places:
    n_seg = grid.n_segments
    every = max(1, int(round(settings.table_station_km * 1000.0 / max(grid.step_m, 1.0))))
    st = _station_indices(n_seg, every)  # stations: a subset of segment midpoints
    stops = np.asarray(grid.stop_nodes, dtype=int)
    return _Places(st, np.concatenate([grid.seg_mid_lat[st], grid.node_lat[stops]]),
                   np.concatenate([grid.seg_mid_lon[st], grid.node_lon[stops]]),
                   np.concatenate([grid.seg_heading_deg[st], np.zeros(len(stops))]),
                   np.concatenate([grid.seg_alt_m[st], grid.seg_alt_m[np.minimum(stops, n_seg - 1)]]))


@dataclass
class _Samples:
    """The weather at the places, day by day on the coarse knots: array power (driving at
    the stations, sun-facing at the stops), the air's velocity and density where given."""

    solar: list[np.ndarray]
    u: list[np.ndarray]
    v: list[np.ndarray]
    rho: list[np.ndarray]
    has_wind: bool
    has_temp: bool


def _sample(weather: Weather, vehicle: VehicleConfig, calendar: RaceCalendar, coarse: list[np.ndarray],
            places: _Places) -> _Samples:
    out = _Samples([], [], [], [], False, False)
    n_st, n_places = len(places.stations), len(places.lat)
    for d, k in enumerate(coarse):
        la, lo, tt = places.grid_of(calendar.wall_time_in_day(d, k))
        n_t = len(k)
        sky = sky_at(weather, la, lo, tt)
        p_drive = array_power_driving(sky, vehicle, np.repeat(places.heading_deg, n_t)).reshape(n_places, n_t)
        p_stop = array_power_sun_facing(sky, vehicle).reshape(n_places, n_t)
        out.solar.append(np.concatenate([p_drive[:n_st], p_stop[n_st:]], axis=0))
        w = weather.wind(la, lo, tt)
        temp = weather.air_temperature(la, lo, tt)
        if d == 0:
            out.has_wind, out.has_temp = w is not None, temp is not None
        if (w is not None) != out.has_wind or (temp is not None) != out.has_temp:
            raise ValueError(f"weather {weather.name!r} gave wind or temperature for some days only")
        if w is not None:  # (out.has_wind)
            u, v = wind_components(*w)
            out.u.append(u.reshape(n_places, n_t))
            out.v.append(v.reshape(n_places, n_t))
        if out.has_temp:
            out.rho.append(air_density(np.asarray(temp, dtype=float), np.repeat(places.alt_m, n_t))
                           .reshape(n_places, n_t))
    return out


def _night_columns(grid: PlanningGrid, calendar: RaceCalendar, weather: Weather, vehicle: VehicleConfig,
                   settings: PlannerSettings, knots: np.ndarray) -> tuple[list[str], list[np.ndarray], np.ndarray,
                                                                          np.ndarray]:
    """The overnight charge's columns (night, its near-steps, the camp's step), the nights' clocks and each
    row's energy per night (J)."""
    night_clock = np.array([n.clock_s for n in calendar.nights()])
    e_rows = night_energy_rows(grid, calendar, weather, vehicle)
    outputs, columns = [], []
    for name, width, lead in (("night", settings.night_ramp_s, 0.0), ("night_late", settings.night_step_s, 0.0),
                              ("night_early", settings.night_step_s, settings.night_step_s)):
        outputs.append(name)
        columns.append(e_rows @ night_ramp((knots[:, None] - night_clock[None, :] + lead) / width).T)
    # Where the camp falls inside a segment: nights begun and the time since each began
    # (its integral), the same on every row, on a narrow step centred on the night's
    # clock: the near-steps, two minutes wide and ending or starting there, put a camp a
    # minute off, a large share of a 3 km segment.
    x = (knots[:, None] - night_clock[None, :]) / CAMP_STEP_S + 0.5
    for name, col in (("nights_begun", night_ramp(x).sum(axis=1)),
                      ("time_after_nights", CAMP_STEP_S * _ramp_integral(x).sum(axis=1))):
        outputs.append(name)
        columns.append(np.broadcast_to(col, (e_rows.shape[0], len(knots))).copy())
    # The night's energy on that same centred step: where a full pack spills and the
    # minimum is held at the camp, one view of where the camp is for both; and the row
    # whose energy the night delivers (the correction's reference).
    outputs.append("night_centred")
    columns.append(e_rows @ night_ramp(x).T)
    outputs.append("night_next")
    columns.append(_next_row_difference(columns[0] - columns[-1], grid.n_segments))
    return outputs, columns, night_clock, e_rows


def build_tables(grid: PlanningGrid, calendar: RaceCalendar, weather: Weather, vehicle: VehicleConfig,
                 settings: PlannerSettings) -> EnvironmentTables:
    """Evaluate the weather along the grid and build the NLP's cumulative tables."""
    coarse, full = _day_knots(calendar, settings.table_time_step_s, settings.night_ramp_s, settings.night_step_s)
    coarse, full = _with_breakpoints(coarse, full, calendar, weather, settings.table_time_step_s)
    knots = np.unique(np.concatenate(full))
    places = _places(grid, settings)
    sampled = _sample(weather, vehicle, calendar, coarse, places)
    to_rows = lambda per_place: _to_rows(grid, per_place, places.stations)  # noqa: E731
    outputs, columns = ["solar"], [to_rows(_cumulative(coarse, sampled.solar, full))]
    night_outputs, night_cols, night_clock, e_rows = _night_columns(grid, calendar, weather, vehicle, settings, knots)
    outputs += night_outputs
    columns += night_cols
    if sampled.has_wind:
        cu, cv = to_rows(_cumulative(coarse, sampled.u, full)), to_rows(_cumulative(coarse, sampled.v, full))
        heading = np.concatenate([grid.seg_heading_deg, np.zeros(len(grid.stop_nodes))])[:, None]
        columns.append(tailwind(cu, cv, heading))  # the air's velocity along the heading, integrated
        outputs.append("wind")
        if vehicle.body.yaw_table is not None:
            columns.append(crosswind(cu, cv, heading))
            outputs.append("crosswind")
    if sampled.has_temp:
        columns.append(to_rows(_cumulative(coarse, sampled.rho, full)))
        outputs.append("density")
    values = np.stack(columns, axis=2)
    spline_knots, coeffs, span = _concatenated_spline(knots, values, settings.table_time_step_s,
                                                      interpolate=[name in INTERPOLATED for name in outputs])
    return EnvironmentTables(
        outputs=tuple(outputs), clock_knots_s=knots, values=values, n_segment_rows=grid.n_segments,
        night_clock_s=night_clock, night_energy_j=e_rows, night_ramp_s=settings.night_ramp_s,
        weather_name=getattr(weather, "name", type(weather).__name__), span_s=span,
        spline_knots=spline_knots, spline_coeffs=coeffs,
    )


def _concatenated_spline(knots: np.ndarray, values: np.ndarray, pad_s: float, interpolate=None):
    """One cubic B-spline holding every row: row ``r`` lives on ``[r span, r span + T]``.

    Each row's knots are extended by three knots ``pad_s`` apart on both sides, so the
    knot vector is strictly increasing (no repeated knots) and rows never mix. Outputs
    flagged in ``interpolate`` get the spline through their values at the knots instead
    of Schoenberg's (see :data:`INTERPOLATED`).
    """
    n_rows, n_k, m = values.shape
    lo, hi = knots[0], knots[-1]
    ext = np.concatenate([lo - pad_s * np.arange(3, 0, -1), knots, hi + pad_s * np.arange(1, 4)])
    span = (hi - lo) + 8 * pad_s
    T = np.concatenate([r * span + ext for r in range(n_rows)])
    greville = (T[1:-3] + T[2:-2] + T[3:-1]) / 3.0  # len(T) - 4 coefficients
    row = np.clip(np.floor((greville - lo + 4 * pad_s) / span).astype(int), 0, n_rows - 1)
    local = greville - row * span
    # Values at the Greville points: linear between knots, and continued linearly with
    # the end slopes beyond the row's ends (holding them constant would bend the ends).
    pos = np.interp(np.clip(local, lo, hi), knots, np.arange(n_k, dtype=float))
    i0 = np.clip(np.floor(pos).astype(int), 0, n_k - 2)
    w = pos - i0
    flat = values.reshape(-1, m)  # (gathered by one index: values[row, i0] costs twice as much)
    at = row * n_k + i0
    coeffs = (1 - w)[:, None] * np.take(flat, at, axis=0) + w[:, None] * np.take(flat, at + 1, axis=0)
    slope_lo = (values[:, 1] - values[:, 0]) / (knots[1] - knots[0])
    slope_hi = (values[:, -1] - values[:, -2]) / (knots[-1] - knots[-2])
    for beyond, end, slope in ((local < lo, lo, slope_lo), (local > hi, hi, slope_hi)):
        i = np.flatnonzero(beyond)  # a few points a row
        coeffs[i] += (local[i] - end)[:, None] * slope[row[i]]
    if interpolate is not None and any(interpolate):
        cols = np.flatnonzero(interpolate)
        # Every row has the same local knots: one collocation matrix (banded, at the knots
        # and one point beyond each end, continued linearly) for all rows and outputs.
        x = ext[2:-2]
        design = BSpline.design_matrix(x, ext, DEGREE, extrapolate=True).tocsc()
        v = values[:, :, cols]
        rhs = np.concatenate([v[:, :1] - pad_s * slope_lo[:, None, cols], v,
                              v[:, -1:] + pad_s * slope_hi[:, None, cols]], axis=1)  # (n_rows, n_k + 2, n_cols)
        sol = splu(design).solve(np.ascontiguousarray(rhs.transpose(1, 0, 2).reshape(len(x), -1)))
        per_row = len(ext)
        block = np.zeros((n_rows, per_row, len(cols)))
        block[:, : per_row - DEGREE - 1] = sol.reshape(len(x), n_rows, len(cols)).transpose(1, 0, 2)
        coeffs[:, cols] = block.reshape(-1, len(cols))[: len(coeffs)]
    return T, coeffs, span
