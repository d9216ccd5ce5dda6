"""The controller: from a race state and the inputs to a speed plan.

- :mod:`~strategist.controller.pipeline`: the planning problem (grid, calendar, weather)
  and a solution made into a checked plan;
- :mod:`~strategist.controller.mpc`: the shrinking-horizon MPC (:class:`Strategist`) and
  :func:`plan_race`, the whole race from the start;
- :mod:`~strategist.controller.plan`: the plan (nodes, stops, camps, totals) and its JSON.
"""
