"""One entry point per problem: validate the inputs, solve by a method, check forward."""

from __future__ import annotations

import math
from dataclasses import replace

from ..errors import InputError
from ._closed_form import solve_time_closed_form
from ._model import E0_MAX_J, E0_MIN_J, EVPCMVehicle, check_value
from ._ocp import solve_range_ocp, solve_time_ocp
from ._parametric import solve_range_parametric, solve_time_parametric
from ._solution import EVPCMSolution, with_forward_check

__all__ = ["solve_range", "solve_time", "RANGE_METHODS", "TIME_METHODS", "FORWARD_TOLERANCE"]

RANGE_METHODS = ("ocp", "parametric")
TIME_METHODS = ("ocp", "parametric", "closed-form")
DISTANCE_MIN_M, DISTANCE_MAX_M = 0.1, 1e6
VMAX_MAX_MS = 1000.0
FORWARD_TOLERANCE = 1e-6
"""Largest relative disagreement between a solution's end point and the forward
simulation of its control (distance, and energy relative to E0) before it is flagged."""


def check_energy(e0_j, field: str = "e0_j") -> float:
    return check_value(e0_j, field, lo=E0_MIN_J, hi=E0_MAX_J, unit="J")


def check_time_inputs(distance_m, e0_j, vmax_ms, labels: dict[str, str] | None = None):
    """Validated (S, E0, v_max); an infinite v_max means no speed limit (None). Errors
    name the field by ``labels`` (e.g. the CLI's flags) or by the parameter."""
    lab = {"distance_m": "distance_m", "e0_j": "e0_j", "vmax_ms": "vmax_ms", **(labels or {})}
    s = check_value(distance_m, lab["distance_m"], lo=DISTANCE_MIN_M, hi=DISTANCE_MAX_M, unit="m")
    e0 = check_energy(e0_j, lab["e0_j"])
    if vmax_ms is None:
        return s, e0, None
    v = check_value(vmax_ms, lab["vmax_ms"], hi=VMAX_MAX_MS, allow_inf=True, unit="m/s")
    if v <= 0:
        raise InputError(f"{v:g} m/s: the speed limit must be positive", field=lab["vmax_ms"])
    return s, e0, None if math.isinf(v) else v


def _checked(sol: EVPCMSolution, vehicle: EVPCMVehicle) -> EVPCMSolution:
    """Attach the forward simulation; a solution it contradicts is 'check_failed'."""
    sol = with_forward_check(sol, vehicle)
    f, err = sol.forward, sol.forward_errors()
    assert f is not None  # (with_forward_check sets it)
    bad = (abs(err["distance_error_m"]) > FORWARD_TOLERANCE * max(sol.distance_m, 1.0)
           or abs(err["energy_error_j"]) > FORWARD_TOLERANCE * sol.e0_j
           or f.min_energy_j < -FORWARD_TOLERANCE * sol.e0_j
           or f.min_speed_ms < -FORWARD_TOLERANCE * max(sol.peak_speed_ms, 1.0))
    if sol.vmax_ms is not None:
        bad = bad or f.max_speed_ms > sol.vmax_ms * (1.0 + FORWARD_TOLERANCE)
    return replace(sol, status="check_failed") if bad and sol.status == "optimal" else sol


def solve_range(vehicle: EVPCMVehicle, e0_j: float | None = None, method: str = "ocp", *,
                check: bool = True, labels: dict[str, str] | None = None) -> EVPCMSolution:
    """The range problem (3)-(10) on ``e0_j`` (default: the vehicle's E0) by ``method``
    ('ocp' or 'parametric'), checked by forward simulation unless ``check`` is False.
    Input errors name the field by ``labels`` (e.g. ``{"e0_j": "--e0-j"}``)."""
    lab = {"e0_j": "e0_j", "method": "method", **(labels or {})}
    e0 = check_energy(vehicle.battery.initial_energy_j if e0_j is None else e0_j, lab["e0_j"])
    if method not in RANGE_METHODS:
        raise InputError(f"unknown method {method!r} (choose from {', '.join(RANGE_METHODS)})", field=lab["method"])
    sol = solve_range_ocp(vehicle, e0) if method == "ocp" else solve_range_parametric(vehicle, e0)
    return _checked(sol, vehicle) if check else sol


def solve_time(vehicle: EVPCMVehicle, distance_m: float, e0_j: float, vmax_ms: float | None = None,
               method: str = "ocp", *, check: bool = True, labels: dict[str, str] | None = None) -> EVPCMSolution:
    """The travel-time problem (24)-(31) by ``method`` ('ocp', 'parametric' or
    'closed-form'; the closed form raises InputError where it does not apply);
    ``vmax_ms`` None or inf: no speed limit."""
    lab = {"method": "method", **(labels or {})}
    s, e0, vmax = check_time_inputs(distance_m, e0_j, vmax_ms, labels)
    if method not in TIME_METHODS:
        raise InputError(f"unknown method {method!r} (choose from {', '.join(TIME_METHODS)})", field=lab["method"])
    if method == "ocp":
        sol = solve_time_ocp(vehicle, s, e0, vmax)
    elif method == "parametric":
        sol = solve_time_parametric(vehicle, s, e0, vmax)
    else:
        sol, chk = solve_time_closed_form(vehicle, s, e0, vmax)
        if not chk.applies:
            raise InputError(f"the closed form does not apply here: {chk.reason} (use ocp or parametric)",
                             field=lab["method"])
    return _checked(sol, vehicle) if check else sol
