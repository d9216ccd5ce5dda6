"""Vehicle physics (MODEL.md sections 5-6, eq. 2c, 4-6, 15 of the seed paper).

One physics for the NLP and the forward simulation: each function takes NumPy arrays or
CasADi expressions and returns the same kind, so the independent check tests the
discretisation, not a second copy of the equations.
"""

from __future__ import annotations

import numpy as np

from strategist.config import VehicleConfig

__all__ = [
    "aero_drag_coefficient",
    "drag_force",
    "grade_and_rolling_accel",
    "propulsion_power",
    "motor_loss_power",
    "battery_internal_power",
    "max_battery_output_w",
    "BATTERY_OUTPUT_MARGIN",
    "air_density",
]


def _is_symbolic(x) -> bool:
    return type(x).__module__.startswith("casadi")


def _sqrt(x):
    if _is_symbolic(x):
        import casadi

        return casadi.sqrt(x)
    return np.sqrt(x)


def _tanh(x):
    if _is_symbolic(x):
        import casadi

        return casadi.tanh(x)
    return np.tanh(x)


def aero_drag_coefficient(vehicle: VehicleConfig, air_density_kg_m3=None):
    """``0.5 rho c_D A_f`` of eq. 4, N/(m/s)^2."""
    rho = vehicle.body.air_density_kg_m3 if air_density_kg_m3 is None else air_density_kg_m3
    return 0.5 * rho * vehicle.body.drag_coefficient * vehicle.body.frontal_area_m2


def drag_force(speed_ms, wind_along_ms, vehicle: VehicleConfig, air_density_kg_m3=None):
    """Signed aerodynamic drag along the track, eq. 4-5, N.

    ``v_rel = v - alpha_w * w_eff`` with ``w_eff`` the along-track wind (positive:
    tailwind). Positive drag opposes motion. NumPy only: the NLP uses eq. 8's square
    (``v_rel^2``, the same wherever the car is faster than the tailwind at its height)
    instead of the absolute value.
    """
    c = aero_drag_coefficient(vehicle, air_density_kg_m3)
    v_rel = np.asarray(speed_ms) - vehicle.body.wind_altitude_coefficient * np.asarray(wind_along_ms)
    return c * v_rel * np.abs(v_rel)


def grade_and_rolling_accel(slope, vehicle: VehicleConfig):
    """``g sin(theta) + C_r g cos(theta)`` of eq. 15b for a slope (rise/run), m/s2."""
    g = vehicle.body.gravity_m_s2
    cos_t = 1.0 / _sqrt(1.0 + slope * slope)
    return g * slope * cos_t + vehicle.body.rolling_resistance * g * cos_t


def propulsion_power(speed_ms, accel_plus, accel_minus, vehicle: VehicleConfig):
    """Electrical power of the motor, eq. 6 with Table 1's mu_e, mu_r, W.

    ``accel_plus >= 0`` is traction and ``accel_minus <= 0`` braking, both as force per
    unit mass (m/s2): ``P = m v (a+ / mu_e + a- * mu_r)``.
    """
    m = vehicle.body.mass_kg
    mot = vehicle.motor
    return m * speed_ms * (accel_plus / mot.efficiency + accel_minus * mot.regen_efficiency)


def motor_loss_power(accel_plus, accel_minus, vehicle: VehicleConfig):
    """Motor copper losses of the EVPCM (second seed, eq. 2): ``r / K^2 * F^2``, W.

    ``F = m (a+ + a-)`` is the motor's force. Zero unless the vehicle config selects
    ``motor.losses.model = "evpcm"``.
    """
    loss = vehicle.motor.losses
    if loss.model != "evpcm":
        return 0.0 * accel_plus
    force = vehicle.body.mass_kg * (accel_plus + accel_minus)
    return loss.coil_resistance_ohm / loss.motor_constant_n_per_a**2 * force * force


BATTERY_OUTPUT_MARGIN = 0.02
"""Share of the pack's theoretical maximum power the motor controller keeps in reserve."""


def max_battery_output_w(vehicle: VehicleConfig, margin: float = BATTERY_OUTPUT_MARGIN) -> float:
    """Most terminal power the pack delivers, ``(1 - margin) V_oc^2 / (4 R_dis)``, W.

    ``V_oc^2 / (4 R_dis)`` is the top of eq. 6: there the terminal voltage is half
    ``V_oc``, the internal power twice the terminal one, and beyond it there is no root.
    A motor controller stops short of it (``margin``, 2 % by default: the internal power
    is then 1.75 times the terminal one); ``margin=0`` gives the theoretical maximum.
    Infinite for a pack without discharge resistance.
    """
    bat = vehicle.battery
    if bat.resistance_discharge_ohm <= 0:
        return float("inf")
    return (1.0 - margin) * bat.open_circuit_voltage_v**2 / (4.0 * bat.resistance_discharge_ohm)


def battery_internal_power(net_power_w, vehicle: VehicleConfig, switch_w: float = 0.0):
    """Battery internal (chemical) power ``P_b`` for a terminal demand, W (eq. 6).

    Solves ``P_b = P_net + R (P_b / V_oc)^2`` for the root through the origin,
    ``P_b = 2 P_net / (1 + sqrt(1 - 4 R P_net / V_oc^2))``, with ``R = R_dis`` when
    discharging (``P_net > 0``) and ``R_chg`` when charging. ``switch_w > 0`` blends the
    two resistances with a logistic of that width (for the NLP); 0 switches exactly.

    Demands beyond the pack's maximum power :func:`max_battery_output_w` have no root.
    For NumPy input the discriminant is clipped at 0 there, so such a demand costs
    ``2 P_net`` (continuous and increasing at the maximum, never NaN for finite input;
    the forward simulation never asks for it, it limits the car first). CasADi
    expressions are guarded instead (the NLP's own domain).
    """
    bat = vehicle.battery
    r_dis, r_chg = bat.resistance_discharge_ohm, bat.resistance_charge_ohm
    v2 = bat.open_circuit_voltage_v**2
    symbolic = _is_symbolic(net_power_w)
    if not symbolic:
        net_power_w = np.asarray(net_power_w, dtype=float)
    if switch_w > 0:  # a logistic, written with tanh so it never overflows
        r = r_chg + (r_dis - r_chg) * 0.5 * (1.0 + _tanh(0.5 * net_power_w / switch_w))
    else:
        r = np.where(np.asarray(net_power_w) > 0, r_dis, r_chg)
    if symbolic:
        import casadi

        disc = 1.0 - 4.0 * r * net_power_w / v2
        # Guarded for the NLP: only iterates at absurd powers come near it.
        disc = casadi.fmax(disc, 1e-3)
        return 2.0 * net_power_w / (1.0 + _sqrt(disc))
    # (4 R / V^2) first: no overflow for any finite demand.
    disc = np.maximum(1.0 - (4.0 * r / v2) * net_power_w, 0.0)
    with np.errstate(over="ignore"):
        return net_power_w * (2.0 / (1.0 + np.sqrt(disc)))


def air_density(temperature_c, altitude_m):
    """Dry-air density from temperature and altitude (ISA pressure), kg/m3."""
    pressure_pa = 101325.0 * (1.0 - 2.25577e-5 * np.asarray(altitude_m, dtype=float)) ** 5.25588
    return pressure_pa / (287.05 * (np.asarray(temperature_c, dtype=float) + 273.15))
