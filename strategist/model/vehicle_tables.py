"""Smooth functions of a car's measured tables, for NumPy and CasADi alike.

The NLP needs every function it sees twice differentiable, so a table is never
interpolated piecewise inside it. Instead:

- 1-D tables (C_r by speed, drag area by yaw, regen efficiency by speed, R and V_oc by
  SoC) are fitted by linear least squares with a low-degree polynomial in the axis
  scaled to [-1, 1] (cubic; the drag area an even quartic in the yaw angle, as a car is
  symmetric), evaluated by Horner's rule with the argument clamped to the table's range
  (held flat beyond it, never extrapolated). Smooth (C-infinity inside the range) and an
  SX expression, so IPOPT's derivatives are CasADi's exact ones.
- The motor map (efficiency by force and speed) is turned into its loss power
  ``P_loss = F v (1/eta - 1)`` and fitted with the physical loss basis
  ``{1, v, v^2, F v, F^2}`` (controller and bearing losses, iron losses, windage,
  losses proportional to power, copper ``I^2 R`` with torque proportional to current):
  smooth, positive where the map is, and it needs no grid (datasheet points will do).
- The array's table (beam factor by sun elevation x relative azimuth) never enters the
  NLP symbolically: the sun is tabulated per place and race clock outside it
  (:mod:`strategist.model.tables`), so it is interpolated *bilinearly* in the table,
  numerically, where pvlib's beam irradiance is computed (:mod:`strategist.model.solar`).

A flat table (one value everywhere) fits to that constant exactly, and a constant
efficiency map to ``(1/eta - 1) F v`` exactly: every table reduces to the scalar model.
A fit that misses its table by more than :data:`MAX_FIT_ERROR` (relative) is an error
naming the file and column (:func:`check_fits`): the table has features no smooth
low-degree curve follows, and the NLP would plan for a car that is not the one measured.
Each fit is cached on its :class:`~strategist.config.TableData`.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TypeVar

import numpy as np
from scipy.interpolate import RegularGridInterpolator

from strategist.errors import InputError
from strategist.model.smooth import clip

__all__ = ["SmoothCurve", "MotorLossFit", "ArrayFactor", "fit_curve", "fit_motor_losses", "rolling_curve",
           "tyre_coefficients", "drag_area_curve", "motor_loss_fit", "regen_curve", "battery_curve", "array_factor",
           "check_fits", "MAX_FIT_ERROR"]

MAX_FIT_ERROR = 0.03
"""Largest relative miss of a fit at a table's points (of the column's largest value;
efficiency maps: absolute, in efficiency)."""


@dataclass(frozen=True)
class SmoothCurve:
    """``y(x) = sum_i c_i u^i`` with ``u = (clip(x, lo, hi) - mid) / half``; ``even``:
    the polynomial is in ``x^2`` (``u = (x^2 clipped to [0, hi^2]) / hi^2``), for a
    function symmetric about 0 (the yaw angle)."""

    coeffs: tuple[float, ...]
    lo: float
    hi: float
    even: bool = False

    def __call__(self, x):
        if self.even:
            u = clip(x * x, 0.0, self.hi * self.hi) / (self.hi * self.hi)
        else:
            mid, half = 0.5 * (self.lo + self.hi), 0.5 * (self.hi - self.lo)
            u = (clip(x, self.lo, self.hi) - mid) / half
        y = 0.0 * u + self.coeffs[-1]
        for c in self.coeffs[-2::-1]:
            y = y * u + c
        return y

    @property
    def is_constant(self) -> bool:
        return all(abs(c) <= 1e-14 * max(abs(self.coeffs[0]), 1e-300) for c in self.coeffs[1:])


def fit_curve(x, y, degree: int = 3, *, even: bool = False) -> SmoothCurve:
    """Least-squares polynomial of ``degree`` (at most one less than the points; even:
    ``degree`` in ``x^2``, at most half the points less one) through (x, y)."""
    x, y = np.asarray(x, dtype=float), np.asarray(y, dtype=float)
    if even:
        hi = float(np.max(np.abs(x)))
        u = x * x / (hi * hi)
        deg = max(0, min(degree, len(np.unique(u)) - 1))
        coeffs = np.polynomial.polynomial.polyfit(u, y, deg)
        if np.ptp(y) == 0.0:
            coeffs = np.concatenate([[y[0]], np.zeros(deg)])
        return SmoothCurve(tuple(float(c) for c in coeffs), 0.0, hi, even=True)
    lo, hi = float(x.min()), float(x.max())
    u = (x - 0.5 * (lo + hi)) / (0.5 * (hi - lo))
    deg = max(0, min(degree, len(x) - 1))
    coeffs = np.polynomial.polynomial.polyfit(u, y, deg)
    # A flat table: exactly its constant (least squares leaves 1e-17 in the others).
    if np.ptp(y) == 0.0:
        coeffs = np.concatenate([[y[0]], np.zeros(deg)])
    return SmoothCurve(tuple(float(c) for c in coeffs), lo, hi)


LOSS_BASIS = ("1", "v", "v^2", "F v", "F^2")


@dataclass(frozen=True)
class MotorLossFit:
    """Drive losses ``P_loss(F, v) = k0 + k1 v + k2 v^2 + k3 F v + k4 F^2``, W, F the
    tractive force (N), v the speed (m/s), both held at 0 from below and extrapolated
    beyond the map (the basis is physical: copper losses keep growing as F^2).
    ``no_load`` (``k0 + k1 v + k2 v^2``) is drawn whenever the car moves."""

    coeffs: tuple[float, ...]
    v_max: float
    f_max: float

    def load_dependent(self, force_n, speed_ms):
        f = clip(force_n, 0.0, np.inf)
        v = clip(speed_ms, 0.0, np.inf)
        return f * (self.coeffs[3] * v + self.coeffs[4] * f)

    def no_load(self, speed_ms):
        v = clip(speed_ms, 0.0, np.inf)
        return self.coeffs[0] + v * (self.coeffs[1] + self.coeffs[2] * v)

    def efficiency(self, force_n, speed_ms):
        """The fit's efficiency ``F v / (F v + P_loss)`` (NumPy), for checks."""
        p = np.asarray(force_n) * np.asarray(speed_ms)
        return p / (p + self.load_dependent(force_n, speed_ms) + self.no_load(speed_ms))


def fit_motor_losses(force_n, speed_ms, efficiency) -> MotorLossFit:
    """Least squares of the loss power on :data:`LOSS_BASIS`, weighted by 1/(F v) so that
    each point's efficiency counts alike (low-power points have small losses in W)."""
    f, v, eta = (np.asarray(a, dtype=float) for a in (force_n, speed_ms, efficiency))
    keep = (f > 0) & (v > 0)
    f, v, eta = f[keep], v[keep], eta[keep]
    loss = f * v * (1.0 / eta - 1.0)
    basis = np.stack([np.ones_like(v), v, v * v, f * v, f * f], axis=1)
    w = 1.0 / (f * v)
    if np.ptp(eta) == 0.0:  # a flat map: exactly (1/eta - 1) F v
        coeffs = np.array([0.0, 0.0, 0.0, 1.0 / eta[0] - 1.0, 0.0])
    else:
        coeffs = np.linalg.lstsq(basis * w[:, None], loss * w, rcond=None)[0]
    return MotorLossFit(tuple(float(c) for c in coeffs), float(v.max()), float(f.max()))


class ArrayFactor:
    """The beam factor, bilinear in the table of sun elevation (deg) x azimuth relative
    to the heading (deg, clockwise from the nose); clamped at the table's edges. A table
    whose azimuth runs over [0, 180] is a mirror-symmetric car (|azimuth| is looked up);
    otherwise it must cover a full turn (0..360 or -180..180) and is read periodically."""

    def __init__(self, elevation_deg, rel_azimuth_deg, factor, source: str = "array table"):
        el, az = np.unique(elevation_deg), np.unique(rel_azimuth_deg)
        values = np.asarray(factor, dtype=float).reshape(len(el), len(az))
        self.mirror = bool(az[0] >= 0.0 and az[-1] <= 180.0 and np.isclose(az[0], 0.0) and np.isclose(az[-1], 180.0))
        if not self.mirror and not np.isclose(az[-1] - az[0], 360.0):
            raise InputError(f"rel_azimuth_deg runs from {az[0]:g} to {az[-1]:g}: give 0..180 (a symmetric car) or a "
                             "full turn, 0..360 or -180..180, its ends equal", source=source, field="rel_azimuth_deg")
        self.az0 = float(az[0])
        self._f = RegularGridInterpolator((el, az), values, method="linear", bounds_error=False, fill_value=None)
        self._el = (float(el[0]), float(el[-1]))

    def __call__(self, elevation_deg, rel_azimuth_deg):
        el = np.clip(np.asarray(elevation_deg, dtype=float), *self._el)
        az = np.asarray(rel_azimuth_deg, dtype=float)
        if self.mirror:
            az = np.abs((az + 180.0) % 360.0 - 180.0)
        else:
            az = (az - self.az0) % 360.0 + self.az0
        el, az = np.broadcast_arrays(el, az)
        return self._f(np.stack([el.ravel(), az.ravel()], axis=1)).reshape(el.shape)


# ------------------------------------------------------------------ per vehicle, cached
def _cached(table, key, build):
    if key not in table._cache:
        table._cache[key] = build()
    return table._cache[key]


def rolling_curve(vehicle) -> SmoothCurve | None:
    """C_r(v), v in m/s: the speed table's cubic, or ``c0 + c1 v`` (scalar + per km/h, or
    the tyre table at the pressure); None: the constant ``rolling_resistance``."""
    b = vehicle.body
    if b.rolling_table is not None:
        t = b.rolling_table
        return _cached(t, "curve", lambda: fit_curve(t.column("speed_ms"), t.column("crr")))
    if b.tyre_table is not None:
        c0, c1 = tyre_coefficients(vehicle)
        return SmoothCurve((c0 + c1 * 50.0, c1 * 50.0), 0.0, 100.0)
    if b.rolling_resistance_per_kmh > 0:
        c1 = b.rolling_resistance_per_kmh * 3.6  # per m/s
        return SmoothCurve((b.rolling_resistance + c1 * 50.0, c1 * 50.0), 0.0, 100.0)  # exact on 0..100 m/s
    return None


def tyre_coefficients(vehicle) -> tuple[float, float]:
    """(c0, c1 per m/s) of the tyre table at ``tyre_pressure_bar``, linear between rows
    (held at the ends)."""
    t, p = vehicle.body.tyre_table, vehicle.body.tyre_pressure_bar * 1e5
    x = t.column("pressure_pa")
    return float(np.interp(p, x, t.column("c0"))), float(np.interp(p, x, t.column("c1_s_per_m")))


def drag_area_curve(vehicle) -> SmoothCurve | None:
    """c_D A(yaw), yaw in radians: an even quartic; None: ``drag_coefficient * frontal_area_m2``."""
    t = vehicle.body.yaw_table
    if t is None:
        return None
    return _cached(t, "curve", lambda: fit_curve(np.radians(t.column("yaw_deg")), t.column("cda_m2"), 2, even=True))


def motor_loss_fit(vehicle) -> MotorLossFit | None:
    t = vehicle.motor.map
    if t is None:
        return None
    return _cached(t, "fit", lambda: fit_motor_losses(t.column("force_n"), t.column("speed_ms"),
                                                      t.column("efficiency")))


def regen_curve(vehicle) -> SmoothCurve | None:
    t = vehicle.motor.regen_table
    if t is None:
        return None
    return _cached(t, "curve", lambda: fit_curve(t.column("speed_ms"), t.column("efficiency")))


def battery_curve(vehicle, name: str) -> SmoothCurve | None:
    """A battery curve by SoC: ``resistance_discharge_ohm``, ``resistance_charge_ohm``
    (either falls back on a ``resistance_ohm`` column) or ``ocv_v``; None: the scalar."""
    t = vehicle.battery.table
    if t is None:
        return None
    col = name if name in t.columns else ("resistance_ohm" if name.startswith("resistance") else None)
    if col not in t.columns:
        return None
    return _cached(t, col, lambda: fit_curve(t.column("soc"), t.column(col)))


def array_factor(vehicle) -> ArrayFactor | None:
    t = vehicle.array.table
    if t is None:
        return None
    return _cached(t, "factor", lambda: ArrayFactor(t.column("elevation_deg"), t.column("rel_azimuth_deg"),
                                                    t.column("factor"), source=t.source))


def _check(curve_values, table_values, source: str, column: str, what: str, scale: float | None = None) -> None:
    miss = np.abs(np.asarray(curve_values) - np.asarray(table_values))
    scale = float(np.max(np.abs(table_values))) if scale is None else scale
    worst = int(np.argmax(miss))
    if miss[worst] > MAX_FIT_ERROR * scale:
        raise InputError(f"no smooth {what} follows this table: it misses row {worst + 1} by {miss[worst]:.3g} "
                         f"(more than {MAX_FIT_ERROR:.0%} of {scale:.3g}); smooth the measurements or add points",
                         source=source, field=column)


_Fit = TypeVar("_Fit")


def _fitted(fit: _Fit | None) -> _Fit:
    """The fit of a table the vehicle has (so never None)."""
    assert fit is not None
    return fit


def check_fits(vehicle) -> None:
    """Build every fit of a vehicle's tables and check it follows its table (see
    :data:`MAX_FIT_ERROR`); an InputError naming the file and column otherwise."""
    b, m, bat = vehicle.body, vehicle.motor, vehicle.battery
    if b.rolling_table is not None:
        t = b.rolling_table
        _check(_fitted(rolling_curve(vehicle))(t.column("speed_ms")), t.column("crr"), t.source, "crr",
               "cubic in speed")
    if b.yaw_table is not None:
        t = b.yaw_table
        _check(_fitted(drag_area_curve(vehicle))(np.radians(t.column("yaw_deg"))), t.column("cda_m2"), t.source,
               "cda_m2", "even quartic in yaw")
    if m.regen_table is not None:
        t = m.regen_table
        _check(_fitted(regen_curve(vehicle))(t.column("speed_ms")), t.column("efficiency"), t.source, "efficiency",
               "cubic in speed")
    if m.map is not None:
        t, fit = m.map, _fitted(motor_loss_fit(vehicle))
        f, v = t.column("force_n"), t.column("speed_ms")
        keep = (f > 0) & (v > 0)
        _check(fit.efficiency(f[keep], v[keep]), t.column("efficiency")[keep], t.source, "efficiency",
               "loss model (1, v, v^2, F v, F^2)", scale=1.0)
    if bat.table is not None:
        t = bat.table
        for col in ("resistance_discharge_ohm", "resistance_charge_ohm", "resistance_ohm", "ocv_v"):
            if col in t.columns:
                curve = fit_curve(t.column("soc"), t.column(col))
                _check(curve(t.column("soc")), t.column(col), t.source, col, "cubic in SoC")
    if vehicle.array.table is not None:
        array_factor(vehicle)
