"""The second seed: Wang & Cassandras, "Optimal Motion Control for Energy-aware Electric
Vehicles" (issue 3).

The EVPCM power model (eq. 2) and its two problems, each by up to three methods:

- range (eq. 3-10): :func:`solve_range` with ``method='ocp'`` (the optimal-control
  problem, CasADi + IPOPT, free final time) or ``'parametric'`` (eq. 19-23);
- travel time (eq. 24-31): :func:`solve_time` with ``'ocp'``, ``'parametric'``
  (eq. 45-49) or ``'closed-form'`` (policies 38-43, where :func:`closed_form_check` says
  they apply).

Every answer is an :class:`EVPCMSolution` whose control can be driven through the model
by :func:`forward_simulate` (SciPy DOP853, independent of the solvers' grids); the
solvers attach that check. The Table II car is ``configs/vehicles/evpcm-toyota-coms.toml``
(:func:`load_evpcm_vehicle` with no argument).
"""

from ._closed_form import ClosedFormCheck, closed_form_check
from ._model import E0_MAX_J, E0_MIN_J, EVPCMVehicle, battery_power_w, interval_step, load_evpcm_vehicle
from ._parametric import range_at_cruise_speed
from ._simulate import ForwardResult, PiecewiseLinearControl, forward_simulate
from ._solution import EVPCMSolution
from ._solve import FORWARD_TOLERANCE, RANGE_METHODS, TIME_METHODS, solve_range, solve_time

__all__ = [
    "EVPCMVehicle",
    "load_evpcm_vehicle",
    "battery_power_w",
    "interval_step",
    "E0_MIN_J",
    "E0_MAX_J",
    "solve_range",
    "solve_time",
    "RANGE_METHODS",
    "TIME_METHODS",
    "FORWARD_TOLERANCE",
    "EVPCMSolution",
    "closed_form_check",
    "ClosedFormCheck",
    "range_at_cruise_speed",
    "PiecewiseLinearControl",
    "ForwardResult",
    "forward_simulate",
]
