"""The controller: from a race state and the inputs to a speed plan.

- :mod:`~strategist.controller.pipeline`: the planning problem (grid, calendar, weather)
  and a solution made into a checked plan;
- :mod:`~strategist.controller.mpc`: the shrinking-horizon MPC (:class:`Strategist`) and
  :func:`plan_race`, the whole race from the start;
- :mod:`~strategist.controller.loop`: the MPC loop (:class:`MPCLoop`): measurements in
  through the estimator, re-plans on a schedule, the rule for which plan to follow;
- :mod:`~strategist.controller.plan`: the typed plan (nodes, segments, stops, camps,
  totals, advice) and its versioned JSON.
"""
