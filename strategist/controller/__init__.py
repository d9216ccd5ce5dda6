"""The controller: from a race state and the inputs to a speed plan.

- :mod:`~strategist.controller.pipeline`: a solution made into a checked plan (the
  problem it solves: :mod:`strategist.model.problem`; the plan: :mod:`strategist.plan`);
- :mod:`~strategist.controller.mpc`: the shrinking-horizon MPC (:class:`Strategist`) and
  :func:`plan_race`, the whole race from the start;
- :mod:`~strategist.controller.loop`: the MPC loop (:class:`MPCLoop`): measurements in
  through the estimator, re-plans when the policy says, the rule for which plan to follow;
- :mod:`~strategist.controller.policy`: when to re-plan (every rule, :class:`ReplanPolicy`);
- :mod:`~strategist.controller.risk`: the plan's risk and the robust back-off;
- :mod:`~strategist.controller.clairvoyant`: the plan made knowing the truth.
"""
