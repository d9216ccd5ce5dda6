"""solar-strategist: the race strategist of a solar car (minimum-time speed plans, MPC).

The library's front door; the roles live in their packages (:mod:`strategist.model`,
:mod:`strategist.nlp`, :mod:`strategist.controller`, :mod:`strategist.estimator`,
:mod:`strategist.simulator`, :mod:`strategist.iotools`). Names load on first use, so
``import strategist`` (and the CLI) stays quick::

    import strategist as ss
    event, vehicle, route = ss.load_event(), ss.load_vehicle(), ss.load_route()
    plan = ss.plan_race(event, vehicle, route, ss.read_forecast("solcast.json"))
"""

from importlib import import_module

_EXPORTS = {
    "load_event": "strategist.config",
    "load_vehicle": "strategist.config",
    "PlannerSettings": "strategist.config",
    "load_route": "strategist.model.route",
    "read_forecast": "strategist.model.forecast",
    "ClearSkyWeather": "strategist.model.weather",
    "plan_race": "strategist.controller.mpc",
    "Strategist": "strategist.controller.mpc",
    "Plan": "strategist.plan",
    "MPCLoop": "strategist.controller.loop",
    "SCHEDULES": "strategist.controller.policy",
    "RaceEstimator": "strategist.estimator.state",
    "RaceState": "strategist.estimator.state",
    "simulate_profile": "strategist.simulator.forward",
    "PerturbedWeather": "strategist.simulator.perturbed",
    "SimulatedCar": "strategist.simulator.car",
    "run_closed_loop": "strategist.simulator.closed_loop",
    "InProcessController": "strategist.controller.loop",
    "Measurement": "strategist.estimator.state",
}

__all__ = sorted(_EXPORTS)


def __getattr__(name: str):
    if name in _EXPORTS:
        value = getattr(import_module(_EXPORTS[name]), name)
        globals()[name] = value
        return value
    raise AttributeError(f"module 'strategist' has no attribute {name!r}")


def __dir__():
    return sorted(set(globals()) | set(__all__))
