"""The estimator: from telemetry to the race state the controller plans from.

- :mod:`~strategist.estimator.state`: the measurement, the race state and the estimator
  (position, SoC, stops served, array power);
- :mod:`~strategist.estimator.tracker`: GPS fixes to distance along the route;
- :mod:`~strategist.estimator.nowcast`: the forecast corrected by the measured array power.
"""
