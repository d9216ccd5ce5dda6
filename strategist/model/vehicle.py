"""Vehicle physics (MODEL.md sections 5-6, eq. 2c, 4-6, 15 of the seed paper).

One physics for the NLP and the forward simulation: each function takes NumPy arrays or
CasADi expressions and returns the same kind, so the independent check tests the
discretisation, not a second copy of the equations.

A car's measured tables (docs/PLANNING.md, "Vehicle tables") enter here and only here, through the
smooth fits of :mod:`strategist.model.vehicle_tables`: C_r by speed, drag area by yaw,
the drive-loss map, regen efficiency by speed with its cap, R and V_oc by SoC. Without a
table every function is exactly the scalar model (the same expression, not a constant
table), so a car without tables plans as before.
"""

from __future__ import annotations

import numpy as np

from strategist.config import VehicleConfig
from strategist.model import vehicle_tables as vt
from strategist.model.smooth import is_symbolic, smooth_min, sqrt, tanh

__all__ = [
    "aero_drag_coefficient",
    "drag_area_m2",
    "max_drag_area_m2",
    "yaw_angle_rad",
    "drag_force",
    "rolling_coefficient",
    "grade_accel",
    "rolling_accel",
    "grade_and_rolling_accel",
    "has_motor_tables",
    "battery_parameters",
    "reference_soc",
    "propulsion_power",
    "motor_loss_power",
    "battery_internal_power",
    "max_battery_output_w",
    "BATTERY_OUTPUT_MARGIN",
    "air_density",
    "auxiliary_power_w",
    "usable_energy_j",
    "drive_power",
]


def _correction(vehicle: VehicleConfig, correction):
    """The correction in force: ``correction`` (the NLP passes its parameters, anything
    with CorrectionConfig's attributes) or the vehicle's own ``[correction]``."""
    return vehicle.correction if correction is None else correction


# ------------------------------------------------------------------------------- aero
def drag_area_m2(vehicle: VehicleConfig, yaw_rad=None, correction=None):
    """``c_D A_f``, m2: the yaw table's fit at ``yaw_rad`` (0 if None), else the scalars;
    times the correction's ``drag_scale``."""
    scale = _correction(vehicle, correction).drag_scale
    curve = vt.drag_area_curve(vehicle)
    if curve is None:
        return vehicle.body.drag_coefficient * vehicle.body.frontal_area_m2 * scale
    return curve(0.0 if yaw_rad is None else yaw_rad) * scale


def max_drag_area_m2(vehicle: VehicleConfig) -> float:
    """The largest drag area at any yaw (for bounds), m2 (uncorrected)."""
    curve = vt.drag_area_curve(vehicle)
    if curve is None:
        return vehicle.body.drag_coefficient * vehicle.body.frontal_area_m2
    return float(np.max(curve(np.linspace(0.0, curve.hi, 91))))


def aero_drag_coefficient(vehicle: VehicleConfig, air_density_kg_m3=None, yaw_rad=None, correction=None):
    """``0.5 rho c_D A_f`` of eq. 4, N/(m/s)^2 (with a yaw table: at ``yaw_rad``)."""
    rho = vehicle.body.air_density_kg_m3 if air_density_kg_m3 is None else air_density_kg_m3
    return 0.5 * rho * drag_area_m2(vehicle, yaw_rad, correction)


def yaw_angle_rad(speed_ms, wind_along_ms, wind_cross_ms, vehicle: VehicleConfig):
    """Yaw of the apparent wind, rad: ``atan2(a w_c, v - a w_t)`` (``a`` = alpha_w of
    eq. 5; signed, the drag-area fit is even in it)."""
    a = vehicle.body.wind_altitude_coefficient
    if is_symbolic(speed_ms) or is_symbolic(wind_cross_ms) or is_symbolic(wind_along_ms):
        import casadi

        return casadi.atan2(a * wind_cross_ms, speed_ms - a * wind_along_ms)
    return np.arctan2(a * np.asarray(wind_cross_ms), np.asarray(speed_ms) - a * np.asarray(wind_along_ms))


def crosswind_share(vehicle: VehicleConfig) -> float:
    """1 where the yaw table's drag area multiplies the apparent wind's dynamic pressure
    (crosswind included), 0 where it multiplies the head-on part only (and without a table)."""
    return 1.0 if vehicle.body.yaw_table is not None and vehicle.body.yaw_reference == "apparent" else 0.0


def drag_force(speed_ms, wind_along_ms, vehicle: VehicleConfig, air_density_kg_m3=None, wind_cross_ms=None,
               correction=None):
    """Signed aerodynamic drag along the track, eq. 4-5, N.

    ``v_rel = v - alpha_w * w_eff`` with ``w_eff`` the along-track wind (positive:
    tailwind). Positive drag opposes motion. NumPy only: the NLP uses eq. 8's square
    (``v_rel^2``, the same wherever the car is faster than the tailwind at its height)
    instead of the absolute value. With a yaw table the drag area is the fit's at the
    apparent wind's yaw (``wind_cross_ms``, the wind across the road; None: none), and
    with ``yaw_reference = "apparent"`` the crosswind's dynamic pressure adds.
    """
    v_rel = np.asarray(speed_ms) - vehicle.body.wind_altitude_coefficient * np.asarray(wind_along_ms)
    if vehicle.body.yaw_table is None:
        c = aero_drag_coefficient(vehicle, air_density_kg_m3, correction=correction)
        return c * v_rel * np.abs(v_rel)
    cross = 0.0 if wind_cross_ms is None else np.asarray(wind_cross_ms)
    yaw = yaw_angle_rad(speed_ms, wind_along_ms, cross, vehicle)
    c = aero_drag_coefficient(vehicle, air_density_kg_m3, yaw, correction)
    aw_c = vehicle.body.wind_altitude_coefficient * cross
    return c * (v_rel * np.abs(v_rel) + crosswind_share(vehicle) * aw_c * aw_c * np.sign(v_rel))


# ---------------------------------------------------------------------------- rolling
def rolling_coefficient(vehicle: VehicleConfig, speed_ms=None, correction=None):
    """C_r: ``rolling_resistance``, or by speed (``c0 + c1 v``, the tyre table at its
    pressure, or the speed table's fit), which needs ``speed_ms``; times the correction's
    ``rolling_scale``, plus its ``rolling_per_kmh_delta`` per km/h."""
    c = _correction(vehicle, correction)
    curve = vt.rolling_curve(vehicle)
    extra = c.rolling_per_kmh_delta
    if speed_ms is None:
        if curve is not None or is_symbolic(extra) or extra != 0.0:
            raise ValueError(f"vehicle {vehicle.name!r} has a speed-dependent rolling resistance: give the speed")
        return vehicle.body.rolling_resistance * c.rolling_scale
    base = vehicle.body.rolling_resistance if curve is None else curve(speed_ms)
    return base * c.rolling_scale + extra * 3.6 * speed_ms


def _cos_slope(slope):
    return 1.0 / sqrt(1.0 + slope * slope)


def grade_accel(slope, vehicle: VehicleConfig):
    """``g sin(theta)`` for a slope (rise/run), m/s2."""
    return vehicle.body.gravity_m_s2 * slope * _cos_slope(slope)


def rolling_accel(slope, vehicle: VehicleConfig, speed_ms=None, correction=None):
    """``C_r(v) g cos(theta)``, m/s2."""
    return rolling_coefficient(vehicle, speed_ms, correction) * vehicle.body.gravity_m_s2 * _cos_slope(slope)


def grade_and_rolling_accel(slope, vehicle: VehicleConfig, speed_ms=None, correction=None):
    """``g sin(theta) + C_r g cos(theta)`` of eq. 15b for a slope (rise/run), m/s2
    (``speed_ms`` for a speed-dependent C_r; for the NLP's segment the mean speed over
    its distance, exact for ``c0 + c1 v``)."""
    g = vehicle.body.gravity_m_s2
    cos_t = _cos_slope(slope)
    return g * slope * cos_t + rolling_coefficient(vehicle, speed_ms, correction) * g * cos_t


# ------------------------------------------------------------------------------ motor
def has_motor_tables(vehicle: VehicleConfig) -> bool:
    """Whether the drive map, the regen table or the regen cap is given."""
    mot = vehicle.motor
    return mot.map is not None or mot.regen_table is not None or mot.regen_max_power_w is not None


REGEN_CAP_SMOOTHING_W = 20.0
"""Width over which the NLP's regen cap is smoothed (the forward simulation's is exact)."""


def propulsion_power(speed_ms, accel_plus, accel_minus, vehicle: VehicleConfig, cap_smoothing_w: float = 0.0):
    """Electrical power of the motor, eq. 6 with Table 1's mu_e, mu_r, W.

    ``accel_plus >= 0`` is traction and ``accel_minus <= 0`` braking, both as force per
    unit mass (m/s2): ``P = m v (a+ / mu_e + a- * mu_r)``. With tables: drive
    ``F v + P_loss(F, v)`` (the map's loss fit, its no-load part drawn whenever the car
    moves), regen ``mu_r(v)`` (the regen table's fit) times the braking power, capped at
    ``regen_max_power_w`` (smoothed over ``cap_smoothing_w`` for the NLP, exact at 0).
    """
    m = vehicle.body.mass_kg
    mot = vehicle.motor
    if not has_motor_tables(vehicle):
        return m * speed_ms * (accel_plus / mot.efficiency + accel_minus * mot.regen_efficiency)
    fit, regen = vt.motor_loss_fit(vehicle), vt.regen_curve(vehicle)
    if fit is None:
        drive = m * speed_ms * accel_plus / mot.efficiency
    else:
        force = m * accel_plus
        drive = force * speed_ms + fit.load_dependent(force, speed_ms) + fit.no_load(speed_ms)
    eta_r = mot.regen_efficiency if regen is None else regen(speed_ms)
    back = -m * accel_minus * speed_ms * eta_r
    if mot.regen_max_power_w is not None:
        back = smooth_min(back, mot.regen_max_power_w, cap_smoothing_w)
    return drive - back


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


def max_battery_output_w(vehicle: VehicleConfig, margin: float = BATTERY_OUTPUT_MARGIN, correction=None) -> float:
    """Most terminal power the pack delivers, ``(1 - margin) V_oc^2 / (4 R_dis)``, W.

    ``V_oc^2 / (4 R_dis)`` is the top of eq. 6: there the terminal voltage is half
    ``V_oc``, the internal power twice the terminal one, and beyond it there is no root.
    A motor controller stops short of it (``margin``, 2 % by default: the internal power
    is then 1.75 times the terminal one); ``margin=0`` gives the theoretical maximum.
    Infinite for a pack without discharge resistance.
    """
    bat = vehicle.battery
    if bat.table is not None:  # by SoC: the least over the usable range
        soc = np.linspace(bat.soc_min, bat.soc_max, 81)
        r_dis, _, v_oc = battery_parameters(vehicle, soc, correction)
        r_dis = np.broadcast_to(r_dis, soc.shape)
        if np.all(r_dis <= 0):
            return float("inf")
        with np.errstate(divide="ignore"):
            return float(np.min((1.0 - margin) * np.broadcast_to(v_oc, soc.shape) ** 2 / (4.0 * r_dis)))
    r_dis = bat.resistance_discharge_ohm * _correction(vehicle, correction).resistance_scale
    if r_dis <= 0:
        return float("inf")
    return (1.0 - margin) * bat.open_circuit_voltage_v**2 / (4.0 * r_dis)


def reference_soc(vehicle: VehicleConfig) -> float:
    """The SoC at which SoC-dependent battery curves are read where the SoC is not
    followed (the parked array's charge in the NLP's tables and the forward
    simulation alike): the middle of the usable range."""
    return 0.5 * (vehicle.battery.soc_min + vehicle.battery.soc_max)


def battery_parameters(vehicle: VehicleConfig, soc=None, correction=None):
    """(R_dis, R_chg, V_oc) at ``soc`` (None: :func:`reference_soc`): the battery
    table's fits where it has them, else the scalars; the resistances times the
    correction's ``resistance_scale``."""
    bat = vehicle.battery
    k = _correction(vehicle, correction).resistance_scale
    if bat.table is None:
        return bat.resistance_discharge_ohm * k, bat.resistance_charge_ohm * k, bat.open_circuit_voltage_v
    s = reference_soc(vehicle) if soc is None else soc
    out = []
    for name, scalar in (("resistance_discharge_ohm", bat.resistance_discharge_ohm),
                         ("resistance_charge_ohm", bat.resistance_charge_ohm), ("ocv_v", bat.open_circuit_voltage_v)):
        curve = vt.battery_curve(vehicle, name)
        out.append(scalar if curve is None else curve(s))
    return out[0] * k, out[1] * k, out[2]


def usable_energy_j(vehicle: VehicleConfig, correction=None):
    """The pack's energy between SoC 0 and 1, J: ``battery.energy_j`` times the
    correction's ``energy_scale`` (a SoC is a share of this)."""
    return vehicle.battery.energy_j * _correction(vehicle, correction).energy_scale


def auxiliary_power_w(vehicle: VehicleConfig, correction=None):
    """The standing electrical load, W: ``motor.auxiliary_power_w`` plus the correction's
    ``auxiliary_power_delta_w``."""
    return vehicle.motor.auxiliary_power_w + _correction(vehicle, correction).auxiliary_power_delta_w


def battery_internal_power(net_power_w, vehicle: VehicleConfig, switch_w: float = 0.0, soc=None, correction=None):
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

    With a battery table R and V_oc are its fits at ``soc`` (the SoC at the start of the
    step or segment; None: :func:`reference_soc`).
    """
    r_dis, r_chg, v_oc = battery_parameters(vehicle, soc, correction)
    v2 = v_oc**2
    symbolic = is_symbolic(net_power_w)
    if not symbolic:
        net_power_w = np.asarray(net_power_w, dtype=float)
    if switch_w > 0:  # a logistic, written with tanh so it never overflows
        r = r_chg + (r_dis - r_chg) * 0.5 * (1.0 + tanh(0.5 * net_power_w / switch_w))
    else:
        r = np.where(np.asarray(net_power_w) > 0, r_dis, r_chg)
    if symbolic:
        import casadi

        disc = 1.0 - 4.0 * r * net_power_w / v2
        # Guarded for the NLP: only iterates at absurd powers come near it.
        disc = casadi.fmax(disc, 1e-3)
        return 2.0 * net_power_w / (1.0 + sqrt(disc))
    # (4 R / V^2) first: no overflow for any finite demand.
    disc = np.maximum(1.0 - (4.0 * r / v2) * net_power_w, 0.0)
    with np.errstate(over="ignore"):
        return net_power_w * (2.0 / (1.0 + np.sqrt(disc)))


def air_density(temperature_c, altitude_m):
    """Dry-air density from temperature and altitude (ISA pressure), kg/m3."""
    pressure_pa = 101325.0 * (1.0 - 2.25577e-5 * np.asarray(altitude_m, dtype=float)) ** 5.25588
    return pressure_pa / (287.05 * (np.asarray(temperature_c, dtype=float) + 273.15))


def drive_power(speed_ms, accel_ms2, slope, vehicle: VehicleConfig, *, wind_along_ms=0.0, air_density_kg_m3=None,
                wind_cross_ms=None, correction=None):
    """Electrical power of the motor and the standing load, W, and the traction per unit
    mass (m/s2), for steps driven at mean speed ``speed_ms`` with acceleration
    ``accel_ms2`` up ``slope`` (rise/run) in the along-track wind ``wind_along_ms``
    (NumPy arrays, broadcast together).

    The net force per unit mass is split into traction (through the motor, eq. 6) and
    braking (regenerated); C_r at the speed driven, the drag at the apparent wind's yaw
    where the car has a yaw table. The forward simulation's step and the estimator's
    model of a measured interval (:mod:`strategist.estimator.learning`).
    """
    speed = np.asarray(speed_ms, dtype=float)
    shape = np.broadcast_shapes(speed.shape, np.shape(accel_ms2), np.shape(slope), np.shape(wind_along_ms))
    full = lambda a: None if a is None else np.broadcast_to(np.asarray(a, dtype=float), shape)  # noqa: E731
    u, wind = full(speed), full(wind_along_ms)
    need = (full(accel_ms2) + drag_force(u, wind, vehicle, full(air_density_kg_m3), full(wind_cross_ms), correction)
            / vehicle.body.mass_kg + grade_and_rolling_accel(full(slope), vehicle, u, correction))
    ap, am = np.maximum(need, 0.0), np.minimum(need, 0.0)
    power = propulsion_power(u, ap, am, vehicle) + motor_loss_power(ap, am, vehicle) + auxiliary_power_w(vehicle,
                                                                                                          correction)
    return power, ap
