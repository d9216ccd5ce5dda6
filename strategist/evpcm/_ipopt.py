"""One way to call IPOPT for the EVPCM NLPs (all small, all scaled to O(1))."""

from __future__ import annotations

import time
from dataclasses import dataclass
from typing import Any

import casadi as ca
import numpy as np

from ..errors import InfeasibleError, SolverError

__all__ = ["NLPResult", "solve_nlp"]

IPOPT_OPTIONS = {
    "print_level": 0,
    "sb": "yes",
    "tol": 1e-10,
    "max_iter": 1000,
    "linear_solver": "mumps",
    "honor_original_bounds": "yes",
    "bound_relax_factor": 0.0,
    "mu_strategy": "adaptive",
}
_SOLVED = ("Solve_Succeeded", "Solved_To_Acceptable_Level")
_INFEASIBLE = ("Infeasible_Problem_Detected", "Restoration_Failed", "Not_Enough_Degrees_Of_Freedom")


@dataclass(frozen=True)
class NLPResult:
    x: np.ndarray
    lam_x: np.ndarray
    lam_g: np.ndarray
    f: float
    g: np.ndarray
    return_status: str
    iterations: int
    solve_time_s: float
    """Building the solver and solving, s."""


WARM_START_OPTIONS = {
    "warm_start_init_point": "yes",
    "mu_init": 1e-4,
    "warm_start_bound_push": 1e-6,
    "warm_start_bound_frac": 1e-6,
    "warm_start_slack_bound_push": 1e-6,
    "warm_start_mult_bound_push": 1e-6,
}


def solve_nlp(name: str, x, f, g, *, x0, lbx, ubx, lbg, ubg, what: str, lam_x0=None, lam_g0=None) -> NLPResult:
    """Solve ``min f(x) s.t. lbg <= g(x) <= ubg, lbx <= x <= ubx`` (SX expressions),
    warm-started (primal and multipliers) when ``lam_x0`` and ``lam_g0`` are given.

    Raises InfeasibleError (IPOPT found no feasible point; ``what`` names the problem)
    or SolverError (it stopped without an answer)."""
    t0 = time.perf_counter()
    warm = lam_x0 is not None and lam_g0 is not None
    ipopt: dict[str, Any] = {**IPOPT_OPTIONS, **(WARM_START_OPTIONS if warm else {})}
    solver = ca.nlpsol(name, "ipopt", {"x": x, "f": f, "g": g}, {"print_time": False, "ipopt": ipopt})
    args = dict(x0=x0, lbx=lbx, ubx=ubx, lbg=lbg, ubg=ubg)
    if warm:
        args.update(lam_x0=lam_x0, lam_g0=lam_g0)
    res = solver(**args)
    wall = time.perf_counter() - t0
    stats = solver.stats()
    status = stats.get("return_status", "unknown")
    out = NLPResult(x=np.asarray(res["x"]).ravel(), lam_x=np.asarray(res["lam_x"]).ravel(),
                    lam_g=np.asarray(res["lam_g"]).ravel(), f=float(res["f"]), g=np.asarray(res["g"]).ravel(),
                    return_status=status, iterations=int(stats.get("iter_count", -1)), solve_time_s=wall)
    if status in _SOLVED:
        return out
    if status in _INFEASIBLE:
        raise InfeasibleError(f"{what}: IPOPT found no feasible point ({status})")
    raise SolverError(f"{what}: IPOPT stopped without an answer ({status} after {out.iterations} iterations)")
