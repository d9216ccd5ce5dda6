"""The NLP's reading of the sun tables: a CasADi callback over NumPy data.

The race NLP reads its cumulative tables (:class:`~strategist.model.tables.EnvironmentTables`)
at every segment's departure and arrival clocks, with their first two derivatives in
the clock (the segments' Jacobian and Hessian, assembled by hand: no AD runs through
the tables). Baked into CasADi B-spline functions, a forecast's tables cost about 1.7 s
to hand over (tens of millions of coefficients copied one by one through SWIG) and a
new forecast a new NLP. Read here instead by SciPy from arrays the callback holds, a new
forecast (or nowcast, or learned bias) replaces the arrays: the NLP, its IPOPT
instances and their compiled segment functions stay as they are.

Each :class:`TableLookup` gives one derivative order, the outputs (rows) at each point
(columns), for fixed table rows: the points' rows are the grid's, set once; only their
clocks are the NLP's variables. Clocks are held to the tables' span, as
:meth:`EnvironmentTables.evaluate` holds them.
"""

from __future__ import annotations

import casadi as ca
import numpy as np
from scipy.interpolate import BSpline

from strategist.model.tables import DEGREE, EnvironmentTables

__all__ = ["TableLookup", "TableSplines"]


class TableSplines:
    """A tables' concatenated spline and its derivatives in the clock, shared by the
    lookups of one NLP (and its NumPy side); :meth:`set` swaps in another forecast's."""

    def __init__(self, tables: EnvironmentTables):
        self.set(tables)

    def set(self, tables: EnvironmentTables) -> None:
        self.tables = tables
        self._splines = [BSpline(tables.spline_knots, tables.spline_coeffs, DEGREE, extrapolate=False)]

    def derivative(self, order: int) -> BSpline:
        """The spline's derivative ``order`` in the clock (the NLP's solves need 0-2;
        AD through a lookup, as a test does, the next ones)."""
        while len(self._splines) <= order:
            self._splines.append(self._splines[-1].derivative(1))
        return self._splines[order]

    def at(self, rows, clock_s, order: int = 0) -> np.ndarray:
        """Derivative ``order`` in the clock at table ``rows`` and clocks (s, held to the
        tables' span), shape (points, outputs): :meth:`EnvironmentTables.evaluate`'s
        numbers, by de Boor's recursion over all points at once. Each point's knot
        interval is found among its own row's knots (every row has the same ones, less
        its offset): SciPy's evaluation walks from the last point's interval, and a
        binary search over the million knots of all rows end to end took as long as the
        rest (their points are in no order a walk likes, departures then arrivals)."""
        spline, tables = self.derivative(order), self.tables
        t, c, k = spline.t, spline.c, spline.k
        rows = np.asarray(rows, dtype=int)
        clock = tables.clamp_clock(np.asarray(clock_s, dtype=float))
        per_row = len(tables.spline_knots) // tables.n_rows
        local = t[:per_row]  # row 0's knots of this derivative: row r's less r x span
        i = rows * per_row + np.searchsorted(local, clock, side="right") - 1
        i = np.clip(i, k, len(t) - k - 2)
        x = rows * tables.span_s + clock
        # The k + 1 basis functions not zero at x (Cox-de Boor; Piegl and Tiller's A2.2),
        # then their coefficients' weighted sum.
        left = [x - t[i + 1 - j] for j in range(k + 1)]
        right = [t[i + j] - x for j in range(k + 1)]
        basis = [np.ones_like(x)]
        for j in range(1, k + 1):
            saved = np.zeros_like(x)
            for r in range(j):
                temp = basis[r] / (right[r + 1] + left[j - r])
                basis[r] = saved + right[r + 1] * temp
                saved = left[j - r] * temp
            basis.append(saved)
        coeffs = np.take(c, i[:, None] + np.arange(-k, 1)[None, :], axis=0)  # (points, k + 1, outputs)
        return np.einsum("pj,pjo->po", np.stack(basis, axis=1), coeffs)


class TableLookup(ca.Callback):
    """Derivative ``order`` in the clock of every output at points on fixed ``rows``:
    input the points' clocks (1 x N, s), output (n_outputs x N)."""

    def __init__(self, name: str, splines: TableSplines, rows: np.ndarray, order: int):
        ca.Callback.__init__(self)
        self._splines, self._order = splines, int(order)
        self._rows = np.asarray(rows, dtype=int)
        self._last: tuple | None = None
        self._n_out = len(splines.tables.outputs)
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
        # IPOPT asks for the constraints, their Jacobian and the Hessian at the same point:
        # the values at the last clocks are kept (for the same tables).
        last = self._last
        if last is None or last[0] is not self._splines.tables or not np.array_equal(last[1], clock):
            last = self._last = (self._splines.tables, clock.copy(),
                                 self._splines.at(self._rows, clock, self._order).ravel())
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
        nxt = TableLookup(f"{self.name()}_d", self._splines, self._rows, self._order + 1)
        self._next = nxt  # CasADi holds the function, Python must hold the callback
        clock, out = ca.MX.sym("clock", 1, n), ca.MX.sym("out", m, n)
        pattern = ca.Sparsity(m * n, n, list(range(0, m * n + 1, m)), list(range(m * n)))
        return ca.Function(name, [clock, out], [ca.MX(pattern, ca.vec(nxt(clock)))], inames, onames, opts)
