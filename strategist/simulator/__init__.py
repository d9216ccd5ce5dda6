"""The simulator: the car driven through a weather, step by step.

- :mod:`~strategist.simulator.forward`: a speed profile driven forward (the plan's check,
  the constant-speed baseline);
- :mod:`~strategist.simulator.perturbed`: a seeded stand-in for the true weather;
- :mod:`~strategist.simulator.car`: the simulated car of the closed loop (the plant:
  a plan in, its telemetry under the truth weather out);
- :mod:`~strategist.simulator.closed_loop`: the loop itself, car -> estimator ->
  controller -> car, to the finish (:func:`run_closed_loop`).
"""
