"""The parametric problems: range (19)-(23) and travel time (45)-(49).

Each replaces the optimal-control problem by the control structure the paper observed,
with three unknowns, solved by IPOPT. The energy integrals of eq. 22 and 48 are computed
here by the exact interval step (:func:`~strategist.evpcm._model.interval_step`: P(t)
of each phase is a polynomial, built from its coefficients and integrated term by term,
as CasADi expressions), never pasted from the paper's printed closed forms, which
contain typesetting errors. The distance of eq. 21 and 47 comes from the same step (the
tests check it against those formulas, and the energies against SciPy quadrature).

Both start from a guess found without IPOPT: for the range, the cruise phase is
eliminated (given v_cr and t1, the energy equation is linear in t2) and (v_cr, t1) are
scanned; for the travel time, the cruise speed of (45) without braking that spends
exactly E0 (a one-dimensional root), after the closed form (38)/(42) has been ruled out.
"""

from __future__ import annotations

import math
import time

import casadi as ca
import numpy as np

from ..errors import InfeasibleError
from ._closed_form import closed_form_check
from ._ipopt import solve_nlp
from ._model import EVPCMVehicle, battery_power_w, best_cruise_speed_ms, interval_step
from ._simulate import PiecewiseLinearControl
from ._solution import EVPCMSolution

__all__ = ["solve_range_parametric", "range_at_cruise_speed", "solve_time_parametric", "time_parametric_feasible"]


# ------------------------------------------------------------------------------ range
def _range_phases(A, t1, t2, vehicle: EVPCMVehicle):
    """Control (19) integrated: ``(x(T), v(T), energy used, Bernstein coefficients of the
    energy left in the braking ramp)`` with ``T = t1 + t2``. The ramps and the cruise
    draw power (P > 0 while a >= 0), so e >= 0 can only fail in the braking ramp."""
    x1, v1, e1 = interval_step(0.0, 0.0, A, 0.0, t1, vehicle)  # a = A (t1 - t) / t1
    x2, v2, e2 = interval_step(x1, v1, 0.0, 0.0, t2 - t1, vehicle)  # a = 0, v = v_cr
    x3, v3, e3, bern = interval_step(x2, v2, 0.0, -A, t1, vehicle, energy_bernstein=True)  # a = -A (t - t2) / t1
    return x3, v3, e1 + e2 + e3, [b - e1 - e2 for b in bern]


def _range_eliminated(v_cr, t1, e0_j: float, vehicle: EVPCMVehicle):
    """Range of (19) for given cruise speed and ramp time, the cruise time fixed by
    e(T) = 0 (eq. 22 is linear in t2): ``(x(T), A, t2)``; NaN where the ramps alone
    need more than E0 or the ramp acceleration exceeds the limits."""
    v_cr, t1 = np.broadcast_arrays(np.asarray(v_cr, dtype=float), np.asarray(t1, dtype=float))
    A = 2.0 * v_cr / t1
    x1, v1, e1 = interval_step(0.0, 0.0, A, 0.0, t1, vehicle)
    x3, _, e3 = interval_step(x1, v1, 0.0, -A, t1, vehicle)[:3]
    t2 = t1 + (e0_j - e1 - e3) / battery_power_w(0.0, v_cr, vehicle)
    x = x3 + v_cr * (t2 - t1)
    ok = (t2 >= t1) & (A <= _ramp_limit(vehicle))
    return np.where(ok, x, np.nan), A, t2


def _ramp_limit(vehicle: EVPCMVehicle) -> float:
    """A of (19) accelerates at A and brakes at -A: both within (10)."""
    return min(vehicle.a_max, -vehicle.a_min)


def range_at_cruise_speed(vehicle: EVPCMVehicle, e0_j: float, v_cr_ms: float) -> tuple[float, float]:
    """The best range of policy (19) with the cruise speed fixed (the curve of Fig. 3):
    ``(x(T) m, t1 s)``, maximised over t1 by a bounded search (SciPy, no IPOPT)."""
    from scipy.optimize import minimize_scalar

    t_ref = e0_j / battery_power_w(0.0, v_cr_ms, vehicle)

    def neg_x(u):
        x, _, _ = _range_eliminated(v_cr_ms, t_ref * math.exp(u), e0_j, vehicle)
        return -float(x) if np.isfinite(x) else 0.0

    res = minimize_scalar(neg_x, bounds=(math.log(1e-6), 0.0), method="bounded", options={"xatol": 1e-11})
    return -float(res.fun), t_ref * math.exp(res.x)


def _range_guess(vehicle: EVPCMVehicle, e0_j: float):
    v_star = best_cruise_speed_ms(vehicle)
    t_ref = e0_j / battery_power_w(0.0, v_star, vehicle)
    v_cr = v_star * np.geomspace(0.05, 1.5, 90)[:, None]
    t1 = t_ref * np.geomspace(1e-5, 1.0, 140)[None, :]
    x, A, t2 = _range_eliminated(v_cr, t1, e0_j, vehicle)
    if not np.any(np.isfinite(x)):
        raise InfeasibleError(f"E0 = {e0_j:g} J does not pay for any ramp of policy (19)")
    i = np.unravel_index(np.nanargmax(x), x.shape)
    return float(A[i]), float(np.broadcast_to(t1, x.shape)[i]), float(t2[i])


def solve_range_parametric(vehicle: EVPCMVehicle, e0_j: float | None = None) -> EVPCMSolution:
    """Maximise x(T) = A/6 (3 t1 t2 + t1^2) (eq. 21, 23) over (A, t1, t2) subject to
    e(T) = 0 (eq. 22), 0 < A <= min(a_max, -a_min), 0 < t1 <= t2."""
    e0 = vehicle.battery.initial_energy_j if e0_j is None else float(e0_j)
    t_start = time.perf_counter()
    A_g, t1_g, t2_g = _range_guess(vehicle, e0)
    x_g = float(_range_phases(A_g, t1_g, t2_g, vehicle)[0])
    # Unknowns (A, t1, t2 - t1), scaled by the guess: the order 0 < t1 <= t2 becomes bounds.
    d_g = max(t2_g - t1_g, 1e-3 * t1_g)
    z = ca.SX.sym("z", 3)
    A, t1, t2 = A_g * z[0], t1_g * z[1], t1_g * z[1] + d_g * z[2]
    x_T, _, used, bern = _range_phases(A, t1, t2, vehicle)
    e_in = [(e0 + b) / e0 for b in bern[1:-1]]  # e >= 0 inside the braking ramp (eq. 9)
    res = solve_nlp("evpcm_range_parametric", z, -x_T / x_g, ca.vertcat((used - e0) / e0, *e_in),
                    x0=[1.0, 1.0, (t2_g - t1_g) / d_g], lbx=[1e-9, 1e-9, 0.0],
                    ubx=[_ramp_limit(vehicle) / A_g, np.inf, np.inf], lbg=[0.0] * (1 + len(e_in)),
                    ubg=[0.0] + [np.inf] * len(e_in), what="parametric range problem (23)")
    A_s, t1_s, t2_s = A_g * res.x[0], t1_g * res.x[1], t1_g * res.x[1] + d_g * res.x[2]
    x, v, used = (float(q) for q in _range_phases(A_s, t1_s, t2_s, vehicle)[:3])
    v_cr = A_s * t1_s / 2.0
    control = PiecewiseLinearControl.concatenate([t1_s, t2_s - t1_s, t1_s], [A_s, 0.0, 0.0], [0.0, 0.0, -A_s])
    return EVPCMSolution(
        problem="range", method="parametric", status="optimal", e0_j=e0, distance_m=x, final_time_s=t1_s + t2_s,
        final_energy_j=e0 - used, final_speed_ms=v, peak_speed_ms=v_cr,
        cruise_speed_ms=v_cr if t2_s - t1_s > 1e-9 * t2_s else None,
        solve_time_s=time.perf_counter() - t_start, control=control,
        details={"equations": "(19)-(23)", "A_m_s2": A_s, "t1_s": t1_s, "t2_s": t2_s, "iterations": res.iterations,
                 "return_status": res.return_status})


# ------------------------------------------------------------------------------- time
def _time_phases(t1, t2, T, vehicle: EVPCMVehicle):
    """Control (45) integrated: ``(x(T), v(T), energy used by t2, energy used by T,
    Bernstein coefficients of the energy left in the braking phase)`` (P > 0 while
    a >= 0, so e >= 0 can only fail while braking, which may regenerate)."""
    a_max, a_min = vehicle.a_max, vehicle.a_min
    x1, v1, e1 = interval_step(0.0, 0.0, a_max, a_max, t1, vehicle)
    x2, v2, e2 = interval_step(x1, v1, 0.0, 0.0, t2 - t1, vehicle)
    x3, v3, e3, bern = interval_step(x2, v2, a_min, a_min, T - t2, vehicle, energy_bernstein=True)
    return x3, v3, e1 + e2, e1 + e2 + e3, [b - e1 - e2 for b in bern]


def _coast_free_energy(v_c: float, distance_m: float, vehicle: EVPCMVehicle) -> float:
    """Energy of (45) without braking (t2 = T) that covers S at cruise speed v_c."""
    t1 = v_c / vehicle.a_max
    T = distance_m / v_c + t1 / 2.0
    return float(_time_phases(t1, T, T, vehicle)[3])


def time_parametric_feasible(vehicle: EVPCMVehicle, distance_m: float, e0_j: float,
                             vmax_ms: float | None = None) -> tuple[bool, float]:
    """Whether (45) without braking covers S on E0 at some cruise speed, and the cruise
    speed of least energy (the guess of the search)."""
    from scipy.optimize import minimize_scalar

    v_hi = math.sqrt(2.0 * vehicle.a_max * distance_m)
    if vmax_ms is not None:
        v_hi = min(v_hi, vmax_ms)
    res = minimize_scalar(lambda u: _coast_free_energy(math.exp(u), distance_m, vehicle),
                          bounds=(math.log(v_hi * 1e-6), math.log(v_hi)), method="bounded", options={"xatol": 1e-10})
    return bool(res.fun <= e0_j), float(math.exp(res.x))


def _time_guess(vehicle: EVPCMVehicle, distance_m: float, e0_j: float, vmax_ms: float | None):
    """Phase times of (45) without braking that spend exactly E0 on S: ``(t1, t2, T)``."""
    from scipy.optimize import brentq

    ok, v_lo = time_parametric_feasible(vehicle, distance_m, e0_j, vmax_ms)
    if not ok:
        raise InfeasibleError(
            f"S = {distance_m:g} m is beyond policy (45) on E0 = {e0_j:g} J: full acceleration "
            f"at a_max = {vehicle.a_max:g} m/s2 costs more than the battery holds (the ocp method may reach it)")
    v_hi = min(math.sqrt(2.0 * vehicle.a_max * distance_m), vmax_ms or math.inf)  # (38)/(42) spend more than E0
    v_c = brentq(lambda v: _coast_free_energy(v, distance_m, vehicle) - e0_j, v_lo, v_hi, xtol=1e-12, rtol=1e-12)
    t1 = v_c / vehicle.a_max
    T = distance_m / v_c + t1 / 2.0
    return t1, T, T


def solve_time_parametric(vehicle: EVPCMVehicle, distance_m: float, e0_j: float,
                          vmax_ms: float | None = None) -> EVPCMSolution:
    """Minimise T over (t1, t2, T) of control (45) subject to x(T) = S (eq. 47), the energy
    condition (48) and 0 <= t1 <= t2 <= T, t1 <= v_max / a_max (eq. 49), as section IV.D
    does: first the closed form (42) (or 38); where it applies it is the solution; else
    (49) with e >= 0 (e(T) = 0 where energy binds; as an inequality, because braking at
    high speed may regenerate after e(t2) = 0) and v(T) >= 0 (eq. 30)."""
    t_start = time.perf_counter()
    chk = closed_form_check(vehicle, distance_m, e0_j, vmax_ms)
    if chk.applies:
        # Section IV.D: "if, under (42), e(T) > 0, then the optimal solution is (42)" (or
        # (38)); both are (45) with t2 = T.
        return _time_solution(vehicle, distance_m, e0_j, vmax_ms, chk.switch_time_s, chk.final_time_s,
                              chk.final_time_s, t_start, {"closed_form": chk.policy, "reason": chk.reason})
    t1_g, t2_g, T_g = _time_guess(vehicle, distance_m, e0_j, vmax_ms)
    v_ref = vehicle.a_max * t1_g
    # Unknowns: the phase durations (t1, t2 - t1, T - t2) / T_guess, so that the order
    # 0 <= t1 <= t2 <= T and t1 <= v_max / a_max are bounds, which IPOPT keeps exactly.
    z = ca.SX.sym("z", 3)
    t1, t2, T = T_g * z[0], T_g * (z[0] + z[1]), T_g * (z[0] + z[1] + z[2])
    x_T, v_T, used_t2, used_T, bern = _time_phases(t1, t2, T, vehicle)
    # x(T) = S (47); e >= 0 at t2, inside the braking phase and at T (48, 30); v(T) >= 0 (30).
    g = ca.vertcat((x_T - distance_m) / distance_m, (e0_j - used_t2) / e0_j,
                   *[(e0_j + b) / e0_j for b in bern[1:-1]], (e0_j - used_T) / e0_j, v_T / v_ref)
    n_g = g.numel()
    t1_max = np.inf if vmax_ms is None else vmax_ms / vehicle.a_max / T_g
    res = solve_nlp("evpcm_time_parametric", z, T / T_g, g,
                    x0=[t1_g / T_g, (t2_g - t1_g) / T_g, (T_g - t2_g) / T_g], lbx=[0.0, 0.0, 0.0],
                    ubx=[t1_max, np.inf, np.inf], lbg=[0.0] * n_g, ubg=[0.0] + [np.inf] * (n_g - 1),
                    what="parametric travel-time problem (49)")
    t1_s, t2_s, T_s = T_g * res.x[0], T_g * (res.x[0] + res.x[1]), T_g * float(np.sum(res.x))
    return _time_solution(vehicle, distance_m, e0_j, vmax_ms, t1_s, t2_s, T_s, t_start,
                          {"iterations": res.iterations, "return_status": res.return_status})


def _time_solution(vehicle, distance_m, e0_j, vmax_ms, t1_s, t2_s, T_s, t_start, extra) -> EVPCMSolution:
    x, v, _, used = (float(q) for q in _time_phases(t1_s, t2_s, T_s, vehicle)[:4])
    v_c = vehicle.a_max * t1_s
    durations = [t1_s, t2_s - t1_s, T_s - t2_s]
    accel = [vehicle.a_max, 0.0, vehicle.a_min]
    return EVPCMSolution(
        problem="time", method="parametric", status="optimal", e0_j=e0_j, distance_m=distance_m, vmax_ms=vmax_ms,
        final_time_s=T_s, final_energy_j=e0_j - used, final_speed_ms=v, peak_speed_ms=v_c,
        cruise_speed_ms=v_c if durations[1] > 1e-9 * T_s else None, solve_time_s=time.perf_counter() - t_start,
        control=PiecewiseLinearControl.concatenate(durations, accel, accel),
        details={"equations": "(45)-(49)", "t1_s": t1_s, "t2_s": t2_s, "T_s": T_s, "final_distance_m": x, **extra})
