"""Calibrating a car offline from its recorded telemetry (``strategist calibrate``).

After a test drive or a race a team wants the vehicle TOML its next plans use to be the
car that drove: what its BMS, MPPTs and motor controller measured, not what the design
said. :class:`Calibrator` takes the records of one or more recorded sessions (the flight
recorder's ``/telemetry``, anything with the fields of
:class:`~strategist.estimator.state.Measurement`), places them on their route, and fits the
car with the closed loop's own learner (:class:`~strategist.estimator.learning.ModelLearner`)
with its drift off: over a whole log that is a Bayesian regression of the measured
electrical power on the physics of :func:`strategist.model.vehicle.drive_power`, every
driven minute a row, the input TOML the prior. What it gives (:class:`Calibration`):

- the fitted car as a :class:`~strategist.config.VehicleConfig` and as TOML text
  (:func:`vehicle_toml`): the scalars replaced where the car has no table for them, a
  ``[correction]`` table for what tables carry, each value's 1-sigma in a comment;
- the residuals: measured against predicted electrical power by speed band, before (the
  TOML) and after (the fitted car), and the power on the flat at :data:`FLAT_SPEEDS_KMH`;
- a plot (:func:`plot_fit`).

Which values are written, and why:

- The car's four resistances (drag area, C_r, its speed term, the standing load) are
  written at their joint posterior, identified or not. What driving at 50-100 km/h fixes
  is their combination, the power curve; each on its own is often not identified (its
  sigma more than half the prior's, the learner's test) yet moved along that combination.
  Holding the unidentified ones at their prior (the posterior conditioned on them) put a
  test car's power at 60 km/h 2.7 % off where the joint posterior was 0.4 % off; their
  comments say they are not identified on their own.
- The array's efficiency, the pack's usable energy and its resistance are separate
  estimates: written where identified, else the prior is kept (the comment says so). The
  array is told apart from the forecast's sun bias only by their priors, so without a
  known sky it stays at its prior.

Bad input is an :class:`~strategist.errors.InputError` naming what is missing: no power
readings (and which fields are looked for), too little driving (and how much is needed),
a log of another car (the logged car against the prior beyond plausibility, or readings
the fitted car cannot explain).
"""

from __future__ import annotations

import json
import math
import os
from dataclasses import dataclass, field, fields
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from strategist.config import VEHICLE_TABLES, CorrectionConfig, PlannerSettings, VehicleConfig, validate_model
from strategist.errors import InputError
from strategist.estimator.learning import AUX_UNIT_W, C1_UNIT, LearnedModel, ModelLearner, ParameterEstimate
from strategist.estimator.tracker import RouteTracker
from strategist.model.vehicle import auxiliary_power_w, drive_power
from strategist.model.weather import ClearSkyWeather, Weather, tailwind, wind_components

__all__ = [
    "FLAT_SPEEDS_KMH",
    "MIN_DRIVE_MINUTES",
    "POWER_FIELDS",
    "BandResidual",
    "Calibration",
    "Calibrator",
    "FittedValue",
    "FlatPower",
    "check_same_car",
    "fitted_values",
    "fitted_vehicle",
    "flat_power_w",
    "plot_fit",
    "summary",
    "vehicle_toml",
]

FLAT_SPEEDS_KMH = (60.0, 75.0, 90.0)
"""Speeds at which the fitted car's power on the flat is reported, km/h."""
SPEED_BAND_KMH = 10.0
"""Width of the residual table's speed bands, km/h."""
MIN_DRIVE_MINUTES = 30
"""One-minute drive-power rows (driving faster than 15 km/h with power readings, no
regen, no start or stop) a calibration needs: fewer fix the power at one or two speeds."""
MIN_DRIVE_KMH = 15.0
"""Slower than this at either end of an interval: a start or a stop (the learner's rule)."""
MAX_INTERVAL_S = 120.0
"""Records further apart than this are not one interval (a gap; the learner's rule)."""
PARKED_KMH = 1.0
"""A record slower than this is parked, not driving."""
MAX_OUTLIER_SHARE = 0.25
"""More of the learner's rows than this left out as outliers: not the car of the prior."""
MAX_PRIOR_SIGMAS = 4.0
"""A car parameter fitted further than this many prior sigmas from the prior: not this car."""
PLAUSIBLE_REL = {"mass_kg": 0.25, "drag_area_m2": 0.5, "array_area_m2": 0.25, "battery_energy_j": 0.5,
                 "open_circuit_voltage_v": 0.3}
"""How far (relative) the car a log was recorded with may differ from the prior TOML and
still be the same car (a calibration moves drag and rolling by tens of per cent at most)."""
POWER_FIELDS = ("battery_power_w (or battery_current_a with battery_voltage_v), with array_power_w beside it; "
                "or motor_power_w")
"""The readings the fit uses, as the error messages name them."""
PLOT_POINTS = 4000
"""At most this many measured intervals in the plot (evenly thinned)."""


# ------------------------------------------------------------------------------ results
@dataclass(frozen=True)
class FittedValue(ParameterEstimate):
    """One value of the fitted vehicle TOML, in the unit of its key: the learner's kind of
    estimate (one type for both), placed in the TOML. Here ``std`` is the fit's 1-sigma
    (for a value the data did not identify: the prior's), ``prior`` the prior TOML's
    value (its own ``[correction]`` folded in), ``identified`` the learner's test (sigma
    below half the prior's) on this value alone."""

    section: str
    """TOML table: ``body``, ``array``, ``battery``, ``motor`` or ``correction``."""
    key: str
    kept_prior: bool
    """Not identified: the prior's value is written."""
    label: str
    """What it is, for people."""
    note: str = ""

    def comment(self) -> str:
        """The TOML comment: the value's 1-sigma and whether the data identified it."""
        unit = f" {self.unit}" if self.unit else ""
        if self.kept_prior:
            text = f"not identified by the data: the prior kept (1-sigma {_num(self.std)}{unit})"
        else:
            text = (f"fitted, 1-sigma {_num(self.std)}{unit} (prior {_num(self.prior)} +- {_num(self.prior_std)})"
                    + ("" if self.identified else "; not identified on its own: fitted jointly with the other "
                       "resistances (the data fix their sum)"))
        return text + (f"; {self.note}" if self.note else "")

    def to_json(self) -> dict[str, Any]:
        return {"toml": f"{self.section}.{self.key}", **super().to_json(), "kept_prior": self.kept_prior,
                "label": self.label, "note": self.note}


@dataclass(frozen=True)
class BandResidual:
    """Measured against predicted electrical power over the driven intervals of a speed band."""

    low_kmh: float
    high_kmh: float
    intervals: int
    duration_s: float
    measured_w: float
    """Mean measured power (time-weighted), W."""
    toml_w: float
    """Mean power the prior TOML predicts for the same intervals, W."""
    fitted_w: float
    toml_rms_w: float
    """Root mean square of the intervals' residuals, W."""
    fitted_rms_w: float

    @property
    def toml_error_pct(self) -> float:
        """Mean residual of the TOML, measured minus predicted, % of the measured."""
        return 100.0 * (self.measured_w - self.toml_w) / self.measured_w

    @property
    def fitted_error_pct(self) -> float:
        return 100.0 * (self.measured_w - self.fitted_w) / self.measured_w

    def to_json(self) -> dict[str, Any]:
        return {"band_kmh": [self.low_kmh, self.high_kmh], "intervals": self.intervals, "duration_s": self.duration_s,
                "measured_w": self.measured_w, "toml_w": self.toml_w, "fitted_w": self.fitted_w,
                "toml_error_pct": self.toml_error_pct, "fitted_error_pct": self.fitted_error_pct,
                "toml_rms_w": self.toml_rms_w, "fitted_rms_w": self.fitted_rms_w}


@dataclass(frozen=True)
class FlatPower:
    """Electrical power on the flat in still air at a constant speed."""

    speed_kmh: float
    toml_w: float
    fitted_w: float
    fitted_std_w: float
    """1-sigma from the car's posterior covariance, W."""

    def to_json(self) -> dict[str, Any]:
        return {"speed_kmh": self.speed_kmh, "toml_w": self.toml_w, "fitted_w": self.fitted_w,
                "fitted_std_w": self.fitted_std_w}


@dataclass
class Calibration:
    """What a calibration found (see the module)."""

    prior: VehicleConfig
    fitted: VehicleConfig
    values: list[FittedValue]
    learned: LearnedModel
    residuals: list[BandResidual]
    flat: list[FlatPower]
    records: int
    """Telemetry records placed on a route."""
    driving_s: float
    """Time driven faster than 15 km/h with the car's draw measured (the residual table's
    intervals), s."""
    speed_range_kmh: tuple[float, float]
    """The 5th and 95th percentiles of the speeds driven."""
    sources: list[str]
    notes: list[str] = field(default_factory=list)
    plot_points: tuple[np.ndarray, np.ndarray] = (np.zeros(0), np.zeros(0))
    """(speed km/h, measured power W) of driven intervals corrected to the flat in still
    air with the fitted car's grade, acceleration and wind terms: the plot's points."""

    @property
    def sun_bias(self) -> float:
        """The sun over the logs' forecast's (not part of the car)."""
        return self.learned.sun_bias

    def to_json(self) -> dict[str, Any]:
        return {"vehicle": self.prior.name, "sources": self.sources, "records": self.records,
                "driving_h": self.driving_s / 3600.0, "speed_range_kmh": list(self.speed_range_kmh),
                "rows": dict(self.learned.rows), "values": [v.to_json() for v in self.values],
                "parameters": {k: v.to_json() for k, v in self.learned.parameters.items()},
                "flat_power": [f.to_json() for f in self.flat], "residuals": [r.to_json() for r in self.residuals],
                "sun_bias": self.sun_bias, "correction": self.fitted.correction.model_dump(), "notes": self.notes}


# ------------------------------------------------------------------------------ records
@dataclass
class _Stretch:
    """One session's records placed on its route: the columns the residuals need (epoch
    seconds, distance along the route, wheel speed, the pack's terminal, the array's and
    the motor's power, air speed; NaN where not measured) and which of ``weathers`` was
    in force."""

    route: Any
    weathers: list[Weather]
    cols: dict[str, list] = field(default_factory=lambda: {k: [] for k in _COLUMNS})

    def array(self, name: str) -> np.ndarray:
        return np.array([np.nan if x is None else x for x in self.cols[name]], dtype=float)


_COLUMNS: tuple[str, ...] = ("t_s", "distance_m", "speed_ms", "terminal_w", "array_w", "motor_w", "air_ms", "weather")


def _terminal_w(rec) -> float | None:
    """The pack's terminal power, W: measured, or current times voltage."""
    if rec.battery_power_w is not None:
        return rec.battery_power_w
    current, voltage = getattr(rec, "battery_current_a", None), getattr(rec, "battery_voltage_v", None)
    return None if current is None or voltage is None else current * voltage


class Calibrator:
    """Fit a car from recorded sessions: :meth:`start` each session (its route), :meth:`add`
    its records in the order they were recorded, :meth:`new_forecast` where the log has one,
    then :meth:`fit`.

    Parameters
    ----------
    vehicle : VehicleConfig
        The prior: the car as its TOML says.
    settings : PlannerSettings, optional
        The learner's priors (``learn_*``); learning of the car and the sun is on whatever
        they say.
    """

    def __init__(self, vehicle: VehicleConfig, settings: PlannerSettings | None = None):
        self.vehicle = vehicle
        self.settings = (settings or PlannerSettings()).model_copy(update={"learn_car": True, "learn_sun": True})
        self.learner: ModelLearner | None = None
        self.stretches: list[_Stretch] = []
        self.sources: list[str] = []
        self.notes: list[str] = []
        self.records = 0
        self.with_power = 0
        self.rejected = 0
        self._tracker: RouteTracker | None = None
        self._weather: Weather = ClearSkyWeather()
        self._last_t = -math.inf

    def start(self, route, *, logged_vehicle: VehicleConfig | None = None, source: str = "log") -> None:
        """A new session (a log, or a restart within one) on ``route``; ``logged_vehicle``:
        the car it was recorded with (checked against the prior: the same car?)."""
        if logged_vehicle is not None:
            check_same_car(logged_vehicle, self.vehicle, source)
        if source not in self.sources:
            self.sources.append(source)
        if self.learner is None:
            self.learner = ModelLearner(route, self.vehicle, self._weather, self.settings, drift=False)
        elif not _same_route(route, self.learner.route):
            # The learner reads grades and headings off its route when it processes its
            # bins: the bins so far on the old route first, then the new one.
            self.learner.update(final=True)
            self.learner.route = route
        self._tracker = RouteTracker(route, noise_m=15.0, max_offset_m=300.0)
        self.stretches.append(_Stretch(route, [self._weather]))

    def new_forecast(self, weather: Weather) -> None:
        """The forecast the car ran under from now on (its wind, and the array's reference)."""
        self._weather = weather
        if self.learner is not None:
            self.learner.new_forecast(weather)
        if self.stretches:
            self.stretches[-1].weathers.append(weather)

    def add(self, rec) -> None:
        """One telemetry record (later than the last, else it is a retry or late: skipped)."""
        if self._tracker is None or self.learner is None:  # (start sets both)
            raise InputError("a telemetry record before any session: the route it was driven on is unknown",
                             source=", ".join(self.sources) or None)
        t = pd.Timestamp(rec.time).timestamp()
        if t <= self._last_t:
            return
        if rec.distance_km is not None:
            distance = rec.distance_km * 1000.0
        else:
            fix = self._tracker.update(t, rec.lat, rec.lon, rec.speed_kmh / 3.6)
            if not fix.accepted:
                self.rejected += 1
                return
            distance = fix.distance_m
        self._last_t = t
        self.records += 1
        terminal = _terminal_w(rec)
        if terminal is not None or rec.motor_power_w is not None:
            self.with_power += 1
        st = self.stretches[-1]
        for name, value in zip(_COLUMNS, (t, distance, rec.speed_kmh / 3.6, terminal, rec.array_power_w,
                                          rec.motor_power_w, None if rec.air_speed_kmh is None
                                          else rec.air_speed_kmh / 3.6, len(st.weathers) - 1)):
            st.cols[name].append(value)
        self.learner.add(t, distance, rec, moving=rec.speed_kmh >= PARKED_KMH)

    # ------------------------------------------------------------------ the fit
    def fit(self) -> Calibration:
        """The fitted car, its residuals and its uncertainties (InputError: data unfit to calibrate)."""
        where = ", ".join(self.sources) or None
        if self.records == 0:
            raise InputError("no telemetry records placed on the route" + (
                f" ({self.rejected} positions off the route)" if self.rejected else ""), source=where)
        if self.with_power == 0:
            raise InputError(f"none of the {self.records} telemetry records has a power reading: calibrate fits "
                             f"the car to {POWER_FIELDS}", source=where)
        assert self.learner is not None  # (records were added: a session started)
        self.learner.update(final=True)
        est = self.learner.estimate()
        x, cov = _car_states(est.correction, self.vehicle.correction), est.car_cov
        _check_fit(est, x, self.learner, where)
        minutes = est.rows["drive_power"]
        if minutes < MIN_DRIVE_MINUTES:
            raise InputError(f"too little driving to fit the car: {minutes} min of driving faster than "
                             f"{MIN_DRIVE_KMH:g} km/h with power readings (starts, stops and regen left out); "
                             f"calibrate needs at least {MIN_DRIVE_MINUTES} min, at the speeds the car races at",
                             source=where)
        values = fitted_values(self.vehicle, est, x, cov, self.settings)
        fitted = fitted_vehicle(self.vehicle, values)
        iv = _Intervals.of(self.stretches, self.settings.max_grade, self.vehicle.body.wind_altitude_coefficient)
        residuals, points = _residuals(iv, self.vehicle, fitted)
        lo, hi = np.percentile(iv.u * 3.6, [5, 95]) if len(iv.u) else (math.nan, math.nan)
        notes = list(self.notes)
        if self.rejected:
            notes.append(f"{self.rejected} positions were off the route or implausible and left out")
        if hi - lo < 20.0:
            notes.append(f"the car drove between {lo:.0f} and {hi:.0f} km/h only: drag and rolling are told apart "
                         "by their priors, the power is right near those speeds")
        return Calibration(self.vehicle, fitted, values, est, residuals,
                           _flat(self.vehicle, fitted, x, cov), self.records, float(iv.dt.sum()),
                           (float(lo), float(hi)), list(self.sources), notes, points)


def _same_route(a, b) -> bool:
    return a is b or (len(a.distance_m) == len(b.distance_m) and np.array_equal(a.distance_m, b.distance_m)
                      and np.array_equal(a.lat, b.lat) and np.array_equal(a.lon, b.lon))


def _drag_area(v: VehicleConfig) -> float:
    return v.body.drag_coefficient * v.body.frontal_area_m2


def check_same_car(logged: VehicleConfig, prior: VehicleConfig, source: str) -> None:
    """InputError if the car a log was recorded with differs from the prior TOML beyond
    :data:`PLAUSIBLE_REL`: the log is of another car."""
    def facts(v: VehicleConfig) -> dict[str, float]:
        return {"mass_kg": v.body.mass_kg, "drag_area_m2": _drag_area(v), "array_area_m2": v.array.area_m2,
                "battery_energy_j": v.battery.energy_j, "open_circuit_voltage_v": v.battery.open_circuit_voltage_v}

    a, b = facts(logged), facts(prior)
    off = [f"{k} {b[k]:.4g} against the log's {a[k]:.4g} ({100 * (b[k] / a[k] - 1):+.0f} %)"
           for k, tol in PLAUSIBLE_REL.items() if abs(b[k] / a[k] - 1.0) > tol]
    if off:
        raise InputError(f"the log was recorded with the car {logged.name!r}; the vehicle to calibrate "
                         f"({prior.name!r}) differs beyond plausibility: " + "; ".join(off)
                         + ". Give the vehicle TOML of the car that drove (or none: the log's own)", source=source)


def _car_states(corr: CorrectionConfig, base: CorrectionConfig) -> np.ndarray:
    """The learner's four car states (drag, rolling, rolling_c1, auxiliary; its units) of
    a correction on ``base``."""
    return np.array([corr.drag_scale / base.drag_scale - 1.0, corr.rolling_scale / base.rolling_scale - 1.0,
                     (corr.rolling_per_kmh_delta - base.rolling_per_kmh_delta) / C1_UNIT,
                     (corr.auxiliary_power_delta_w - base.auxiliary_power_delta_w) / AUX_UNIT_W])


def _car_correction(x: np.ndarray, base: CorrectionConfig) -> CorrectionConfig:
    """The inverse of :func:`_car_states`: a correction with the car states ``x`` on ``base``."""
    return base.model_copy(update={"drag_scale": base.drag_scale * (1.0 + x[0]),
                                   "rolling_scale": base.rolling_scale * (1.0 + x[1]),
                                   "rolling_per_kmh_delta": base.rolling_per_kmh_delta + x[2] * C1_UNIT,
                                   "auxiliary_power_delta_w": base.auxiliary_power_delta_w + x[3] * AUX_UNIT_W})


def _prior_std(settings: PlannerSettings) -> np.ndarray:
    """The prior 1-sigma of the learner's four car states (its units)."""
    return np.array([settings.learn_drag_std, settings.learn_rolling_std, settings.learn_rolling_c1_std / C1_UNIT,
                     settings.learn_auxiliary_std_w / AUX_UNIT_W])


def _check_fit(est: LearnedModel, x: np.ndarray, learner: ModelLearner, where: str | None) -> None:
    """InputError where the readings do not look like the prior's car at all: many rows
    the fit could not explain, or a car parameter many prior sigmas away."""
    rows = est.rows
    used = rows["drive_power"] + rows["array"] + rows["soc"]
    if rows["outliers"] > MAX_OUTLIER_SHARE * (used + rows["outliers"]):
        raise InputError(f"{rows['outliers']} of {used + rows['outliers']} power readings are more than 6 sigma "
                         f"off the model of {learner.vehicle.name!r}: the log is of another car, or its power "
                         "readings are in other units (W expected)", source=where)
    prior_std = _prior_std(learner.settings)
    names = ("drag area", "rolling resistance", "rolling resistance's speed term", "standing load")
    z = x / np.where(prior_std > 0, prior_std, 1.0)
    far = [f"{n} {zi:+.1f} sigma" for n, zi in zip(names, z) if abs(zi) > MAX_PRIOR_SIGMAS]
    if far:
        raise InputError(f"the readings put the car far from {learner.vehicle.name!r} (" + ", ".join(far)
                         + f" of the prior, more than {MAX_PRIOR_SIGMAS:g}): not this car, or readings in other "
                           "units", source=where)


# ------------------------------------------------------------------------------ values
_SCALE_OF = {"drag_coefficient": "drag_scale", "rolling_resistance": "rolling_scale",
             "resistance_discharge_ohm": "resistance_scale"}
"""A scalar's factor in ``[correction]``, where a table replaces the scalar."""


def _value(section: str, key: str, prior_value: float, ratio: float, rel_std: float, rel_prior_std: float, *,
           on_table: bool, prior_scale: float, label: str, identified: bool, kept: bool = False, unit: str = "",
           note: str = "") -> FittedValue:
    """A quantity fitted to ``ratio`` times its prior (effective) value ``prior_value``
    (its sigmas relative to that): in its scalar, or where a table replaces the scalar,
    as the correction's scale on it (the prior's being ``prior_scale``)."""
    if on_table:
        return FittedValue(prior_scale * ratio, prior_scale * rel_std, prior_scale, prior_scale * rel_prior_std, "",
                           identified, section="correction", key=_SCALE_OF[key], kept_prior=kept,
                           label=f"{label} (a scale on its table)", note=note)
    return FittedValue(prior_value * ratio, prior_value * rel_std, prior_value, prior_value * rel_prior_std, unit,
                       identified, section=section, key=key, kept_prior=kept, label=label, note=note)


def fitted_values(prior: VehicleConfig, est: LearnedModel, x: np.ndarray, cov: np.ndarray,
                  settings: PlannerSettings) -> list[FittedValue]:
    """The values of the fitted TOML: the car's four resistances at their joint posterior
    (``x``, ``cov``: the learner's car states), the array and the pack where identified
    (else their prior); each in its scalar, or as a ``[correction]`` scale where a table
    replaces the scalar. Values are effective: the prior's own ``[correction]`` folded in."""
    base, body, p = prior.correction, prior.body, est.parameters
    sd, ps = np.sqrt(np.maximum(np.diag(cov), 0.0)), _prior_std(settings)
    rolling_table = body.rolling_table is not None or body.tyre_table is not None
    out = [
        _value("body", "drag_coefficient", body.drag_coefficient * base.drag_scale, 1.0 + x[0], sd[0], ps[0],
               on_table=body.yaw_table is not None, prior_scale=base.drag_scale,
               label="drag coefficient (the frontal area as in the TOML)", identified=p["drag_area_m2"].identified),
        _value("body", "rolling_resistance", body.rolling_resistance * base.rolling_scale, 1.0 + x[1], sd[1], ps[1],
               on_table=rolling_table, prior_scale=base.rolling_scale, label="rolling resistance C_r",
               identified=p["rolling_resistance"].identified),
    ]
    # C_r's speed term (c1 times the rolling scale, plus the correction's): the scalar
    # cannot be negative (a negative fit goes to the correction), and beside a table only
    # the correction has one.
    c1_prior = (0.0 if rolling_table else body.rolling_resistance_per_kmh * base.rolling_scale) \
        + base.rolling_per_kmh_delta
    c1 = c1_prior + (0.0 if rolling_table else body.rolling_resistance_per_kmh * base.rolling_scale * x[1]) \
        + x[2] * C1_UNIT
    in_scalar = not rolling_table and c1 >= 0.0
    out.append(FittedValue(c1, sd[2] * C1_UNIT, c1_prior, ps[2] * C1_UNIT, "1/(km/h)",
                           p["rolling_resistance_per_kmh"].identified, section="body" if in_scalar else "correction",
                           key="rolling_resistance_per_kmh" if in_scalar else "rolling_per_kmh_delta",
                           kept_prior=False, label="C_r's speed term, per km/h"))
    aux_prior = prior.motor.auxiliary_power_w + base.auxiliary_power_delta_w
    aux = aux_prior + x[3] * AUX_UNIT_W
    out.append(FittedValue(aux, sd[3] * AUX_UNIT_W, aux_prior, ps[3] * AUX_UNIT_W, "W",
                           p["auxiliary_power_w"].identified, section="motor" if aux >= 0 else "correction",
                           key="auxiliary_power_w" if aux >= 0 else "auxiliary_power_delta_w", kept_prior=False,
                           label="standing electrical load"))
    return out + _pack_and_array(prior, est)


def _pack_and_array(prior: VehicleConfig, est: LearnedModel) -> list[FittedValue]:
    """The array's efficiency and the pack's energy and resistances: fitted where the
    learner identified them, else the prior kept."""
    base, arr, bat = prior.correction, prior.array, prior.battery
    r_table = bat.table is not None and any(c.startswith("resistance") for c in bat.table.columns)

    def one(section: str, key: str, scalar: float, prior_scale: float, name: str, label: str, *,
            on_table: bool = False, unit: str = "", note: str = "") -> FittedValue:
        e = est.parameters[name]
        rel_prior = e.prior_std / e.prior
        kept = not e.identified
        return _value(section, key, scalar * prior_scale, 1.0 if kept else e.value / e.prior,
                      rel_prior if kept else e.std / e.prior, rel_prior, on_table=on_table, prior_scale=prior_scale,
                      label=label, identified=e.identified, kept=kept, unit=unit, note=note)

    # The array's table is a factor on the beam, not on the efficiency: always the scalar.
    out = [one("array", "efficiency", arr.efficiency, base.array_scale, "array_efficiency", "array efficiency",
               note="" if est.parameters["array_efficiency"].identified else
               "without a known sky the array and the forecast's sun bias are told apart only by their priors"),
           one("battery", "energy_j", bat.energy_j, base.energy_scale, "battery_energy_j", "pack energy", unit="J"),
           one("battery", "resistance_discharge_ohm", bat.resistance_discharge_ohm, base.resistance_scale,
               "battery_resistance_ohm", "pack discharge resistance", on_table=r_table, unit="ohm")]
    if not r_table:  # on a table the one scale covers both resistances
        out.append(one("battery", "resistance_charge_ohm", bat.resistance_charge_ohm, base.resistance_scale,
                       "battery_resistance_ohm", "pack charge resistance", unit="ohm",
                       note="scaled as the discharge resistance (the fit sees the pack discharge)"))
    return out


def fitted_vehicle(prior: VehicleConfig, values: list[FittedValue]) -> VehicleConfig:
    """The prior with the fitted values: its scalars replaced, ``[correction]`` holding
    only what tables carry (the prior's own correction folded into the values)."""
    data = prior.model_dump()
    data["correction"] = CorrectionConfig().model_dump()
    for v in values:
        data[v.section][v.key] = v.value
        # A negative speed term or standing load went to the correction: the scalar is 0.
        if (v.section, v.key) == ("correction", "rolling_per_kmh_delta"):
            data["body"]["rolling_resistance_per_kmh"] = 0.0
        elif (v.section, v.key) == ("correction", "auxiliary_power_delta_w"):
            data["motor"]["auxiliary_power_w"] = 0.0
    return validate_model(VehicleConfig, data, "the fitted vehicle")


def flat_power_w(vehicle: VehicleConfig, speeds_kmh, correction: CorrectionConfig | None = None) -> np.ndarray:
    """Electrical power at constant ``speeds_kmh`` on the flat in still air, W."""
    return drive_power(np.asarray(speeds_kmh, dtype=float) / 3.6, 0.0, 0.0, vehicle, correction=correction)[0]


def _flat(prior: VehicleConfig, fitted: VehicleConfig, x: np.ndarray, cov: np.ndarray) -> list[FlatPower]:
    """The power on the flat at :data:`FLAT_SPEEDS_KMH`; its 1-sigma from the car's
    covariance (the power is linear in the learner's car states)."""
    v = np.array(FLAT_SPEEDS_KMH)
    at = flat_power_w(prior, v, _car_correction(x, prior.correction))
    jac = np.column_stack([flat_power_w(prior, v, _car_correction(x + np.eye(4)[j], prior.correction)) - at
                           for j in range(4)])
    std = np.sqrt(np.maximum(np.einsum("ij,jk,ik->i", jac, cov, jac), 0.0))
    toml, fit = flat_power_w(prior, v), flat_power_w(fitted, v)
    return [FlatPower(float(a), float(b), float(c), float(d)) for a, b, c, d in zip(v, toml, fit, std)]


# ------------------------------------------------------------------------------ residuals
@dataclass(frozen=True)
class _Intervals:
    """The driven intervals between consecutive records where the car's draw is measured:
    mean speed ``u`` (m/s), acceleration (m/s2), grade, tailwind at 10 m (m/s), duration
    (s), the measured power (W), and whether that is the motor's own (no standing load)."""

    u: np.ndarray
    accel: np.ndarray
    slope: np.ndarray
    wind: np.ndarray
    dt: np.ndarray
    measured_w: np.ndarray
    motor_only: np.ndarray

    @classmethod
    def of(cls, stretches: list[_Stretch], max_grade: float, alpha: float) -> _Intervals:
        """Of every stretch; ``alpha``: the car's wind altitude coefficient (alpha_w)."""
        parts = [cls._one(st, max_grade, alpha) for st in stretches if len(st.cols["t_s"]) > 1]
        names = [f.name for f in fields(cls)]
        if not parts:
            return cls(*(np.zeros(0, dtype=bool if n == "motor_only" else float) for n in names))
        return cls(*(np.concatenate([getattr(p, n) for p in parts]) for n in names))

    @classmethod
    def _one(cls, st: _Stretch, max_grade: float, alpha: float) -> _Intervals:
        t, s, v = st.array("t_s"), st.array("distance_m"), st.array("speed_ms")
        term, arr, mot, air = st.array("terminal_w"), st.array("array_w"), st.array("motor_w"), st.array("air_ms")
        a, b = slice(None, -1), slice(1, None)
        dt, u = t[b] - t[a], 0.5 * (v[a] + v[b])
        # The learner's drive intervals: no gap, no start or stop, no GPS jump.
        drive = (dt > 0) & (dt <= MAX_INTERVAL_S) & (np.minimum(v[a], v[b]) * 3.6 >= MIN_DRIVE_KMH) & (s[b] > s[a])
        drive &= np.abs((s[b] - s[a]) / np.where(dt > 0, dt, 1.0) - u) <= 0.3 * np.maximum(u, 1.0)
        draw = 0.5 * (term[a] + term[b] + arr[a] + arr[b])  # what the car draws: the pack's power plus the array's
        motor = 0.5 * (mot[a] + mot[b])
        measured = np.where(np.isnan(draw), motor, draw)
        k = np.flatnonzero(drive & ~np.isnan(measured))
        s0, s1 = s[a][k], s[b][k]
        accel = (v[b][k] ** 2 - v[a][k] ** 2) / (2.0 * u[k] * dt[k])
        slope = np.clip((st.route.altitude_at(s1) - st.route.altitude_at(s0)) / np.maximum(s1 - s0, 1.0),
                        -max_grade, max_grade)
        # The car's own air speed where measured: the 10 m tailwind that gives it
        # (air = u - alpha_w w); else the forecast's wind.
        air_k = 0.5 * (air[a][k] + air[b][k])
        wind = np.where(np.isnan(air_k), _forecast_tailwind(st, k, s0, s1, 0.5 * (t[a][k] + t[b][k])),
                        (u[k] - air_k) / max(alpha, 1e-6))
        return cls(u[k], accel, slope, wind, dt[k], measured[k], np.isnan(draw[k]))


def _forecast_tailwind(st: _Stretch, k: np.ndarray, s0: np.ndarray, s1: np.ndarray, t_mid: np.ndarray) -> np.ndarray:
    """The tailwind at 10 m the forecast in force gave over the intervals ``k``, m/s."""
    wind = np.zeros(len(k))
    weather_of = np.asarray(st.cols["weather"], dtype=int)[:-1][k]
    lat, lon = st.route.position_at(0.5 * (s0 + s1))
    heading = st.route.heading_between(s0, s1)
    times = pd.DatetimeIndex(pd.to_datetime(t_mid, unit="s", utc=True))
    for j in np.unique(weather_of):
        m = weather_of == j
        w = st.weathers[j].wind(lat[m], lon[m], times[m])
        if w is not None:
            wind[m] = tailwind(*wind_components(*w), heading[m])
    return wind


def _predicted_w(iv: _Intervals, vehicle: VehicleConfig) -> tuple[np.ndarray, np.ndarray]:
    """(predicted power, traction) of the intervals for a car, W and m/s2: its draw, or
    the motor's own power where that is what was measured."""
    power, traction = drive_power(iv.u, iv.accel, iv.slope, vehicle, wind_along_ms=iv.wind)
    return power - np.where(iv.motor_only, auxiliary_power_w(vehicle), 0.0), traction


def _residuals(iv: _Intervals, prior: VehicleConfig, fitted: VehicleConfig) -> tuple[list[BandResidual], tuple]:
    """The residual table by speed band, over the intervals where both cars pull (no regen),
    and the plot's points (measured power corrected to the flat with the fitted car)."""
    before, pull_b = _predicted_w(iv, prior)
    after, pull_a = _predicted_w(iv, fitted)
    use = (pull_b > 0) & (pull_a > 0)
    kmh = iv.u * 3.6
    bands = np.floor(kmh / SPEED_BAND_KMH) * SPEED_BAND_KMH
    out = []
    for lo in np.unique(bands[use]):
        m = use & (bands == lo)
        w, y = iv.dt[m], iv.measured_w[m]
        rms_b, rms_a = (float(np.sqrt(np.average((y - p[m]) ** 2, weights=w))) for p in (before, after))
        out.append(BandResidual(float(lo), float(lo + SPEED_BAND_KMH), int(m.sum()), float(w.sum()),
                                float(np.average(y, weights=w)), float(np.average(before[m], weights=w)),
                                float(np.average(after[m], weights=w)), rms_b, rms_a))
    k = np.flatnonzero(use)[:: max(1, int(use.sum()) // PLOT_POINTS)]
    flat = flat_power_w(fitted, kmh[k]) - np.where(iv.motor_only[k], auxiliary_power_w(fitted), 0.0)
    points = (kmh[k], iv.measured_w[k] - (after[k] - flat) + np.where(iv.motor_only[k], auxiliary_power_w(fitted), 0.0))
    return out, points


# ------------------------------------------------------------------------------ output
def _num(x: float) -> str:
    """A value as people read it: 4 significant digits."""
    return f"{x:.4g}"


def _toml_scalar(value: Any) -> str:
    """A TOML scalar: fitted floats at 6 significant digits (far finer than their sigma)."""
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, int):
        return str(value)
    if isinstance(value, float):
        if not math.isfinite(value):
            raise ValueError(f"cannot write {value} to TOML")
        return repr(float(f"{value:.6g}"))
    if isinstance(value, str):
        return json.dumps(value, ensure_ascii=False)  # a TOML basic string
    raise TypeError(f"cannot write {type(value).__name__} to a vehicle TOML")


def _table_csv(table: dict[str, Any]) -> str:
    """A table the log carried as data (canonical units) as the CSV the vehicle loader reads."""
    cols = table["columns"]
    names = list(cols)
    rows = zip(*(cols[n] for n in names))
    return "\n".join([f"# the table the car was planned with (read from {table['source']}), in canonical units",
                      ",".join(names), *(",".join(repr(float(x)) for x in row) for row in rows)]) + "\n"


def _tables(data: dict[str, Any], raw_dir: Path | None, out_path: Path) -> dict[Path, str]:
    """Point the TOML's tables at files seen from ``out_path``'s directory: a file name of
    the input TOML (relative to ``raw_dir``) rewritten relative to the new file; a table the
    log carried as data written beside it. Returns the files to write."""
    out_dir, files = out_path.resolve().parent, {}
    for (section, key), kind in VEHICLE_TABLES.items():
        value = (data.get(section) or {}).get(key)
        if isinstance(value, str):
            path = Path(value) if Path(value).is_absolute() else (raw_dir or Path.cwd()) / value
            try:
                data[section][key] = Path(os.path.relpath(path.resolve(), out_dir)).as_posix()
            except ValueError:  # another drive (Windows): no relative path
                data[section][key] = path.resolve().as_posix()
        elif isinstance(value, dict):
            csv = out_path.with_name(f"{out_path.stem}-{kind}.csv")
            files[csv] = _table_csv(value)
            data[section][key] = csv.name
    return files


def _header(cal: Calibration) -> list[str]:
    flat = ", ".join(f"{f.speed_kmh:.0f} km/h {f.fitted_w:.0f} +- {f.fitted_std_w:.0f} W" for f in cal.flat)
    rows = cal.learned.rows
    return [(f"Calibrated by `strategist calibrate` from {', '.join(Path(s).name for s in cal.sources)}: "
             f"{cal.records} records, {cal.driving_s / 3600:.1f} h of driving with power readings"),
            (f"({rows['drive_power']} one-minute power rows, {rows['outliers']} outliers left out); the prior: "
             f"{cal.prior.name!r}."),
            "Each fitted value's comment gives its 1-sigma and whether the data identified it.",
            f"Electrical power on the flat in still air: {flat}",
            "(the prior: " + ", ".join(f"{f.toml_w:.0f} W" for f in cal.flat) + ")."]


def vehicle_toml(cal: Calibration, out_path: str | Path, *, raw: dict[str, Any] | None = None,
                 raw_dir: str | Path | None = None) -> tuple[str, dict[Path, str]]:
    """The fitted vehicle TOML for ``out_path`` and the table files to write beside it.

    ``raw``: the prior's TOML as read (its keys and order kept; its table file names
    relative to ``raw_dir``, rewritten relative to ``out_path``); None: the prior's
    config (its tables, carried as data, written as CSV beside ``out_path``). The fitted
    values replace the scalars, ``[correction]`` carries what tables carry; comments give
    each value's 1-sigma and whether the data identified it. Loads with
    :func:`strategist.config.load_vehicle` as :attr:`Calibration.fitted` (to 6 digits).
    """
    out_path = Path(out_path)
    data = json.loads(json.dumps(raw)) if raw is not None else cal.prior.model_dump(mode="json", exclude_none=True)
    data.pop("correction", None)
    comments: dict[tuple[str, str], str] = {}
    for v in cal.values:
        if v.section != "correction":
            data.setdefault(v.section, {})[v.key] = float(v.value)
            comments[(v.section, v.key)] = v.comment()
    # What went to the correction (a table's scale, a negative rest) leaves its scalar at 0.
    fitted = cal.fitted
    for section, key in (("body", "rolling_resistance_per_kmh"), ("motor", "auxiliary_power_w")):
        if key in data.get(section, {}) or getattr(getattr(fitted, section), key) != 0.0:
            data.setdefault(section, {})[key] = float(getattr(getattr(fitted, section), key))
    neutral = CorrectionConfig()
    corr = {k: float(getattr(fitted.correction, k)) for k in CorrectionConfig.model_fields
            if getattr(fitted.correction, k) != getattr(neutral, k)}
    if corr:
        data["correction"] = corr
        comments.update({(v.section, v.key): v.comment() for v in cal.values if v.section == "correction"})
    files = _tables(data, None if raw_dir is None else Path(raw_dir), out_path)
    return _emit(data, comments, _header(cal)), files


def _emit(data: dict[str, Any], comments: dict[tuple[str, str], str], header: list[str]) -> str:
    """TOML text of a vehicle's nested mapping (scalars and tables only), with comments."""
    lines = [f"# {h}" for h in header] + [""]

    def put(prefix: tuple[str, ...], table: dict[str, Any]) -> None:
        for k, v in table.items():
            if not isinstance(v, dict):
                note = comments.get((prefix[-1], k)) if prefix else None
                lines.append(f"{k} = {_toml_scalar(v)}" + (f"  # {note}" if note else ""))
        for k, v in table.items():
            if isinstance(v, dict):
                lines.extend(["", f"[{'.'.join((*prefix, k))}]"])
                put((*prefix, k), v)

    put((), data)
    return "\n".join(lines) + "\n"


def summary(cal: Calibration) -> str:
    """The calibration as people read it: the fitted values, the power on the flat, the
    residuals by speed band before and after."""
    rows = cal.learned.rows
    lo, hi = cal.speed_range_kmh
    out = [(f"calibrated {cal.prior.name!r} from {len(cal.sources)} log(s): {cal.records} records, "
            f"{cal.driving_s / 3600:.1f} h of driving with power readings ({rows['drive_power']} one-minute power "
            f"rows, {rows['outliers']} outliers left out), speeds {lo:.0f}-{hi:.0f} km/h"),
           "", f"  {'value':<52} {'fitted':>11} {'1-sigma':>10} {'prior':>11}  identified"]
    for v in cal.values:
        mark = "no: prior kept" if v.kept_prior else ("yes" if v.identified else "jointly")
        out.append(f"  {v.section + '.' + v.key + (' (' + v.unit + ')' if v.unit else ''):<52} {_num(v.value):>11} "
                   f"{_num(v.std):>10} {_num(v.prior):>11}  {mark}")
    out.append(f"  {'sun over the forecast (not part of the car)':<52} {_num(cal.sun_bias):>11} "
               f"{_num(cal.learned.parameters['sun_bias'].std):>10} {1:>11}")
    out += ["", "electrical power on the flat, still air:",
            f"  {'speed':>9} {'prior W':>9} {'fitted W':>9} {'1-sigma':>8} {'change':>8}"]
    for f in cal.flat:
        out.append(f"  {f.speed_kmh:>5.0f} km/h {f.toml_w:>9.0f} {f.fitted_w:>9.0f} {f.fitted_std_w:>8.1f} "
                   f"{100 * (f.fitted_w / f.toml_w - 1):>+7.1f}%")
    out += ["", "measured - predicted electrical power by speed band (mean, and rms of the intervals):",
            (f"  {'band km/h':>9} {'min':>6} {'measured W':>10} {'prior W':>8} {'error':>7} {'rms':>6} "
             f"{'fitted W':>8} {'error':>7} {'rms':>6}")]
    for r in cal.residuals:
        out.append(f"  {r.low_kmh:>4.0f}-{r.high_kmh:<4.0f} {r.duration_s / 60:>6.0f} {r.measured_w:>10.0f} "
                   f"{r.toml_w:>8.0f} {r.toml_error_pct:>+6.1f}% {r.toml_rms_w:>6.0f} {r.fitted_w:>8.0f} "
                   f"{r.fitted_error_pct:>+6.1f}% {r.fitted_rms_w:>6.0f}")
    if not cal.residuals:
        out.append("  (no interval with the car's draw measured: battery and array power, or motor power)")
    out += [f"note: {n}" for n in cal.notes]
    return "\n".join(out)


def plot_fit(cal: Calibration, path: str | Path) -> Path:
    """A PNG: the power on the flat against speed (the measured intervals corrected to the
    flat with the fitted car, the prior's and the fitted curves) and the residual by band."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (a, b) = plt.subplots(1, 2, figsize=(13, 5), constrained_layout=True)
    fig.suptitle(f"{cal.prior.name}: calibrated from {', '.join(Path(s).name for s in cal.sources)}", fontsize=10)
    speed, power = cal.plot_points
    a.scatter(speed, power, s=3, color="0.6", alpha=0.4, label="measured (corrected to the flat, still air)")
    lo = max(0.0, min(cal.speed_range_kmh[0], min(FLAT_SPEEDS_KMH)) - 10.0)
    v = np.linspace(lo, max(cal.speed_range_kmh[1], max(FLAT_SPEEDS_KMH)) + 10.0, 100)
    a.plot(v, flat_power_w(cal.prior, v), "--", color="C3", label="prior TOML")
    a.plot(v, flat_power_w(cal.fitted, v), color="C0", label="fitted")
    for f in cal.flat:
        a.errorbar(f.speed_kmh, f.fitted_w, yerr=f.fitted_std_w, fmt="o", color="C0", ms=4, capsize=3)
    a.set_xlabel("speed, km/h")
    a.set_ylabel("electrical power on the flat, W")
    a.grid(alpha=0.3)
    a.legend(fontsize=8, loc="upper left")
    mid = np.array([0.5 * (r.low_kmh + r.high_kmh) for r in cal.residuals])
    width = 0.4 * SPEED_BAND_KMH
    b.bar(mid - width / 2, [r.toml_error_pct for r in cal.residuals], width, color="C3", label="prior TOML")
    b.bar(mid + width / 2, [r.fitted_error_pct for r in cal.residuals], width, color="C0", label="fitted")
    b.axhline(0.0, color="k", lw=0.8)
    b.set_xticks(mid, [f"{r.low_kmh:.0f}-{r.high_kmh:.0f}\n{r.duration_s / 60:.0f} min" for r in cal.residuals])
    b.set_xlabel("speed band, km/h (and the time driven in it)")
    b.set_ylabel("measured - predicted power, % of measured")
    b.grid(alpha=0.3, axis="y")
    b.legend(fontsize=8)
    out = Path(path)
    fig.savefig(out, dpi=100)
    plt.close(fig)
    return out
