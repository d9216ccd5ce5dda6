"""The answer every EVPCM method returns, and its JSON form."""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np

from ._model import EVPCMVehicle
from ._simulate import ForwardResult, PiecewiseLinearControl, forward_simulate

__all__ = ["EVPCMSolution", "with_forward_check"]


@dataclass(frozen=True)
class EVPCMSolution:
    """A solved range (eq. 3-10) or travel-time (eq. 24-31) problem.

    ``distance_m`` is the range x(T) for the range problem and the given S for the time
    problem; ``final_energy_j`` is e(T) as the method computed it; ``cruise_speed_ms`` is
    the speed of the constant-speed arc (None where there is none).
    """

    problem: str
    method: str
    status: str
    e0_j: float
    distance_m: float
    final_time_s: float
    final_energy_j: float
    final_speed_ms: float
    peak_speed_ms: float
    cruise_speed_ms: float | None
    solve_time_s: float
    control: PiecewiseLinearControl
    vmax_ms: float | None = None
    details: dict[str, Any] = field(default_factory=dict)
    forward: ForwardResult | None = None
    refinement: dict[str, Any] | None = None

    def forward_errors(self) -> dict[str, float]:
        """Forward simulation minus the method's own end point (distance, speed, energy)."""
        f = self.forward
        if f is None:
            return {}
        return {"distance_error_m": f.final_distance_m - self.distance_m,
                "speed_error_ms": f.final_speed_ms - self.final_speed_ms,
                "energy_error_j": f.final_energy_j - self.final_energy_j}

    def summary_json(self) -> dict[str, Any]:
        out = {
            "problem": self.problem, "method": self.method, "status": self.status, "e0_j": self.e0_j,
            "distance_m": self.distance_m, "vmax_ms": self.vmax_ms, "final_time_s": self.final_time_s,
            "final_energy_j": self.final_energy_j, "final_speed_ms": self.final_speed_ms,
            "peak_speed_ms": self.peak_speed_ms, "cruise_speed_ms": self.cruise_speed_ms,
            "solve_time_s": self.solve_time_s, "details": self.details,
        }
        if self.forward is not None:
            f = self.forward
            out["forward_check"] = {
                "integrator": "scipy DOP853, rtol 1e-11, restarted at every control break",
                "final_distance_m": f.final_distance_m, "final_speed_ms": f.final_speed_ms,
                "final_energy_j": f.final_energy_j, "min_energy_j": f.min_energy_j,
                "min_speed_ms": f.min_speed_ms, "max_speed_ms": f.max_speed_ms, **self.forward_errors(),
            }
        if self.refinement is not None:
            out["grid_refinement"] = self.refinement
        return _clean(out)


def with_forward_check(solution: EVPCMSolution, vehicle: EVPCMVehicle) -> EVPCMSolution:
    """The solution with the forward simulation of its control attached."""
    return replace(solution, forward=forward_simulate(solution.control, vehicle, solution.e0_j))


def _clean(v):
    if isinstance(v, dict):
        return {k: _clean(x) for k, x in v.items()}
    if isinstance(v, (list, tuple)):
        return [_clean(x) for x in v]
    if isinstance(v, (np.floating, float)):
        return float(v) if math.isfinite(float(v)) else None
    if isinstance(v, np.integer):
        return int(v)
    return v
