"""The equations of one segment of the NLP (MODEL.md sections 2-7; equation numbers are
the seed paper's), for CasADi symbols (one segment, the NLP's constraints) and NumPy
arrays (all segments at once: rollouts, reports, checks) alike.

Per segment ``k`` (length ``h``, from node ``k`` to ``k+1``; node states ``x = (t, E, SoC,
eps_lo, eps_hi)`` scaled, controls ``u = (a+, a-, F_drag)``):

- speeds: ``v = sqrt(2 E)``, the segment's mean ``vbar``, its time ``dt = h / vbar``;
- the battery (eq. 6, 15c): the motor's power and the array's, charged at three grade
  points for the hills the mean slope hides (:func:`battery_power`);
- leaving node k (:func:`departure`) and arriving at node k+1 (:func:`arrival`): the
  overnight charge, curtailment by a full pack (a softplus), the SoC the bounds see;
- the drag (eq. 8, :func:`drag_square`);
- the residuals, in the order of :data:`ROWS` (bounds: :func:`segment_bounds`).
"""

from __future__ import annotations

from dataclasses import dataclass
from types import SimpleNamespace
from typing import Any

import casadi as ca
import numpy as np

from strategist.config import CorrectionConfig, VehicleConfig
from strategist.model.smooth import softplus
from strategist.model.vehicle import (
    REGEN_CAP_SMOOTHING_W,
    aero_drag_coefficient,
    auxiliary_power_w,
    battery_internal_power,
    crosswind_share,
    grade_and_rolling_accel,
    has_motor_tables,
    motor_loss_power,
    propulsion_power,
    usable_energy_j,
    yaw_angle_rad,
)

__all__ = ["SegmentContext", "SegmentQuantities", "segment_equations", "segment_bounds", "ROWS", "ROW",
           "N_SEG_G", "NX", "NU", "T_SCALE", "E_SCALE", "F_SCALE", "V_REF", "CORRECTION_FIELDS", "correction_values",
           "correction_of", "battery"]

# Scales: decision variables are O(1).
T_SCALE = 3600.0  # race clock in hours
E_SCALE = 100.0  # kinetic energy per unit mass in hJ/kg
F_SCALE = 100.0  # drag in hN
V_REF = 20.0  # m/s, scales the clock equation
NX, NU = 5, 3  # node states, segment controls
BATTERY_SWITCH_W = 50.0  # width of the smooth R_dis / R_chg switch
ROWS = ("clock", "kinetic", "charge", "drag", "drag_bound", "peak_power", "soc_min", "soc_max")
"""The constraints of a segment, in order: eq. 15a, 15b, 15c, 8a (an equality), 8b, the
motor's peak power, eq. 13's minimum on arrival at node k+1 (or at a camp before it) and
its maximum on leaving node k."""
ROW = {name: i for i, name in enumerate(ROWS)}
N_SEG_G = len(ROWS)

# Three-point rule (exact to the fourth moment of a normal law) for the slope spread
# inside a segment: offsets in standard deviations and their weights.
GRADE_NODES = (-np.sqrt(3.0), 0.0, np.sqrt(3.0))
GRADE_WEIGHTS = (1.0 / 6.0, 2.0 / 3.0, 1.0 / 6.0)
TRACTION_SPLIT_M_S2 = 0.005  # width of the smooth drive/regen split at the grade points

CORRECTION_FIELDS = ("drag_scale", "rolling_scale", "rolling_per_kmh_delta", "auxiliary_power_delta_w", "energy_scale",
                     "resistance_scale")
"""The car's corrections the NLP takes as parameters (the array's is in the sun's gain)."""


def correction_values(correction: CorrectionConfig) -> tuple[float, ...]:
    """A correction as the NLP's parameters (:data:`CORRECTION_FIELDS`)."""
    return tuple(float(getattr(correction, name)) for name in CORRECTION_FIELDS)


def correction_of(values) -> SimpleNamespace:
    """The NLP's correction parameters (numbers or symbols) as the physics takes them."""
    return SimpleNamespace(**dict(zip(CORRECTION_FIELDS, values)))


def battery(p_net, vehicle: VehicleConfig, soc=None, correction=None):
    """Battery root of eq. 6 with the smooth R_dis/R_chg switch the NLP needs (R and V_oc
    at ``soc`` where the car has a battery table; None: at its reference SoC)."""
    return battery_internal_power(p_net, vehicle, switch_w=BATTERY_SWITCH_W, soc=soc, correction=correction)


@dataclass(frozen=True)
class SegmentContext:
    """What a segment's equations read besides its own variables: its numbers (the NLP's
    parameters) and its tables' outputs (symbols or arrays over all segments).

    ``grade_std``: the slope's spread inside the segment (the battery sees the hills'
    power swings, and its losses are convex in power); ``dur``: the stop time at node k,
    s; ``jump``: SoC added at node k (stop charge, standing start); ``y0``, ``y1``: the
    tables' outputs at the departure and arrival clocks (indexed by ``outputs``);
    ``cap``: the SoC above which a full pack spills on leaving node k (on arrival:
    soc_max); ``spill_width``: the spill's smoothing, SoC; ``camp_step``: 1 puts the
    overnight charge at the camp in the bounds (near-steps), 0 smooths it; ``camp_min``:
    with the night smoothed, 1 holds the minimum at a camp inside the segment too;
    ``corr``: the car's corrections (:func:`correction_of`; None: the vehicle's own)."""

    vehicle: VehicleConfig
    outputs: dict[str, int]
    h: Any
    slope: Any
    grade_std: Any
    dur: Any
    jump: Any
    y0: Any
    y1: Any
    camp_step: Any
    cap: Any
    spill_width: float
    lib: Any
    camp_min: Any = 0.0
    corr: Any = None

    def rate(self, name: str, dt):
        """The table output ``name`` accumulated over the segment, divided by ``dt``."""
        i = self.outputs[name]
        return (self.y1[i] - self.y0[i]) / dt

    def delta(self, name: str):
        i = self.outputs[name]
        return self.y1[i] - self.y0[i]


@dataclass(frozen=True)
class SegmentQuantities:
    """The physical quantities of a segment's equations (SI, SoC; drag in N)."""

    v0: Any
    v1: Any
    vbar: Any
    dt: Any
    t_dep: Any
    """Race clock on leaving node k (after its stop), s."""
    p_solar: Any
    p_motor: Any
    p_batt: Any
    d_soc: Any
    """SoC the segment adds (charge less drain, the night's ramp in it)."""
    d_night: Any
    """Overnight energy the ramp releases in the segment, J."""
    q_dep: Any
    """SoC on leaving node k (after its stop charge and spill)."""
    soc_arr: Any
    soc_arr_hi: Any
    spill: Any
    spill_dep: Any
    spill_arr: Any
    lead_dep: Any
    arrival_lead: Any
    after_drain: Any
    drag_sq: Any
    """Drag of eq. 8, N."""
    wind: Any
    mean_v: Any
    rho: Any
    night0: Any
    night1: Any


def speeds(xk, xk1, h, lib):
    """(v0, v1, vbar, dt): the node speeds, the segment's mean and its time (exact for a
    constant acceleration)."""
    sqrt = ca.sqrt if lib is ca else np.sqrt  # a node's kinetic energy may be a number in an SX graph
    v0, v1 = sqrt(2.0 * E_SCALE * xk[1]), sqrt(2.0 * E_SCALE * xk1[1])
    vbar = 0.5 * (v0 + v1)
    return v0, v1, vbar, h / vbar


def departure(c: SegmentContext, q0, e_pack):
    """(lag, lead, spill, SoC) on leaving node k. The overnight energy the car has but the
    ramp has not released (near-step minus ramp) is counted late for the minimum and
    early for the maximum, so both bounds are safe; a full pack spills what it cannot
    take (the SoC it has on leaving, with the overnight charge it holds, above the cap:
    soc_max, or a higher measured start)."""
    io = c.outputs
    lag = (c.y0[io["night_early"]] - c.y0[io["night"]]) / e_pack
    lead = c.camp_step * lag
    spill = softplus(q0 + c.jump + lead - c.cap, c.spill_width, c.lib)
    return lag, lead, spill, q0 + c.jump - spill


def battery_power(c: SegmentContext, vbar, ap, am, p_solar, q_dep):
    """(motor power, battery internal power), W: eq. 6 at the segment's mean speed,
    charged at three grade points for the hills the mean slope hides. At each point the
    net force is driven through the motor while it pulls and regenerated once it brakes
    (a smooth split), so a small hill that only eases the motor is not charged regen's
    losses (with mu_e = 0.9, mu_r = 0.8 that overcharged a surveyed route by 0.07 SoC over
    1700 km); with mu_e = mu_r = 1 the swing is the plain m g v sigma z. A battery table
    reads R and V_oc at the SoC on leaving the node."""
    veh, lib = c.vehicle, c.lib
    p_motor = (propulsion_power(vbar, ap, am, veh, REGEN_CAP_SMOOTHING_W) + motor_loss_power(ap, am, veh)
               + auxiliary_power_w(veh, c.corr))
    p_batt = 0.0
    a_net = ap + am
    traction = lambda a: softplus(a, TRACTION_SPLIT_M_S2, lib)  # noqa: E731 (a smooth max(a, 0))
    lossless = veh.motor.efficiency == 1.0 and veh.motor.regen_efficiency == 1.0 and not has_motor_tables(veh)
    for z, w in zip(GRADE_NODES, GRADE_WEIGHTS):
        a_z = a_net + z * veh.body.gravity_m_s2 * c.grade_std
        if lossless:  # the same, written so IPOPT sees no split at all
            scale = 1.0 / veh.motor.efficiency if z > 0 else veh.motor.regen_efficiency
            swing = z * scale * (veh.body.mass_kg * veh.body.gravity_m_s2 * vbar * c.grade_std)
        else:
            swing = (propulsion_power(vbar, traction(a_z), a_z - traction(a_z), veh, REGEN_CAP_SMOOTHING_W)
                     - propulsion_power(vbar, traction(a_net), a_net - traction(a_net), veh, REGEN_CAP_SMOOTHING_W))
        p_batt = p_batt + w * battery(p_motor - p_solar + swing, veh, q_dep, c.corr)
    return p_motor, p_batt


@dataclass(frozen=True)
class _Arrival:
    d_night: Any
    d_soc: Any
    spill_arr: Any
    spill: Any
    soc_arr: Any
    soc_arr_hi: Any
    soc_min_point: Any
    arrival_lead: Any
    after_drain: Any


def arrival(c: SegmentContext, q1, q_dep, spill_dep, p_batt, dt, e_pack) -> _Arrival:
    """The segment's charge and what the bounds see on arriving at node k+1.

    The ramp's overnight energy is made the camp's own by the next-row correction
    (tables.night_next; with the bounds' near-steps, camp_step 1). Where a camp inside the
    segment filled the pack, it spills at the camp: the drive after the camp (share
    ``after`` of the segment) comes out of a full pack, not out of the surplus (the cap is
    checked as if at the camp). The night is seen on the centred step here (where the
    camp is), not early: counted early on arriving at a node just before the camp, the
    spill was out of the pack before the segment that holds the camp, whose minimum then
    took the whole night back from a pack short of the spill (a false dip of 0.21 SoC,
    late October); counted late, the drive from the camp to a node inside the late step
    came out of the surplus. The SoC the car has on arrival counts the night late: a node
    just after the camp has only part of it, so it sees the part of the spill that part
    makes."""
    io, y1, lib, soc_max = c.outputs, c.y1, c.lib, c.vehicle.battery.soc_max
    d_night = c.delta("night") + c.camp_step * y1[io["night_next"]]
    d_soc = (-p_batt * dt + d_night) / e_pack
    lag_arr = (y1[io["night_late"]] - y1[io["night"]] - y1[io["night_next"]]) / e_pack
    after_share = c.rate("time_after_nights", dt) - c.y0[io["nights_begun"]]
    after = c.camp_step * after_share
    drain = p_batt * dt / e_pack
    lag_camp_arr = (y1[io["night_centred"]] - y1[io["night"]] - y1[io["night_next"]]) / e_pack
    spill_arr = softplus(q_dep + d_soc + c.camp_step * lag_camp_arr + after * drain - soc_max, c.spill_width, lib)
    spill = spill_dep + spill_arr
    spill_late = softplus(q_dep + d_soc + c.camp_step * lag_arr + after * drain - soc_max, c.spill_width, lib)
    soc_arr = q1 + spill_arr - spill_late + c.camp_step * lag_arr
    lead_arr = (y1[io["night_early"]] - y1[io["night"]] - y1[io["night_next"]]) / e_pack
    soc_min_point = _soc_min_point(c, q1, q_dep, d_night, after_share, drain, lag_camp_arr, spill, soc_arr + spill_late,
                                   e_pack)
    return _Arrival(d_night=d_night, d_soc=d_soc, spill_arr=spill_arr, spill=spill, soc_arr=soc_arr,
                    soc_arr_hi=q1 + c.camp_step * lead_arr, soc_min_point=soc_min_point,
                    arrival_lead=c.camp_step * lag_camp_arr + after * drain, after_drain=after * drain)


def _soc_min_point(c: SegmentContext, q1, q_dep, d_night, after_share, drain, lag_camp_arr, spill, arrived, e_pack):
    """Where eq. 13's minimum holds: *at* a camp inside the segment, before the night's
    charge (the arrival already has it). That is the arrival's SoC (on the centred step)
    taken back to the camp: less the night's charge the segment received there, plus the
    spills on the way (the departure's too: the early view's share of this night spills
    there), plus the drive after the camp; the SoC on leaving before any spill, less the
    drive to the camp; where no camp falls inside, the arrival's SoC (the spills add only
    where the pack is full). With the night smoothed (stage one) the arrival's, or
    (``camp_min``, the middle stage) at the camp too, the ramp's share counted only where
    no camp falls inside: held at the camp from the start, IPOPT wandered on plans that
    cannot keep the minimum (1000 iterations instead of an infeasibility); not held before
    stage two, it stalled there with slack."""
    io = c.outputs
    in_camp = c.y1[io["nights_begun"]] - c.y0[io["nights_begun"]]
    smoothed = q_dep - (1.0 - after_share) * drain + (1.0 - in_camp) * d_night / e_pack
    at_camp = q1 + lag_camp_arr + spill - c.delta("night_centred") / e_pack + after_share * drain
    return c.camp_step * at_camp + (1.0 - c.camp_step) * ((1.0 - c.camp_min) * arrived + c.camp_min * smoothed)


def drag_square(c: SegmentContext, v0, v1, vbar, wind, rho, dt):
    """(drag of eq. 8a in hN, distance-mean speed): the mean of ``v_rel^2`` over the
    segment's distance with E linear in s (v^2 = 2E): a speed that changes inside a
    segment costs more drag than its mean speed says, which also leaves the NLP no free
    zig-zag between node speeds. With a yaw table the drag area is by the apparent wind's
    yaw at the mean speed, and with ``yaw_reference = "apparent"`` the crosswind's
    dynamic pressure adds (:func:`strategist.model.vehicle.drag_force`)."""
    veh = c.vehicle
    aw = veh.body.wind_altitude_coefficient * wind
    mean_v2 = 0.5 * (v0 * v0 + v1 * v1)
    mean_v = (2.0 / 3.0) * (v0 * v0 + v0 * v1 + v1 * v1) / (v0 + v1)
    if veh.body.yaw_table is None:
        return aero_drag_coefficient(veh, rho, correction=c.corr) * (mean_v2 - 2.0 * aw * mean_v + aw * aw) / F_SCALE, \
            mean_v
    cross = c.rate("crosswind", dt) if "crosswind" in c.outputs else 0.0 * dt
    yaw = yaw_angle_rad(vbar, wind, cross, veh)
    awc = veh.body.wind_altitude_coefficient * cross
    drag = aero_drag_coefficient(veh, rho, yaw, c.corr) * (mean_v2 - 2.0 * aw * mean_v + aw * aw
                                                         + crosswind_share(veh) * awc * awc) / F_SCALE
    return drag, mean_v


def segment_equations(c: SegmentContext, xk, uk, xk1) -> tuple[list, SegmentQuantities]:
    """The residuals of one segment (SX scalars) or of all segments (NumPy arrays), in the
    order of :data:`ROWS`, and its physical quantities. ``xk``, ``xk1``: node states at
    both ends (scaled); ``uk``: controls (a+, a-, F_drag scaled)."""
    veh = c.vehicle
    t0, e0, q0, _, eps_hi0 = (xk[i] for i in range(NX))
    t1, e1, q1, eps_lo1, _ = (xk1[i] for i in range(NX))
    ap, am, fd = (uk[i] for i in range(NU))
    v0, v1, vbar, dt = speeds(xk, xk1, c.h, c.lib)
    t_dep = T_SCALE * t0 + c.dur
    wind = c.rate("wind", dt) if "wind" in c.outputs else 0.0 * dt
    rho = c.rate("density", dt) if "density" in c.outputs else veh.body.air_density_kg_m3 + 0.0 * dt
    p_solar = c.rate("solar", dt)
    e_pack = usable_energy_j(veh, c.corr)
    _, lead_dep, spill_dep, q_dep = departure(c, q0, e_pack)
    p_motor, p_batt = battery_power(c, vbar, ap, am, p_solar, q_dep)
    arr = arrival(c, q1, q_dep, spill_dep, p_batt, dt, e_pack)
    drag_sq, mean_v = drag_square(c, v0, v1, vbar, wind, rho, dt)
    m = veh.body.mass_kg
    residuals = [
        (T_SCALE * t1 - t_dep) * V_REF / c.h - V_REF / vbar,  # eq. 15a, O(1)
        10.0 * ((e1 - e0) * E_SCALE / c.h  # eq. 15b
                - (ap + am - F_SCALE * fd / m - grade_and_rolling_accel(c.slope, veh, mean_v, c.corr))),
        (q1 - q_dep - arr.d_soc + arr.spill_arr) * 1e5 / c.h,  # eq. 15c with 6, SoC per 100 km
        fd - drag_sq,  # eq. 8a, an equality (module docstring of strategist.nlp.ocp)
        fd + drag_sq,  # eq. 8b
        m * ap * vbar / veh.motor.peak_power_w,  # motor peak power
        arr.soc_min_point + eps_lo1,  # eq. 13, minimum, on arrival at node k+1 (or at the camp before it)
        q_dep + lead_dep - eps_hi0,  # eq. 13, maximum, on leaving node k (kept by the spill)
    ]
    io = c.outputs
    quantities = SegmentQuantities(
        v0=v0, v1=v1, vbar=vbar, dt=dt, t_dep=t_dep, p_solar=p_solar, p_motor=p_motor, p_batt=p_batt, d_soc=arr.d_soc,
        d_night=arr.d_night, q_dep=q_dep, soc_arr=arr.soc_arr, soc_arr_hi=arr.soc_arr_hi, spill=arr.spill,
        spill_dep=spill_dep, spill_arr=arr.spill_arr, lead_dep=lead_dep, arrival_lead=arr.arrival_lead,
        after_drain=arr.after_drain, drag_sq=drag_sq * F_SCALE, wind=wind, mean_v=mean_v, rho=rho,
        night0=c.y0[io["night"]], night1=c.y1[io["night"]])
    return residuals, quantities


def segment_bounds(vehicle: VehicleConfig) -> tuple[list[float], list[float]]:
    """(lower, upper) bounds of a segment's residuals, in the order of :data:`ROWS`."""
    bat = vehicle.battery
    bounds = {"clock": (0.0, 0.0), "kinetic": (0.0, 0.0), "charge": (0.0, 0.0), "drag": (0.0, 0.0),
              "drag_bound": (0.0, np.inf), "peak_power": (-np.inf, 1.0), "soc_min": (bat.soc_min, np.inf),
              "soc_max": (-np.inf, bat.soc_max)}
    return [bounds[r][0] for r in ROWS], [bounds[r][1] for r in ROWS]

