"""The simulator: the car driven through a weather, step by step.

- :mod:`~strategist.simulator.forward`: a speed profile driven forward (the plan's check,
  the constant-speed baseline);
- :mod:`~strategist.simulator.perturbed`: a seeded stand-in for the true weather.
"""
