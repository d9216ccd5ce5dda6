"""The NLP's reading of the sun tables: a CasADi callback over NumPy data.

The race NLP reads its cumulative tables (:class:`~strategist.model.tables.EnvironmentTables`)
at every segment's departure and arrival clocks, with their first two derivatives in
the clock (the segments' Jacobian and Hessian, assembled by hand: no AD runs through
the tables). Baked into CasADi B-spline functions, a forecast's tables cost 1.7-3 s to
hand over (tens of millions of coefficients copied one by one through SWIG) and a new
forecast a new NLP. Read here instead by :meth:`EnvironmentTables.evaluate` from the
arrays the NLP holds, a new forecast (or nowcast, or learned bias) replaces the tables:
the NLP, its IPOPT instances and their compiled segment functions stay as they are.

Each :class:`TableLookup` gives one derivative order, the outputs (rows) at each point
(columns), for fixed table rows: the points' rows are the grid's, set once; only their
clocks are the NLP's variables.
"""

from __future__ import annotations

from collections.abc import Callable

import casadi as ca
import numpy as np

from strategist.model.tables import EnvironmentTables

__all__ = ["TableLookup"]


class TableLookup(ca.Callback):
    """Derivative ``order`` in the clock of every output of ``tables()`` (the NLP's
    current tables) at points on fixed ``rows``: input the points' clocks (1 x N, s),
    output (n_outputs x N)."""

    def __init__(self, name: str, tables: Callable[[], EnvironmentTables], rows: np.ndarray, order: int,
                 n_outputs: int):
        ca.Callback.__init__(self)
        self._tables, self._order, self._n_out = tables, int(order), int(n_outputs)
        self._rows = np.asarray(rows, dtype=int)
        self._last: tuple | None = None
        self.construct(name, {})

    def get_n_in(self) -> int:
        return 1

    def get_n_out(self) -> int:
        return 1

    def get_sparsity_in(self, i: int) -> ca.Sparsity:
        return ca.Sparsity.dense(1, len(self._rows))

    def get_sparsity_out(self, i: int) -> ca.Sparsity:
        return ca.Sparsity.dense(self._n_out, len(self._rows))

    def has_eval_buffer(self) -> bool:
        return True

    def eval_buffer(self, arg, res) -> int:
        # Column-major (outputs x points) is the (points x outputs) array in C order.
        clock = np.frombuffer(arg[0], dtype=np.float64)
        tables = self._tables()
        # IPOPT asks for the constraints, their Jacobian and the Hessian at the same point:
        # the values at the last clocks are kept (for the same tables).
        last = self._last
        if last is None or last[0] is not tables or not np.array_equal(last[1], clock):
            last = self._last = (tables, clock.copy(), tables.evaluate(self._rows, clock, self._order).ravel())
        np.frombuffer(res[0], dtype=np.float64)[:] = last[2]
        return 0

    # The NLP's solvers take their derivatives from the segments' own functions, never
    # through this; AD of the constraints (the test of those derivatives) comes here:
    # the Jacobian of each output in its point's clock is the next order's lookup, on a
    # block diagonal (output i at point j depends on clock j only).
    def has_jacobian(self) -> bool:
        return True

    def get_jacobian(self, name, inames, onames, opts):
        n, m = len(self._rows), self._n_out
        nxt = TableLookup(f"{self.name()}_d", self._tables, self._rows, self._order + 1, m)
        self._next = nxt  # CasADi holds the function, Python must hold the callback
        clock, out = ca.MX.sym("clock", 1, n), ca.MX.sym("out", m, n)
        pattern = ca.Sparsity(m * n, n, list(range(0, m * n + 1, m)), list(range(m * n)))
        return ca.Function(name, [clock, out], [ca.MX(pattern, ca.vec(nxt(clock)))], inames, onames, opts)
