"""The EVPCM power model (second seed, eq. 1-2), its parameters and the exact interval step.

Equation numbers refer to Wang & Cassandras, "Optimal Motion Control for Energy-aware
Electric Vehicles". The car moves on flat ground: ``x' = v``, ``v' = a``, ``e' = -P``
(eq. 4-6), with the battery output power of eq. 2

    F = m a + k v^2 + m g mu                  (traction force, eq. 1), N
    P = (r / K^2) F^2 + v F                   (copper loss + traction power), W
    K = K_a phi N / R                         (force per ampere, Table I), N/A

Every function takes NumPy arrays or CasADi expressions (plain arithmetic only), so the
NLPs and the checks share one physics.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Annotated

from pydantic import Field

from ..config import StrictModel, default_config, read_toml, validate_model
from ..errors import InputError

__all__ = [
    "EVPCMVehicle",
    "load_evpcm_vehicle",
    "traction_force_n",
    "battery_power_w",
    "interval_step",
    "power_polynomial",
    "cruise_energy_per_m",
    "best_cruise_speed_ms",
    "check_value",
    "E0_MIN_J",
    "E0_MAX_J",
]

Positive = Annotated[float, Field(gt=0)]


# The energies the solvers are verified on (tests/test_evpcm*.py): beyond them the
# problems leave the scales the NLPs are built for.
E0_MIN_J = 1e2
E0_MAX_J = 1e9


class EVPCMBody(StrictModel):
    mass_kg: Annotated[float, Field(gt=0, le=1e5)]
    gravity_m_s2: Annotated[float, Field(gt=0, le=30)] = 9.8
    rolling_resistance: Annotated[float, Field(ge=0, lt=0.5)]
    """mu of eq. 1 (dimensionless)."""
    air_resistance_kg_m: Annotated[float, Field(gt=0, le=100)]
    """k of eq. 1: aerodynamic force k v^2, kg/m (> 0, or the range problem would drive
    infinitely fast)."""


class EVPCMMotor(StrictModel):
    armature_constant_v_s: Positive
    """K_a * phi of Table I/II (armature constant times flux), V s."""
    coil_resistance_ohm: Annotated[float, Field(gt=0)]
    """r of eq. 2 (> 0, or the range problem would drive infinitely slowly)."""
    gear_ratio: Positive = 1.0
    """N of Table I."""
    tire_radius_m: Positive
    """R of Table I."""


class EVPCMLimits(StrictModel):
    min_acceleration_m_s2: Annotated[float, Field(lt=0, ge=-100)]
    """a_min of eq. 10 (negative)."""
    max_acceleration_m_s2: Annotated[float, Field(gt=0, le=100)]
    """a_max of eq. 10."""


class EVPCMBattery(StrictModel):
    initial_energy_j: Annotated[float, Field(ge=E0_MIN_J, le=E0_MAX_J)] = 1e4
    """E0 of eq. 7 (Table II); the default of the library's solvers."""


class EVPCMVehicle(StrictModel):
    """An EVPCM car (Table II of the second seed is ``configs/vehicles/evpcm-toyota-coms.toml``)."""

    name: str
    description: str = ""
    body: EVPCMBody
    motor: EVPCMMotor
    limits: EVPCMLimits
    battery: EVPCMBattery = EVPCMBattery()

    @property
    def motor_constant_n_per_a(self) -> float:
        """K = K_a phi N / R (Table I), N/A (equivalently V s/m)."""
        m = self.motor
        return m.armature_constant_v_s * m.gear_ratio / m.tire_radius_m

    @property
    def loss_coefficient_w_per_n2(self) -> float:
        """r / K^2 of eq. 2: copper loss per squared traction force, W/N^2."""
        return self.motor.coil_resistance_ohm / self.motor_constant_n_per_a**2

    @property
    def rolling_force_n(self) -> float:
        """m g mu of eq. 1, N."""
        b = self.body
        return b.mass_kg * b.gravity_m_s2 * b.rolling_resistance

    @property
    def a_min(self) -> float:
        return self.limits.min_acceleration_m_s2

    @property
    def a_max(self) -> float:
        return self.limits.max_acceleration_m_s2


def load_evpcm_vehicle(path: str | Path | None = None) -> EVPCMVehicle:
    """Load an EVPCM vehicle TOML (default: Table II, the Toyota COMS)."""
    path = Path(path) if path is not None else default_config("evpcm_vehicle")
    return validate_model(EVPCMVehicle, read_toml(path), str(path))


def check_value(value, field: str, *, lo: float | None = None, hi: float | None = None, unit: str = "",
                allow_inf: bool = False) -> float:
    """``value`` as a float, or an InputError naming ``field``: NaN, +-inf (unless
    ``allow_inf``) and values outside ``[lo, hi]`` are refused."""
    try:
        x = float(value)
    except (TypeError, ValueError):
        raise InputError(f"expected a number, got {value!r}", field=field) from None
    if math.isnan(x):
        raise InputError("is NaN, expected a number", field=field)
    if math.isinf(x) and not (allow_inf and x > 0):
        raise InputError(f"is {x}, expected a finite number", field=field)
    span = f"[{lo:g}, {hi:g}] {unit}".rstrip() if lo is not None and hi is not None else ""
    if lo is not None and x < lo:
        raise InputError(f"{x:g} {unit} is below {lo:g} {unit}" + (f" (supported: {span})" if span else ""),
                         field=field)
    if hi is not None and x > hi and not math.isinf(x):
        raise InputError(f"{x:g} {unit} is above {hi:g} {unit}" + (f" (supported: {span})" if span else ""),
                         field=field)
    return x


# ----------------------------------------------------------------------------- physics
def traction_force_n(accel_m_s2, speed_ms, vehicle: EVPCMVehicle):
    """F = m a + k v^2 + m g mu (eq. 1), N."""
    return vehicle.body.mass_kg * accel_m_s2 + vehicle.body.air_resistance_kg_m * speed_ms * speed_ms \
        + vehicle.rolling_force_n


def battery_power_w(accel_m_s2, speed_ms, vehicle: EVPCMVehicle):
    """Battery output power P[a, v] of eq. 2, W (negative: regenerative braking)."""
    f = traction_force_n(accel_m_s2, speed_ms, vehicle)
    return vehicle.loss_coefficient_w_per_n2 * f * f + speed_ms * f


def _poly_mul(p, q):
    """Product of two polynomials given by their coefficients, lowest degree first."""
    out = [0.0] * (len(p) + len(q) - 1)
    for i, pi in enumerate(p):
        for j, qj in enumerate(q):
            out[i + j] = out[i + j] + pi * qj
    return out


def power_polynomial(v0, a0, a1, h, vehicle: EVPCMVehicle) -> list:
    """Coefficients ``p_0 .. p_8`` of ``P(s) = sum p_k s^k``, the power of eq. 2 over an
    interval of ``h`` s in its normalised time ``s = t / h``, when the acceleration goes
    linearly from ``a0`` to ``a1`` (so ``v = v0 + h (a0 s + (a1 - a0) s^2 / 2)``)."""
    b = vehicle.body
    v = [v0, h * a0, h * (a1 - a0) / 2.0]
    v2 = _poly_mul(v, v)
    force = [b.air_resistance_kg_m * c for c in v2]  # eq. 1: m a + k v^2 + m g mu
    force[0] = force[0] + b.mass_kg * a0 + vehicle.rolling_force_n
    force[1] = force[1] + b.mass_kg * (a1 - a0)
    loss = _poly_mul(force, force)
    traction = _poly_mul(v, force)
    return [vehicle.loss_coefficient_w_per_n2 * q + (traction[k] if k < len(traction) else 0.0)
            for k, q in enumerate(loss)]


def interval_step(x0, v0, a0, a1, h, vehicle: EVPCMVehicle, *, energy_bernstein: bool = False):
    """Exact step over an interval of ``h`` s whose acceleration goes linearly from
    ``a0`` to ``a1`` (m/s2): returns ``(x1, v1, energy_j)``, the distance and speed at its
    end and the battery energy it uses, ``int_0^h P dt`` (eq. 6).

    With ``a`` linear, ``v`` is quadratic and ``x`` cubic in time (eq. 4-5 integrated in
    closed form), and ``P`` of eq. 2 is a polynomial of degree 8 (:func:`power_polynomial`),
    integrated term by term: no quadrature error. This is the one building block of the
    parametric problems (each phase of eq. 19 and 45 is one such interval) and of the
    optimal-control NLPs (many of them).

    ``energy_bernstein``: also return the ten Bernstein coefficients of the energy
    *left*, ``e(s) = e(0) - int_0^{s h} P``, taking ``e(0) = 0`` (add the interval's
    initial energy to each): ``e(t) >= 0`` holds on the whole interval if they are all
    non-negative (the polynomial lies in their convex hull).
    """
    v1 = v0 + h * (a0 + a1) / 2.0
    x1 = x0 + v0 * h + a0 * h * h / 2.0 + (a1 - a0) * h * h / 6.0
    p = power_polynomial(v0, a0, a1, h, vehicle)
    used = [0.0] + [h * pk / (k + 1) for k, pk in enumerate(p)]  # int_0^{s h} P dt, power basis in s
    energy = sum(used[1:])
    if not energy_bernstein:
        return x1, v1, energy
    n = len(used) - 1
    bern = [-sum(math.comb(j, k) / math.comb(n, k) * used[k] for k in range(1, j + 1)) for j in range(n + 1)]
    return x1, v1, energy, bern


def cruise_energy_per_m(speed_ms, vehicle: EVPCMVehicle):
    """Battery energy per metre at constant speed, P(0, v) / v, J/m."""
    return battery_power_w(0.0, speed_ms, vehicle) / speed_ms


def best_cruise_speed_ms(vehicle: EVPCMVehicle) -> float:
    """The speed of least energy per metre at constant speed (the range problem's
    turnpike): the minimiser of ``P(0, v) / v``, m/s."""
    from scipy.optimize import minimize_scalar

    c, k, f0 = vehicle.loss_coefficient_w_per_n2, vehicle.body.air_resistance_kg_m, vehicle.rolling_force_n
    # P/v - f0 = c (k v^2 + f0)^2 / v + k v^2: unimodal in log v (c f0^2 / v falls, the
    # rest rises), so a bounded search in log v finds its one minimum.
    res = minimize_scalar(lambda u: c * (k * math.exp(2 * u) + f0) ** 2 * math.exp(-u) + k * math.exp(2 * u),
                          bounds=(math.log(1e-6), math.log(1e4)), method="bounded", options={"xatol": 1e-12})
    return float(math.exp(res.x))
