"""The car and its world: physics and environment, NumPy and CasADi alike.

- :mod:`~strategist.model.vehicle`: forces, motor and battery (eq. 1-7);
- :mod:`~strategist.model.vehicle_tables`: the smooth functions of a car's measured tables;
- :mod:`~strategist.model.solar`: the sun on the array (pvlib; eq. 19-27);
- :mod:`~strategist.model.weather`: the ``Weather`` protocol and the clear sky;
- :mod:`~strategist.model.forecast`: a forecast (Solcast, Open-Meteo) as weather;
- :mod:`~strategist.model.racetime`: driving windows and the race clock;
- :mod:`~strategist.model.route`: the route and the planning grid;
- :mod:`~strategist.model.matching`: named places (control stops, finish) on the route;
- :mod:`~strategist.model.tables`: the environment tables the NLP reads.
"""
