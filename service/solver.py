"""The controller in a worker process, as the service's MPC loop plans with it.

:class:`StrategistProcess` keeps the library's
:class:`~strategist.controller.mpc.Strategist` in a long-lived process
(:class:`~service.worker.WorkerProcess`: it keeps its NLP and last solution, so re-plans
stay warm) and offers the interface :class:`~strategist.controller.loop.MPCLoop` uses
(``problem``, ``policy``, ``set_weather``, ``replan``, ``last_infeasibility``). The
loop's rules (when to re-plan, which plan to follow) stay the loop's, in the API
process with the estimator; only the race state (it carries the learned model), the
forecasts and the :class:`~strategist.controller.mpc.ReplanResult` cross.
"""

from __future__ import annotations

from strategist.config import EventConfig, PlannerSettings, VehicleConfig
from strategist.controller.mpc import ReplanResult, Strategist
from strategist.controller.policy import ReplanPolicy
from strategist.estimator.state import RaceState
from strategist.model.problem import PlanningProblem, prepare
from strategist.model.route import Route
from strategist.model.weather import Weather

from .worker import START_TIMEOUT_S, WorkerProcess

__all__ = ["StrategistProcess", "replan_deadline_s"]


def replan_deadline_s(solve_time_limit_s: float) -> float:
    """How long one re-plan may take in the process before it is killed: up to four IPOPT
    solves of ``solve_time_limit_s`` each (warm, with and without the floor's back-off,
    the tightening), plus the tables of a new forecast and the forward checks."""
    return 4.0 * solve_time_limit_s + 120.0


class _Solver:
    """The child's side: a Strategist."""

    def __init__(self, event, vehicle, route, weather, settings, check):
        self.strategist = Strategist(event, vehicle, route, weather, settings, check=check)

    def set_weather(self, weather: Weather) -> None:
        self.strategist.set_weather(weather)

    def replan(self, state, policy, kwargs) -> tuple[ReplanResult | None, str | None]:
        self.strategist.policy = policy
        res = self.strategist.replan(state, **kwargs)
        return res, self.strategist.last_infeasibility


class StrategistProcess:
    """A :class:`Strategist` in a worker process. ``problem`` is the API process's own
    copy (the estimator's route, calendar and grid); the child builds its own from the
    same inputs. Calls come from one thread at a time (the re-plan worker)."""

    def __init__(self, event: EventConfig, vehicle: VehicleConfig, route: Route, weather: Weather | None = None,
                 settings: PlannerSettings | None = None, *, check: bool = True, deadline_s: float = 600.0):
        self.problem: PlanningProblem = prepare(event, vehicle, route, weather, settings)
        self.check = check
        self.policy: ReplanPolicy | None = None
        self.last_infeasibility: str | None = None
        self.deadline_s = float(deadline_s)
        self._inputs = (event, vehicle, route, settings, check)
        # The API process (and the forecast reader) first: telemetry latency matters more
        # than a re-plan finishing a few ms sooner. Nice 5 (a third of a normal process's
        # share), not 10 (a tenth): on a machine busy with other work a re-plan at 10
        # waited minutes for the CPU.
        self.worker = WorkerProcess("strategist-solver", _Solver, self._factory_args(), niceness=5)

    def _factory_args(self) -> tuple:
        event, vehicle, route, settings, check = self._inputs
        return event, vehicle, route, self.problem.weather, settings, check

    @property
    def weather(self) -> Weather:
        return self.problem.weather

    def start(self) -> None:
        self.worker.start()

    def close(self) -> None:
        """Kill the process now (a running solve is abandoned)."""
        self.worker.close()

    def set_weather(self, weather: Weather) -> None:
        """Plan on ``weather`` from the next re-plan on (the child rebuilds its tables and
        NLP then); a child started later starts with it."""
        self.problem.weather = weather
        self.worker.set_args(*self._factory_args())
        if self.worker.pid is not None:
            self.worker.call("set_weather", weather, deadline_s=START_TIMEOUT_S)

    def replan(self, state: RaceState | None = None, *, max_wall_time_s: float | None = None, warm: bool = True,
               baseline: bool = False, progress=None) -> ReplanResult | None:
        """:meth:`Strategist.replan` in the process (``progress`` is not reported)."""
        kwargs = {"max_wall_time_s": max_wall_time_s, "warm": warm, "baseline": baseline}
        res, self.last_infeasibility = self.worker.call("replan", state, self.policy, kwargs,
                                                        deadline_s=self.deadline_s)
        return res
