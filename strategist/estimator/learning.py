"""Learning the real car and the forecast's real error from the car's own telemetry.

An MPC that plans on its vehicle TOML and its forecast is open-loop on that model: a car
that uses 10 % more than its TOML, or a forecast 20 % optimistic for days, drives the
pack down one re-plan after another, each "optimal" on the same wrong model. This module
is the estimator's other half (beside the race state): a Kalman filter on the model's
parameters, fed from the telemetry the car sends anyway, whose estimates the re-plans use
(offset-free MPC) and whose uncertainties the robust back-off uses.

The filter's state (each relative to the car's TOML and the forecast, prior mean 0):

==================  ======================================================================
``drag``            c_D A relative error: the drag area is ``(1 + drag)`` times the TOML's
``rolling``         C_r relative error (its speed term scaled alike)
``rolling_c1``      an extra speed term of C_r, per km/h, in units of 1e-5
``auxiliary``       an extra standing electrical load, in units of 100 W
``log_array``       log of the array's effective efficiency over the TOML's
``log_sun_bias``    log of the sun over the forecast's, the forecast's persistent bias
``sun_now``         log of the sun over the biased forecast now: clouds the forecast
                    misplaced, an Ornstein-Uhlenbeck error with the forecast's correlation
                    time (``sun_error_correlation_h``), which the 2 h nowcast also sees
==================  ======================================================================

Rows (measurements), each built from consecutive telemetry records over a bin of fixed
wall-clock time (so the same records give the same rows whenever they are processed:
the service rebuilds the estimate from its flight log):

- **drive power** (bins of :data:`POWER_BIN_S`): the pack's terminal power plus the
  array's (or the motor controller's own power) against the model's electrical power for
  the measured speeds, accelerations and grades (:func:`strategist.model.vehicle.drive_power`,
  the physics of the NLP and the forward simulation), linear in the car's four
  parameters. Intervals where the model regenerates, or where the car starts or stops,
  are left out (their efficiency is another one).
- **array** (bins of :data:`ARRAY_BIN_S`, driving): log of the measured array energy over
  the model's for the forecast's sky: ``log_array + log_sun_bias + sun_now``.
- **state of charge** (bins of :data:`SOC_BIN_S`), only where no power is measured: the
  SoC's fall while driving against the model's, which sees the car and, without array
  power, the sun too.

Outliers (a row more than :data:`OUTLIER_Z` sigma off) are counted and left out; rows
between 2.5 and that are down-weighted (Huber). The array and the sun's bias are told
apart only by their priors (array 8 %, bias 15 % by default): for a re-plan on the same
forecast only their product matters; a new forecast keeps the array and part of the bias
(:meth:`ModelLearner.new_forecast`).

With battery power (or current and voltage) the pack is learned too, outside the filter:
its usable energy from the SoC's change against the energy drawn (:data:`ENERGY_BIN_S`
bins), its resistance from the voltage's drop with current within a minute (current and
voltage only). Parameters the data do not identify stay at their prior and say so
(``identified`` false: the posterior sigma is more than half the prior's).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np
import pandas as pd

from strategist.config import CorrectionConfig, PlannerSettings, VehicleConfig
from strategist.estimator._spread import BlockSpread
from strategist.estimator._wind import WindBias
from strategist.model.solar import array_power_driving, sky_at
from strategist.model.vehicle import battery_internal_power, battery_parameters, drive_power, usable_energy_j
from strategist.model.weather import Weather, tailwind, wind_components

__all__ = ["ModelLearner", "LearnedModel", "ParameterEstimate", "STATES", "POWER_BIN_S", "ARRAY_BIN_S",
           "SOC_BIN_S", "ENERGY_BIN_S"]

STATES = ("drag", "rolling", "rolling_c1", "auxiliary", "log_array", "log_sun_bias", "sun_now")
DRAG, ROLL, C1, AUX, ARRAY, BIAS, NOW = range(len(STATES))
CAR = slice(DRAG, AUX + 1)
SUN = slice(ARRAY, NOW + 1)
C1_UNIT = 1e-5
"""The filter's unit of ``rolling_c1``: C_r per km/h."""
AUX_UNIT_W = 100.0
"""The filter's unit of ``auxiliary``, W."""

POWER_BIN_S = 60.0
ARRAY_BIN_S = 600.0
SOC_BIN_S = 1200.0
ENERGY_BIN_S = 1800.0
RESISTANCE_BIN_S = 60.0
BINS = {"drive_power": POWER_BIN_S, "array": ARRAY_BIN_S, "soc": SOC_BIN_S, "energy": ENERGY_BIN_S,
        "resistance": RESISTANCE_BIN_S, "wind": ARRAY_BIN_S}
"""Each kind of row's bin of wall-clock time, s."""
PLAUSIBLE_CHANGE = {"drag_scale": 0.5, "rolling_scale": 0.5, "array_scale": 0.5, "energy_scale": 0.5,
                    "auxiliary_power_delta_w": 200.0}
"""How far the plans follow a learned correction from the TOML's (relative for the
scales, W for the standing load): readings that say a car has 3.7 times its pack or
twice its drag are a wrong sensor, sign or TOML, not a car; the plan holds the bound,
the estimate (``parameters``) shows what the readings said, ``held`` names it."""

MIN_DRIVE_KMH = 15.0
"""Slower than this at either end of an interval: a start or a stop, not cruising."""
MAX_INTERVAL_S = 120.0
"""Records further apart than this are not one interval (a gap in the telemetry)."""
MIN_TRACTION_SHARE = 0.8
"""An interval enters the drive-power rows only where the model's wheel force pulls:
at least this share of its drive power above the standing load (no regen inside)."""
OUTLIER_Z = 6.0
HUBER_Z = 2.5
POWER_REL_NOISE = 0.03
"""A drive-power bin's error, relative (sensors, the grade's and the wind's errors)..."""
POWER_ABS_NOISE_W = 15.0
"""... plus this, W."""
ARRAY_LOG_NOISE = 0.03
"""An array bin's error beyond the sun's (the sensor, the panel's temperature), log."""
SOC_NOISE = 0.003
"""A SoC reading's error (resolution and noise of a BMS), SoC."""
RESISTANCE_MIN_SAMPLES = 5
"""Current and voltage readings a one-minute bin needs for the resistance's slope..."""
RESISTANCE_MIN_SWING_A = 1.0
"""... and the least swing of its current, A (and a tenth of its mean)."""
NOW_PRIOR_ROWS = 12.0
"""Weight of the prior on the clouds' spread and correlation, in array rows (10-min bins)."""
NOW_CORRELATION_S = (900.0, 12 * 3600.0)
"""The clouds' learned correlation time lies within these, s."""
WIND_AHEAD_M = 300e3
"""The road ahead whose headings the learned wind's drag is averaged over, m."""
MIN_MODEL_ARRAY_J = 50.0 * ARRAY_BIN_S
"""Modelled array energy of a bin below this (dawn, dusk): no array row, J."""


@dataclass(frozen=True)
class ParameterEstimate:
    """One learned parameter: its estimate, 1-sigma, prior, and whether the data identify it."""

    value: float
    std: float
    prior: float
    prior_std: float
    unit: str
    identified: bool

    def to_json(self) -> dict[str, Any]:
        return {"value": self.value, "std": self.std, "prior": self.prior, "prior_std": self.prior_std,
                "unit": self.unit, "identified": self.identified}


@dataclass(frozen=True)
class LearnedModel:
    """What the learner believes of the car and the sun, as the planner takes it."""

    correction: CorrectionConfig
    """The car's correction on its TOML (its own ``[correction]`` included): what the NLP,
    the forward check and the nowcast plan with."""
    sun_bias: float
    """The forecast's sun times this is the sun (1: unbiased)."""
    sun_gain_log_std: float
    """1-sigma of log(array x bias) (the learned array energy's error, fully correlated
    over the race)."""
    sun_error_rel: float
    """1-sigma of the sun's relative error hour to hour about the biased forecast."""
    sun_error_correlation_s: float
    """... and the correlation time that gives its measured variance over hours, s."""
    car_cov: np.ndarray
    """Posterior covariance of the four car states (filter units)."""
    parameters: dict[str, ParameterEstimate]
    rows: dict[str, int]
    """Rows taken so far by kind (and outliers left out)."""
    forecast: str = ""
    """The forecast source the bias is of."""
    held: tuple[str, ...] = ()
    """The corrections held at their plausible bound (:data:`PLAUSIBLE_CHANGE`): the
    readings say more, which a car does not do: a sensor, a sign or the TOML is wrong."""
    wind_error_ms: float | None = None
    """1-sigma of the wind along the road the plans may still be wrong by, m/s, half a
    risk horizon ahead (None: no air speed measured; the settings' prior stands)."""
    wind_bias_ms: tuple[float, float] | None = None
    """The forecast's wind error as measured, east and north, m/s (None: not measured)."""
    wind_drag_factor: float = 1.0
    """The drag the learned wind adds on the road ahead at the car's speed, as a factor on
    the drag area (1: none; in :attr:`plan_correction`, not in the car's ``correction``)."""

    @property
    def plan_correction(self) -> CorrectionConfig:
        """What the plans take: the car's correction with the learned wind's drag on the
        road ahead in its drag area (the air's, not the car's: a fitted car, a calibrated
        TOML and the learned car's power leave it out)."""
        if self.wind_drag_factor == 1.0:
            return self.correction
        return self.correction.model_copy(update={"drag_scale": self.correction.drag_scale * self.wind_drag_factor})

    @property
    def sun_gain(self) -> float:
        """Array x bias over the TOML's array under the forecast: the NLP's factor on its
        tables' array energy."""
        return float(self.correction.array_scale * self.sun_bias)

    def to_json(self) -> dict[str, Any]:
        return {"correction": self.correction.model_dump(), "sun_bias": self.sun_bias, "held": list(self.held),
                "sun_gain_log_std": self.sun_gain_log_std, "sun_error_rel": self.sun_error_rel,
                "sun_error_correlation_h": self.sun_error_correlation_s / 3600.0,
                "wind_error_ms": self.wind_error_ms, "wind_drag_factor": self.wind_drag_factor,
                "wind_bias_ms": None if self.wind_bias_ms is None else list(self.wind_bias_ms),
                "parameters": {k: v.to_json() for k, v in self.parameters.items()}, "rows": dict(self.rows),
                "forecast": self.forecast}


@dataclass
class _Record:
    t: float
    distance_m: float
    speed_ms: float
    soc: float
    moving: bool
    terminal_w: float | None
    motor_w: float | None
    array_w: float | None
    current_a: float | None
    voltage_v: float | None
    air_speed_ms: float | None


@dataclass
class _Scalar:
    """A scalar Bayesian regression y = beta x (prior beta ~ N(mean, var))."""

    mean: float
    var: float
    prior: float
    prior_var: float
    n: int = 0

    def update(self, x: float, y: float, r: float) -> None:
        s = x * x * self.var + r
        k = self.var * x / s
        self.mean += k * (y - x * self.mean)
        self.var *= 1.0 - k * x
        self.n += 1


@dataclass
class _Driving:
    """Driving intervals as the rows see them (one entry per interval; the measured powers
    at both ends, shape (2, n))."""

    t0: np.ndarray
    dt: np.ndarray
    due: dict[str, np.ndarray]
    f0: np.ndarray
    """The model's electrical power at the prior car, W..."""
    jac: np.ndarray
    """... and its change for a unit step of each car state, W (n, 4)."""
    aux0: float
    pulling: np.ndarray
    term: np.ndarray
    arr: np.ndarray
    mot: np.ndarray
    has_term: np.ndarray
    has_arr: np.ndarray
    has_mot: np.ndarray
    sun: np.ndarray | None
    """The model's array power for the forecast's sky, W (None: not needed)."""
    heading: np.ndarray
    """The road's heading, degrees clockwise from north."""
    speed: np.ndarray
    """The wheel's mean speed, m/s."""
    wind_error: np.ndarray
    """The measured tailwind less the forecast's, m/s (NaN: no air speed)."""


def _base_correction(vehicle: VehicleConfig) -> CorrectionConfig:
    return vehicle.correction


class ModelLearner:
    """The car's and the sun's parameters from telemetry (see the module).

    Parameters
    ----------
    route : Route
        For the grade, heading and place of each record.
    vehicle : VehicleConfig
        The car as its TOML says (the prior).
    weather : Weather
        The forecast the plans believe (the array rows' reference).
    settings : PlannerSettings
        Priors and drift (``learn_*``), the sun's correlation time.
    drift : bool
        Let the car's parameters drift slowly (online: a car's effective drag follows a
        wind the forecast lacks); False for an offline calibration.
    """

    def __init__(self, route, vehicle: VehicleConfig, weather: Weather, settings: PlannerSettings, *,
                 drift: bool = True):
        self.route, self.vehicle, self.weather, self.settings = route, vehicle, weather, settings
        self.drift = drift
        s = settings
        c1_prior = s.learn_rolling_c1_std / C1_UNIT
        self._prior_std = np.array([s.learn_drag_std, s.learn_rolling_std, c1_prior,
                                    s.learn_auxiliary_std_w / AUX_UNIT_W, s.learn_array_std, s.learn_sun_bias_std,
                                    s.learn_sun_now_std])
        self.x = np.zeros(len(STATES))
        self.P = np.diag(self._prior_std**2)
        self.enabled = {"car": s.learn_car, "sun": s.learn_sun}
        if not s.learn_car:
            self.P[CAR, CAR] = 0.0
        if not s.learn_sun:
            self.P[SUN, SUN] = 0.0
        self.wind = WindBias(self._wind_prior_ms(weather), s.wind_error_correlation_h * 3600.0)
        """The forecast's wind error, where the car sends its air speed."""
        e0 = s.learn_energy_std
        self.energy = _Scalar(1.0, e0**2, 1.0, e0**2)  # beta = E_toml / E
        r0 = s.learn_resistance_std
        self.resistance = _Scalar(1.0, r0**2, 1.0, r0**2)
        self._res_sxy = self._res_sxx = 0.0
        self.rows: dict[str, int] = {"drive_power": 0, "array": 0, "soc": 0, "energy": 0, "resistance": 0,
                                     "outliers": 0}
        self.forecast = getattr(weather, "name", "forecast")
        self._now_sq, self._now_n = 0.0, 0
        self._jensen = [0.0, 0.0, 0.0]
        """Sums over the array rows of the forecast's energy, it times the row's log and the
        measured energy (J): their mean log against the log of their ratio (:meth:`_sun_offset`)."""
        """Squares and count of the array rows' departures from the learned bias (the
        clouds of now, as measured: :meth:`sun_now_std`)..."""
        self._now_lag, self._now_lag_sq = 0.0, 0.0
        self._now_prev: tuple | None = None
        """... and the products of consecutive departures (:meth:`sun_now_correlation_s`)."""
        self._now_blocks = BlockSpread(bin_s=ARRAY_BIN_S)
        """... and their means over hours (:meth:`sun_error_correlation_s`)."""
        self._records: list[_Record] = []
        self._last: tuple[float, float] | None = None
        """(epoch s, distance m) of the newest record: where the road ahead starts."""
        self._done = {k: -math.inf for k in BINS}
        """Per kind of row: its bins ending at or before this epoch second are processed."""
        self._t_filter: float | None = None
        """Epoch second the filter's state is at (the time-correlated states' clock)."""

    # ------------------------------------------------------------------ input
    def add(self, t: float, distance_m: float | None, rec, moving: bool) -> None:
        """Take one record (a validated measurement) the estimator placed at ``distance_m``
        at epoch second ``t``; ``moving``: driving (not parked, not the night)."""
        if distance_m is None or rec.soc is None:
            return
        if self._records and t <= self._records[-1].t:
            return
        terminal = rec.battery_power_w
        current, voltage = getattr(rec, "battery_current_a", None), getattr(rec, "battery_voltage_v", None)
        if terminal is None and current is not None and voltage is not None:
            terminal = current * voltage
        air = getattr(rec, "air_speed_kmh", None)
        self._last = (float(t), float(distance_m))
        self._records.append(_Record(t, float(distance_m), rec.speed_kmh / 3.6, float(rec.soc), bool(moving), terminal,
                                     getattr(rec, "motor_power_w", None), rec.array_power_w, current, voltage,
                                     None if air is None else air / 3.6))

    def new_forecast(self, weather: Weather) -> None:
        """A new forecast from now on: the rows so far are taken on the old one first; the
        array is kept, and the bias only as far as the settings trust a source to stay as
        biased as it was (``learn_sun_bias_carryover``); the clouds of now are the
        forecast's again."""
        self.update(final=True)
        keep = self.settings.learn_sun_bias_carryover
        prior = self._prior_std[BIAS] ** 2
        self.x[BIAS] *= keep
        self.P[BIAS, :] *= keep
        self.P[:, BIAS] *= keep
        self.P[BIAS, BIAS] += (1.0 - keep * keep) * prior
        self.x[NOW] = 0.0
        self.P[NOW, :] = 0.0
        self.P[:, NOW] = 0.0
        self.P[NOW, NOW] = self.sun_now_std() ** 2 if self.enabled["sun"] else 0.0
        self._now_sq, self._now_n = 0.0, 0
        self._jensen = [0.0, 0.0, 0.0]
        self._now_lag, self._now_lag_sq, self._now_prev = 0.0, 0.0, None
        self._now_blocks.reset()
        self.wind = self.wind.carried(self._wind_prior_ms(weather), keep)
        self.weather = weather
        self.forecast = getattr(weather, "name", "forecast")

    def _wind_prior_ms(self, weather: Weather) -> float:
        """The wind error's prior 1-sigma for a forecast with or without a wind, m/s."""
        s = self.settings
        return s.wind_error_forecast_ms if getattr(weather, "has_wind", False) else s.wind_error_ms

    # ------------------------------------------------------------------ processing
    def update(self, final: bool = False) -> None:
        """Process every complete bin of the records taken (``final``: all of them, the
        last bins too; a log's end). Each kind of row waits for its own bins to be
        complete, so the same records give the same rows whenever this runs."""
        recs = self._records
        if len(recs) < 2:
            return
        t = np.array([r.t for r in recs])
        upto = {k: t[-1] + 1.0 if final else math.floor(t[-1] / size) * size for k, size in BINS.items()}
        lo, hi = min(self._done.values()), max(upto.values())
        # Intervals (i, i + 1) starting in bins some kind has not processed and can now.
        idx = np.arange(len(recs) - 1)
        idx = idx[(t[idx] >= lo) & (t[idx] < hi)]
        if len(idx):
            t0 = t[idx]
            due = {k: (t0 >= self._done[k]) & (t0 < upto[k]) for k in BINS}
            self._process(recs, idx, due)
        self._done = {k: max(self._done[k], upto[k]) for k in BINS}
        # Keep the records the kinds still need (and the last: the next interval starts there).
        keep_from = min(int(np.searchsorted(t, min(self._done.values()), side="left")), len(recs) - 1)
        del recs[:keep_from]

    def _process(self, recs: list[_Record], idx: np.ndarray, due: dict[str, np.ndarray]) -> None:
        a = [recs[i] for i in idx]
        b = [recs[i + 1] for i in idx]
        col = lambda rs, name: np.array([np.nan if getattr(r, name) is None else getattr(r, name) for r in rs],  # noqa: E731
                                        dtype=float)
        t0, t1 = col(a, "t"), col(b, "t")
        dt = t1 - t0
        s0, s1 = col(a, "distance_m"), col(b, "distance_m")
        v0, v1 = col(a, "speed_ms"), col(b, "speed_ms")
        q0, q1 = col(a, "soc"), col(b, "soc")
        moving = np.array([x.moving and y.moving for x, y in zip(a, b)])
        ok = (dt > 0) & (dt <= MAX_INTERVAL_S)
        u = 0.5 * (v0 + v1)
        drive = ok & moving & (np.minimum(v0, v1) * 3.6 >= MIN_DRIVE_KMH) & (s1 > s0)
        # A position that moved unlike the wheel speed says (a GPS jump): not this interval.
        drive &= np.abs((s1 - s0) / np.where(dt > 0, dt, 1.0) - u) <= 0.3 * np.maximum(u, 1.0)
        rows: list[tuple[float, str, Any]] = []  # (time, kind, payload) in time order
        if (drive & (due["drive_power"] | due["array"] | due["soc"] | due["wind"])).any():
            rows += self._drive_rows(a, b, drive, due, t0, dt, s0, s1, v0, v1, u, q0, q1)
        self._energy_and_resistance(a, b, ok, due, t0, dt, q0, q1)
        rows.sort(key=lambda r: r[0])
        for t_row, kind, payload in rows:
            if kind == "wind":
                self.wind.correct(t_row, *payload)
                continue
            self._predict(t_row)
            self._correct(kind, *payload)

    def _drive_rows(self, a, b, drive, due, t0, dt, s0, s1, v0, v1, u, q0, q1) -> list:
        """The rows of the driving intervals ``drive`` whose bins are ``due``: drive power,
        array and (where no power is measured) SoC."""
        sel = np.flatnonzero(drive & (due["drive_power"] | due["array"] | due["soc"] | due["wind"]))
        iv = self._driving(a, b, sel, {k: m[sel] for k, m in due.items()}, t0, dt, s0, s1, v0, v1, u)
        out = self._power_rows(iv) + self._array_rows(iv) + self._wind_rows(iv)
        no_power = ~(iv.has_term | iv.has_mot) & iv.due["soc"]
        if no_power.any():
            out += self._soc_rows(sel, no_power, iv.has_arr, iv.arr, iv.sun, iv.f0, iv.jac, t0, dt, q0, q1)
        return out

    def _driving(self, a, b, sel, due, t0, dt, s0, s1, v0, v1, u) -> _Driving:
        """The model of the intervals ``sel``: its electrical power at the prior car and its
        Jacobian in the car's states, where it pulls, the measured powers, the sun."""
        veh, settings = self.vehicle, self.settings
        ds = u[sel] * dt[sel]  # the wheel's distance: the speed sensor, not the GPS
        accel = (v1[sel] ** 2 - v0[sel] ** 2) / (2.0 * ds)
        span = np.maximum(s1[sel] - s0[sel], 1.0)
        slope = np.clip((self.route.altitude_at(s1[sel]) - self.route.altitude_at(s0[sel])) / span,
                        -settings.max_grade, settings.max_grade)
        heading = self.route.heading_between(s0[sel], s1[sel])
        times = pd.DatetimeIndex(pd.to_datetime(t0[sel] + 0.5 * dt[sel], unit="s", utc=True))
        lat, lon = self.route.position_at(0.5 * (s0[sel] + s1[sel]))
        measured, forecast = self._tailwinds(a, b, sel, u, lat, lon, times, heading)
        wind = np.where(np.isnan(measured), forecast, measured)
        base = _base_correction(veh)
        f0, traction = drive_power(u[sel], accel, slope, veh, wind_along_ms=wind, correction=base)
        aux0 = veh.motor.auxiliary_power_w + base.auxiliary_power_delta_w
        jac = np.empty((len(sel), 4))
        for j, dx in enumerate(self._unit_steps()):
            fj, _ = drive_power(u[sel], accel, slope, veh, wind_along_ms=wind, correction=self._correction(dx, base))
            jac[:, j] = fj - f0
        pull = (f0 - aux0) > 0.0
        share = np.where(pull, jac[:, DRAG] + jac[:, ROLL], 0.0)  # how much of the drive the resistances are
        pulling = pull & (traction > 0.0) & ((f0 - aux0) >= MIN_TRACTION_SHARE * np.abs(f0 - aux0)) & (share > 0)
        term, arr, mot = (np.array([[np.nan if getattr(r, name) is None else getattr(r, name) for r in rs]
                                    for rs in (a, b)])[:, sel] for name in ("terminal_w", "array_w", "motor_w"))
        has_term, has_arr, has_mot = (~np.isnan(x).any(axis=0) for x in (term, arr, mot))
        sun = None
        if (has_arr.any() and self.enabled["sun"]) or (has_term & ~has_arr).any() or not (has_term | has_mot).all():
            sun = array_power_driving(sky_at(self.weather, lat, lon, times), veh, heading)
        return _Driving(t0[sel], dt[sel], due, f0, jac, aux0, pulling, term, arr, mot, has_term, has_arr, has_mot, sun,
                        heading, u[sel], measured - forecast)

    def _tailwinds(self, a, b, sel, u, lat, lon, times, heading) -> tuple[np.ndarray, np.ndarray]:
        """The wind along the road, m/s: from the measured air speed where the car sends it
        (NaN where not), and the forecast's (calm without one)."""
        air = np.array([np.nan if (a[i].air_speed_ms is None or b[i].air_speed_ms is None)
                        else 0.5 * (a[i].air_speed_ms + b[i].air_speed_ms) for i in sel])
        alpha = max(self.vehicle.body.wind_altitude_coefficient, 1e-6)
        forecast = np.zeros(len(sel))
        w = self.weather.wind(lat, lon, times) if len(sel) else None
        if w is not None:
            forecast = tailwind(*wind_components(*w), heading)
        return (u[sel] - air) / alpha, forecast

    def _wind_rows(self, iv: _Driving) -> list:
        """The wind per bin: the measured tailwind less the forecast's, time-weighted, on
        the bin's mean heading (the car's own air speed: only where it sends it)."""
        ok = np.isfinite(iv.wind_error) & iv.due["wind"]
        if not ok.any() or not self.enabled["sun"]:
            return []
        out = []
        bins = np.floor(iv.t0 / ARRAY_BIN_S)
        rad = np.radians(iv.heading)
        for bin_id in np.unique(bins[ok]):
            m = ok & (bins == bin_id)
            w = iv.dt[m]
            if w.sum() < 0.25 * ARRAY_BIN_S:  # a few seconds of driving say little of a bin's wind
                continue
            heading = math.degrees(math.atan2(float(w @ np.sin(rad[m])), float(w @ np.cos(rad[m]))))
            row = (float(w @ iv.wind_error[m] / w.sum()), heading, float(w @ iv.speed[m] / w.sum()))
            out.append((float((bin_id + 1) * ARRAY_BIN_S), "wind", row))
        return out

    def _power_rows(self, iv: _Driving) -> list:
        """Drive power per bin: terminal + array (the car's draw, kind 1), the motor's own
        (no standing load, 2), or the pack's alone (the drive less the array, 3)."""
        out = []
        bins = np.floor(iv.t0 / POWER_BIN_S)
        kind = np.where(iv.has_term & iv.has_arr, 1, np.where(iv.has_mot, 2, np.where(iv.has_term, 3, 0)))
        term, arr, mot = iv.term, iv.arr, iv.mot
        for k in (1, 2, 3):
            use = iv.pulling & (kind == k) & iv.due["drive_power"]
            if not use.any() or not (self.enabled["car"] or (k == 3 and self.enabled["sun"])):
                continue
            y = {1: 0.5 * (term[0] + term[1] + arr[0] + arr[1]), 2: 0.5 * (mot[0] + mot[1]),
                 3: 0.5 * (term[0] + term[1])}[k]
            for bin_id in np.unique(bins[use]):
                m = use & (bins == bin_id)
                w_dt = iv.dt[m]
                tot = w_dt.sum()
                h = np.zeros(len(STATES))
                h[CAR] = (iv.jac[m] * w_dt[:, None]).sum(axis=0) / tot
                model = float((iv.f0[m] * w_dt).sum() / tot)
                if k == 2:  # the motor's own power has no standing load in it
                    h[AUX] = 0.0
                    model -= iv.aux0
                if k == 3:
                    # The pack's power is the drive less the array: the sun's states too,
                    # linearised at their estimate (model = f0 + J x_car - g S).
                    g = math.exp(self.x[ARRAY] + self.x[BIAS] + self.x[NOW])
                    assert iv.sun is not None  # (modelled for rows with the terminal power but not the array's)
                    s_mean = float((iv.sun[m] * w_dt).sum() / tot)
                    h[SUN] = -g * s_mean
                    model -= g * s_mean + float(h[SUN] @ self.x[SUN])
                ym = float((y[m] * w_dt).sum() / tot)
                r = (POWER_REL_NOISE * abs(ym) + POWER_ABS_NOISE_W) ** 2
                out.append((float((bin_id + 1) * POWER_BIN_S), "drive_power", (h, ym, model, r)))
        return out

    def _array_rows(self, iv: _Driving) -> list:
        """The array per bin: log of the measured over the modelled energy."""
        if iv.sun is None or not iv.has_arr.any() or not self.enabled["sun"]:
            return []
        out = []
        abins = np.floor(iv.t0 / ARRAY_BIN_S)
        e_meas = 0.5 * (iv.arr[0] + iv.arr[1]) * iv.dt
        e_model = iv.sun * iv.dt
        for bin_id in np.unique(abins[iv.has_arr & iv.due["array"]]):
            m = iv.has_arr & iv.due["array"] & (abins == bin_id)
            em, eo = float(e_meas[m].sum()), float(e_model[m].sum())
            if eo < MIN_MODEL_ARRAY_J * (iv.dt[m].sum() / ARRAY_BIN_S) or em <= 0:
                continue
            h = np.zeros(len(STATES))
            h[SUN] = 1.0
            row = (h, math.log(em / eo), 0.0, ARRAY_LOG_NOISE**2, eo)
            out.append((float((bin_id + 1) * ARRAY_BIN_S), "array", row))
        return out

    def _soc_rows(self, sel, no_power, has_arr, arr, sun, f0, jac, t0, dt, q0, q1) -> list:
        veh = self.vehicle
        e = usable_energy_j(veh, self._pack_correction())
        g = math.exp(self.x[ARRAY] + self.x[BIAS] + self.x[NOW])
        p_arr = np.where(has_arr, 0.5 * (arr[0] + arr[1]), g * (sun if sun is not None else 0.0))
        net = f0 - p_arr
        corr = self._pack_correction()
        kappa = (battery_internal_power(net + 1.0, veh, correction=corr)
                 - battery_internal_power(net, veh, correction=corr))
        p_int = battery_internal_power(net, veh, correction=corr)
        sbins = np.floor(t0[sel] / SOC_BIN_S)
        dq = (q1 - q0)[sel]
        out = []
        for bin_id in np.unique(sbins[no_power]):
            m = no_power & (sbins == bin_id)
            w_dt = dt[sel][m]
            h = np.zeros(len(STATES))
            if self.enabled["car"]:
                h[CAR] = -(kappa[m, None] * jac[m] * w_dt[:, None]).sum(axis=0) / e
            sun_part = ~has_arr[m]
            if sun_part.any() and self.enabled["sun"] and sun is not None:
                h[SUN] = float((kappa[m][sun_part] * g * sun[m][sun_part] * w_dt[sun_part]).sum()) / e
            model = -float((p_int[m] * w_dt).sum()) / e - float(h[SUN] @ self.x[SUN])
            y = float(dq[m].sum())
            r = 2.0 * SOC_NOISE**2 + (0.02 * model) ** 2
            out.append((float((bin_id + 1) * SOC_BIN_S), "soc", (h, y, model, r)))
        return out

    def _energy_and_resistance(self, a, b, ok, due, t0, dt, q0, q1) -> None:
        """The pack's usable energy (SoC change against energy drawn) and resistance (the
        voltage's drop with current), where the telemetry has them."""
        veh = self.vehicle
        term = np.array([[np.nan if r.terminal_w is None else r.terminal_w for r in rs] for rs in (a, b)])
        use = ok & ~np.isnan(term).any(axis=0) & due["energy"]
        if use.any():
            corr = self._pack_correction()
            p_int = battery_internal_power(0.5 * (term[0] + term[1]), veh, correction=corr)
            e0 = veh.battery.energy_j
            bins = np.floor(t0 / ENERGY_BIN_S)
            for bin_id in np.unique(bins[use]):
                m = use & (bins == bin_id)
                x = -float((p_int[m] * dt[m]).sum()) / e0
                if abs(x) < 0.02:
                    continue
                y = float((q1 - q0)[m].sum())
                # y = x / energy_scale: beta = 1 / energy_scale.
                self.energy.update(x, y, 2.0 * SOC_NOISE**2 + (0.01 * x) ** 2)
                self.rows["energy"] += 1
        cur = np.array([[np.nan if r.current_a is None else r.current_a for r in rs] for rs in (a, b)])
        vol = np.array([[np.nan if r.voltage_v is None else r.voltage_v for r in rs] for rs in (a, b)])
        use = ok & ~np.isnan(cur).any(axis=0) & ~np.isnan(vol).any(axis=0) & (cur.min(axis=0) > 0.5) & due["resistance"]
        if use.any():
            r_dis = float(np.atleast_1d(battery_parameters(veh, float(np.nanmean(q0[use])))[0])[0])
            bins = np.floor(t0 / RESISTANCE_BIN_S)
            for bin_id in np.unique(bins[use]):
                m = np.flatnonzero(use & (bins == bin_id))
                i = np.concatenate([cur[0, m], cur[1, m[-1:]]])
                v = np.concatenate([vol[0, m], vol[1, m[-1:]]])
                # A swing of the current well beyond its sensor's noise: else that noise
                # pulls the slope towards zero (regression dilution).
                if len(i) < RESISTANCE_MIN_SAMPLES or np.ptp(i) < max(RESISTANCE_MIN_SWING_A, 0.1 * abs(i.mean())):
                    continue
                # Within a minute V_oc stands still: V = V_oc - R I, the slope of V on I is
                # -R, its error from the bin's own scatter (the sensors' noise as it is).
                di, dv = i - i.mean(), v - v.mean()
                sxx, sxy = float(di @ di), float(di @ dv)
                if sxx <= 0.0:
                    continue
                resid = float(dv @ dv) - sxy * sxy / sxx
                slope_var = max(resid, 0.0) / (len(i) - 2) / sxx
                scale, scale_var = -sxy / sxx / r_dis, slope_var / r_dis**2
                if scale_var <= 0.0 or scale_var > 4.0 * self.resistance.prior_var:
                    continue  # too little swing in the current to say anything
                self.resistance.update(1.0, scale, scale_var)
                self.rows["resistance"] += 1

    # ------------------------------------------------------------------ the filter
    def _unit_steps(self) -> list[np.ndarray]:
        return [np.eye(4)[j] for j in range(4)]

    def _correction(self, dx: np.ndarray, base: CorrectionConfig) -> CorrectionConfig:
        """The correction with the car's states ``dx`` (filter units) on ``base``."""
        return base.model_copy(update={
            "drag_scale": base.drag_scale * (1.0 + dx[DRAG]),
            "rolling_scale": base.rolling_scale * (1.0 + dx[ROLL]),
            "rolling_per_kmh_delta": base.rolling_per_kmh_delta + dx[C1] * C1_UNIT,
            "auxiliary_power_delta_w": base.auxiliary_power_delta_w + dx[AUX] * AUX_UNIT_W,
        })

    def _pack_correction(self) -> CorrectionConfig:
        base = _base_correction(self.vehicle)
        return base.model_copy(update={"energy_scale": base.energy_scale * self._energy_scale(),
                                       "resistance_scale": base.resistance_scale * self._resistance_scale()})

    def _energy_scale(self) -> float:
        return 1.0 / max(self.energy.mean, 0.2) if self.settings.learn_car else 1.0

    def _resistance_scale(self) -> float:
        return max(self.resistance.mean, 0.05) if self.settings.learn_car else 1.0

    def _predict(self, t: float) -> None:
        """Carry the filter to epoch second ``t``: the clouds of now decay to the forecast's
        bias, the bias and (online) the car drift a little."""
        if self._t_filter is None:
            self._t_filter = t
            return
        dt = t - self._t_filter
        if dt <= 0:
            return
        self._t_filter = t
        s = self.settings
        phi = math.exp(-dt / self.sun_now_correlation_s())
        self.x[NOW] *= phi
        self.P[NOW, :] *= phi
        self.P[:, NOW] *= phi
        if self.enabled["sun"]:
            self.P[NOW, NOW] += self.sun_now_std() ** 2 * (1.0 - phi * phi)
            self.P[BIAS, BIAS] += s.learn_sun_bias_drift_per_day**2 * dt / 86400.0
        if self.drift and self.enabled["car"]:
            q = s.learn_car_drift_per_day**2 * dt / 86400.0
            self.P[DRAG, DRAG] += q
            self.P[ROLL, ROLL] += q

    def _correct(self, kind: str, h: np.ndarray, y: float, f0: float, r: float, weight_j: float = 0.0) -> None:
        """One scalar measurement ``y`` of ``f0 + h x`` with variance ``r`` (robust);
        ``weight_j``: an array row's modelled energy."""
        if kind == "array":
            sums = self._jensen
            sums[0] += weight_j
            sums[1] += weight_j * y
            sums[2] += weight_j * math.exp(y)
            f0 = -self._sun_offset()
        s = float(h @ self.P @ h) + r
        if s <= 0:
            return
        nu = y - f0 - float(h @ self.x)
        z = nu / math.sqrt(s)
        if abs(z) > OUTLIER_Z:
            self.rows["outliers"] += 1
            return
        if kind == "array":  # how far the sun is from the biased forecast now: the clouds' spread
            dep = y - f0 - float(self.x[ARRAY] + self.x[BIAS])
            self._now_sq += dep * dep
            self._now_n += 1
            if self._now_prev is not None and abs(self._t_filter - self._now_prev[0] - ARRAY_BIN_S) < 1.0:
                self._now_lag += dep * self._now_prev[1]
                self._now_lag_sq += self._now_prev[1] ** 2
            self._now_prev = (self._t_filter, dep)
            if self._t_filter is not None:
                self._now_blocks.add(self._t_filter, dep)
        if abs(z) > HUBER_Z:  # Huber: the row counts as if its noise were larger
            r *= abs(z) / HUBER_Z
            s = float(h @ self.P @ h) + r
        k = self.P @ h / s
        self.x += k * nu
        self.P -= np.outer(k, h @ self.P)
        self.P = 0.5 * (self.P + self.P.T)
        self.rows[kind] += 1

    def _sun_offset(self) -> float:
        """How far the rows' mean log of measured over forecast sun lies below the log of
        their energies' ratio (Jensen's gap: the clouds scatter the ratio), from the rows so
        far, shrunk to 0 by :data:`NOW_PRIOR_ROWS` pseudo-rows. The filter's rows are
        logs; with this offset its bias is of the energy (what the plan sums), not of the
        median bin. Its size depends on how much smoother the forecast is than the sky (0
        where both scatter alike), so it is measured, not assumed log-normal."""
        w, wy, we = self._jensen
        if w <= 0.0 or we <= 0.0:
            return 0.0
        gap = max(math.log(we / w) - wy / w, 0.0)
        n = self._now_n
        return gap * n / (n + NOW_PRIOR_ROWS)

    def sun_now_std(self) -> float:
        """1-sigma of the sun's departure from the biased forecast (log): the array rows'
        root mean square about the learned bias, shrunk to the prior (``learn_sun_now_std``)
        by :data:`NOW_PRIOR_ROWS` pseudo-rows (two hours of bins)."""
        prior = self._prior_std[NOW]
        return float(math.sqrt((NOW_PRIOR_ROWS * prior**2 + self._now_sq) / (NOW_PRIOR_ROWS + self._now_n)))

    def sun_now_correlation_s(self) -> float:
        """Correlation time of the clouds' departures, s: from the lag-one autocorrelation
        of consecutive array rows (10 min apart), shrunk to the prior
        (``sun_error_correlation_h``) by :data:`NOW_PRIOR_ROWS` pseudo-rows."""
        tau0 = self.settings.sun_error_correlation_h * 3600.0
        rho0, s0 = math.exp(-ARRAY_BIN_S / tau0), self._prior_std[NOW] ** 2
        rho = (NOW_PRIOR_ROWS * rho0 * s0 + self._now_lag) / (NOW_PRIOR_ROWS * s0 + self._now_lag_sq)
        rho = min(max(rho, math.exp(-ARRAY_BIN_S / NOW_CORRELATION_S[0])),
                  math.exp(-ARRAY_BIN_S / NOW_CORRELATION_S[1]))
        return float(-ARRAY_BIN_S / math.log(rho))

    def sun_error_correlation_s(self) -> float:
        """The correlation time the risk sums the clouds' error with, s: the one that gives
        the departures' measured variance over blocks of hours (:class:`BlockSpread`; the
        clouds' timing errors cancel over a day as an exponential of the lag-one
        correlation does not), shrunk to :meth:`sun_now_correlation_s`."""
        return self._now_blocks.correlation_s(self.sun_now_std(), self.sun_now_correlation_s())

    # ------------------------------------------------------------------ persistence
    def state_dict(self) -> dict[str, Any]:
        """The filter as plain JSON data (the flight log's ``/estimate``): restored with
        :meth:`load_state`, the learner goes on from where it was."""
        return {"states": list(STATES), "x": self.x.tolist(), "P": self.P.tolist(),
                "energy": self.energy.__dict__.copy(), "resistance": self.resistance.__dict__.copy(),
                "rows": dict(self.rows), "now_sq": self._now_sq, "now_n": self._now_n, "jensen": list(self._jensen),
                "now_lag": self._now_lag, "now_lag_sq": self._now_lag_sq, "now_prev": self._now_prev,
                "now_blocks": self._now_blocks.state(), "wind": self.wind.state(),
                "done": {k: (v if math.isfinite(v) else None) for k, v in self._done.items()},
                "t_filter": self._t_filter, "forecast": self.forecast,
                "records": [r.__dict__.copy() for r in self._records], "last": self._last}

    def load_state(self, state: dict[str, Any]) -> None:
        """Go on from a :meth:`state_dict` (records newer than it are taken as they come)."""
        if list(state.get("states", ())) != list(STATES):
            raise ValueError(f"an estimate of other states ({state.get('states')}) cannot be restored")
        self.x = np.asarray(state["x"], dtype=float)
        self.P = np.asarray(state["P"], dtype=float)
        self.energy = _Scalar(**state["energy"])
        self.resistance = _Scalar(**state["resistance"])
        self.rows = dict(state["rows"])
        self._now_sq, self._now_n = float(state["now_sq"]), int(state["now_n"])
        self._jensen = [float(v) for v in state.get("jensen", (0.0, 0.0, 0.0))]
        self._now_lag, self._now_lag_sq = float(state["now_lag"]), float(state["now_lag_sq"])
        self._now_prev = None if state["now_prev"] is None else tuple(state["now_prev"])
        self._now_blocks.load(state.get("now_blocks"))
        self.wind.load(state.get("wind"))
        self._done = {k: -math.inf if state["done"].get(k) is None else float(state["done"][k]) for k in BINS}
        self._t_filter = state["t_filter"]
        self.forecast = state.get("forecast", self.forecast)
        self._records = [_Record(**r) for r in state.get("records", [])]
        last = state.get("last")
        self._last = None if last is None else (float(last[0]), float(last[1]))

    # ------------------------------------------------------------------ output
    def estimate(self) -> LearnedModel:
        """The model the next re-plan plans with (the bins complete so far)."""
        base = _base_correction(self.vehicle)
        x, std = self.x, np.sqrt(np.maximum(np.diag(self.P), 0.0))
        prior = self._prior_std
        corr = self._correction(x, base).model_copy(update={
            "array_scale": base.array_scale * math.exp(x[ARRAY]),
            "energy_scale": base.energy_scale * self._energy_scale(),
            "resistance_scale": base.resistance_scale * self._resistance_scale()})
        veh, body = self.vehicle, self.vehicle.body
        ident = lambda i: bool(prior[i] > 0 and std[i] < 0.5 * prior[i])  # noqa: E731
        params = {
            "drag_area_m2": ParameterEstimate(
                body.drag_coefficient * body.frontal_area_m2 * corr.drag_scale,
                body.drag_coefficient * body.frontal_area_m2 * base.drag_scale * std[DRAG],
                body.drag_coefficient * body.frontal_area_m2 * base.drag_scale,
                body.drag_coefficient * body.frontal_area_m2 * base.drag_scale * prior[DRAG], "m2", ident(DRAG)),
            "rolling_resistance": ParameterEstimate(
                body.rolling_resistance * corr.rolling_scale, body.rolling_resistance * base.rolling_scale * std[ROLL],
                body.rolling_resistance * base.rolling_scale,
                body.rolling_resistance * base.rolling_scale * prior[ROLL],
                "", ident(ROLL)),
            "rolling_resistance_per_kmh": ParameterEstimate(
                body.rolling_resistance_per_kmh * corr.rolling_scale + corr.rolling_per_kmh_delta, std[C1] * C1_UNIT,
                body.rolling_resistance_per_kmh * base.rolling_scale + base.rolling_per_kmh_delta,
                prior[C1] * C1_UNIT, "1/(km/h)", ident(C1)),
            "auxiliary_power_w": ParameterEstimate(
                veh.motor.auxiliary_power_w + corr.auxiliary_power_delta_w, std[AUX] * AUX_UNIT_W,
                veh.motor.auxiliary_power_w + base.auxiliary_power_delta_w, prior[AUX] * AUX_UNIT_W, "W", ident(AUX)),
            "array_efficiency": ParameterEstimate(
                veh.array.efficiency * corr.array_scale, veh.array.efficiency * corr.array_scale * std[ARRAY],
                veh.array.efficiency * base.array_scale, veh.array.efficiency * base.array_scale * prior[ARRAY],
                "", ident(ARRAY)),
            "sun_bias": ParameterEstimate(math.exp(x[BIAS]), math.exp(x[BIAS]) * std[BIAS], 1.0, prior[BIAS], "",
                                          ident(BIAS)),
            "battery_energy_j": self._scalar_estimate(self.energy, veh.battery.energy_j * base.energy_scale, "J",
                                                      invert=True),
            "battery_resistance_ohm": self._scalar_estimate(
                self.resistance, veh.battery.resistance_discharge_ohm * base.resistance_scale, "ohm"),
        }
        gain_var = self.P[ARRAY, ARRAY] + self.P[BIAS, BIAS] + 2.0 * self.P[ARRAY, BIAS]
        corr, held = _held(corr, base)
        wind_error, factor = self._wind_ahead()
        return LearnedModel(correction=corr, sun_bias=float(math.exp(x[BIAS])), held=held,
                            wind_error_ms=wind_error, wind_drag_factor=factor,
                            wind_bias_ms=(float(self.wind.x[0]), float(self.wind.x[1])) if self.wind.rows else None,
                            sun_gain_log_std=float(math.sqrt(max(gain_var, 0.0))),
                            sun_error_rel=self.sun_now_std(), sun_error_correlation_s=self.sun_error_correlation_s(),
                            car_cov=self.P[CAR, CAR].copy(), parameters=params,
                            rows=dict(self.rows), forecast=self.forecast)

    def _wind_ahead(self) -> tuple[float | None, float]:
        """(1-sigma of the wind error ahead, m/s; the drag factor it makes) on the next
        :data:`WIND_AHEAD_M` of road from the car, half a risk horizon ahead: the drag
        area times the factor makes, at the car's mean speed, the drag of the forecast's
        wind plus the learned error. (None, 1) before the car has sent an air speed."""
        if not self.wind.rows or self._last is None:
            return None, 1.0
        t, here = self._last
        ahead = np.arange(here, min(here + WIND_AHEAD_M, self.route.length_m - 1.0), 10e3)
        if len(ahead) == 0:
            return None, 1.0
        heading = self.route.heading_between(ahead, np.minimum(ahead + 10e3, self.route.length_m))
        lat, lon = self.route.position_at(ahead + 5e3)
        w = self.weather.wind(lat, lon, pd.DatetimeIndex(pd.to_datetime(np.full(len(ahead), t), unit="s", utc=True)))
        forecast = np.zeros(len(ahead)) if w is None else tailwind(*wind_components(*w), heading)
        error, sigma = self.wind.ahead(heading, 0.5 * self.settings.risk_horizon_h * 3600.0)
        alpha, v = self.vehicle.body.wind_altitude_coefficient, max(self.wind.speed_ms, 5.0)
        air0, air1 = np.maximum(v - alpha * forecast, 1.0), np.maximum(v - alpha * (forecast + error), 1.0)
        return sigma, float(np.sum(air1**2) / np.sum(air0**2))

    @staticmethod
    def _scalar_estimate(est: _Scalar, nominal: float, unit: str, invert: bool = False) -> ParameterEstimate:
        std = math.sqrt(max(est.var, 0.0))
        prior_std = math.sqrt(est.prior_var)
        if invert:  # beta = nominal / value
            value = nominal / max(est.mean, 0.2)
            return ParameterEstimate(value, value * std / max(est.mean, 0.2), nominal, nominal * prior_std, unit,
                                     bool(est.n and std < 0.5 * prior_std))
        return ParameterEstimate(nominal * est.mean, nominal * std, nominal, nominal * prior_std, unit,
                                 bool(est.n and std < 0.5 * prior_std))


def _held(corr: CorrectionConfig, base: CorrectionConfig) -> tuple[CorrectionConfig, tuple[str, ...]]:
    """``corr`` with each correction within :data:`PLAUSIBLE_CHANGE` of ``base``, and the
    names of those held at the bound."""
    update, held = {}, []
    for name, change in PLAUSIBLE_CHANGE.items():
        value, ref = getattr(corr, name), getattr(base, name)
        lo, hi = (ref - change, ref + change) if name.endswith("_w") else (ref * (1.0 - change), ref * (1.0 + change))
        if not lo <= value <= hi:
            update[name] = min(max(value, lo), hi)
            held.append(name)
    return (corr.model_copy(update=update) if update else corr), tuple(held)
