"""The minimum-time NLP (space-domain direct multiple shooting, CasADi + IPOPT).

- :mod:`~strategist.nlp.ocp`: the NLP, built once per grid and tables, solved many times;
- :mod:`~strategist.nlp.compiled`: its per-segment derivatives compiled to C.
"""
