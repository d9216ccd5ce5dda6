"""The closed-form travel-time policies (38)-(43) and the check that says when they apply.

With the energy constraint inactive, the costate of the energy vanishes (eq. 35, 41) and
the minimum-time control is bang-bang:

- (38)-(40): ``a = a_max`` throughout, ``T* = sqrt(2 S / a_max)``, when the speed it ends
  at, ``a_max T*``, does not exceed ``v_max`` (or there is no speed limit);
- (42)-(43): ``a = a_max`` until ``v = v_max`` at ``t = v_max / a_max``, then ``a = 0``,
  ``T* = S / v_max + v_max / (2 a_max)``, otherwise.

Under either, ``a >= 0`` so ``P > 0`` (eq. 2, 27) and ``e`` decreases monotonically: the
policy applies exactly when its final energy ``e(T*)`` is not negative (section IV.B).
That energy is computed here by the exact interval step, never from a printed formula.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass

from ._model import EVPCMVehicle, interval_step
from ._simulate import PiecewiseLinearControl
from ._solution import EVPCMSolution

__all__ = ["ClosedFormCheck", "closed_form_check", "solve_time_closed_form"]


@dataclass(frozen=True)
class ClosedFormCheck:
    policy: str
    """'38' (full acceleration throughout) or '42' (full acceleration, then v_max)."""
    final_time_s: float
    switch_time_s: float
    """End of the a_max arc (= T* under policy 38)."""
    final_energy_j: float
    """e(T*) under the policy; the policy applies iff it is >= 0."""
    final_speed_ms: float
    applies: bool
    reason: str
    control: PiecewiseLinearControl


def closed_form_check(vehicle: EVPCMVehicle, distance_m: float, e0_j: float,
                      vmax_ms: float | None = None) -> ClosedFormCheck:
    """Which of (38) / (42) the speed limit selects, and whether the battery allows it."""
    a_max = vehicle.a_max
    t_40 = math.sqrt(2.0 * distance_m / a_max)  # eq. 40
    if vmax_ms is None or a_max * t_40 <= vmax_ms:
        policy, t_switch, t_final = "38", t_40, t_40
        durations, accel = [t_40], [a_max]
    else:
        policy = "42"
        t_switch = vmax_ms / a_max
        t_final = distance_m / vmax_ms + vmax_ms / (2.0 * a_max)  # eq. 43
        durations, accel = [t_switch, t_final - t_switch], [a_max, 0.0]
    x, v, used = 0.0, 0.0, 0.0
    for h, a in zip(durations, accel):
        x, v, e = interval_step(x, v, a, a, h, vehicle)
        used += e
    e_final = e0_j - used
    applies = e_final >= 0.0
    limit = "no speed limit" if vmax_ms is None else f"v_max = {vmax_ms:g} m/s"
    if policy == "38":
        why = f"a_max T* = {a_max * t_40:.4g} m/s does not exceed the limit ({limit})"
    else:
        why = f"a_max T*(40) = {a_max * t_40:.4g} m/s exceeds {limit}"
    reason = (f"policy ({policy}): {why}; e(T*) = {e_final:.6g} J "
              + ("is not negative, so the energy constraint is inactive and the policy is optimal" if applies else
                 "is negative: the energy constraint binds and the policy does not apply"))
    return ClosedFormCheck(policy=policy, final_time_s=t_final, switch_time_s=t_switch, final_energy_j=e_final,
                           final_speed_ms=v, applies=applies, reason=reason,
                           control=PiecewiseLinearControl.concatenate(durations, accel, accel))


def solve_time_closed_form(vehicle: EVPCMVehicle, distance_m: float, e0_j: float,
                           vmax_ms: float | None = None) -> tuple[EVPCMSolution, ClosedFormCheck]:
    """The closed-form solution (status 'optimal' only where it applies, else
    'not_applicable') with the check that decided it."""
    t0 = time.perf_counter()
    chk = closed_form_check(vehicle, distance_m, e0_j, vmax_ms)
    wall = time.perf_counter() - t0
    cruise = vmax_ms if chk.policy == "42" else None
    sol = EVPCMSolution(
        problem="time", method="closed-form", status="optimal" if chk.applies else "not_applicable", e0_j=e0_j,
        distance_m=distance_m, vmax_ms=vmax_ms, final_time_s=chk.final_time_s, final_energy_j=chk.final_energy_j,
        final_speed_ms=chk.final_speed_ms, peak_speed_ms=chk.final_speed_ms, cruise_speed_ms=cruise,
        solve_time_s=wall, control=chk.control,
        details={"policy": chk.policy, "switch_time_s": chk.switch_time_s, "applies": chk.applies,
                 "reason": chk.reason})
    return sol, chk
