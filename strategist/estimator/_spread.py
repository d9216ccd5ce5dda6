"""The spread of a correlated error over hours, measured where the back-off needs it.

A back-off guards the floor against the error a sum over hours of a forecast's terms can
make (the sun's energy between two re-plans). A correlation time taken from consecutive
10-minute departures extrapolates an exponential correlation to those hours, and errors
of timing (clouds an hour late) are not exponential: a departure one way is followed by
one the other way, and their sum over a day is far smaller than the exponential says.
:class:`BlockSpread` measures the departures' means over blocks of hours and finds the
exponential correlation time that reproduces their variance (the integral time scale),
so the exponential model the risk sums is right at the scale it is used at.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

__all__ = ["BlockSpread", "mean_variance_factor"]


def mean_variance_factor(offsets_s: np.ndarray, correlation_s: float) -> float:
    """Variance of the mean of departures at ``offsets_s`` (s) with unit variance and
    correlation ``exp(-|dt| / correlation_s)``: 1/n for independent ones, 1 for one error."""
    t = np.asarray(offsets_s, dtype=float)
    if len(t) == 0:
        return 0.0
    return float(np.exp(-np.abs(t[:, None] - t[None, :]) / correlation_s).mean())


class BlockSpread:
    """Departures (log of measured over forecast sun, say) in blocks of ``block_s`` of wall
    time; blocks with at least ``min_rows`` rows count. :meth:`correlation_s` gives the
    correlation time that makes an exponential model of the rows' own 1-sigma reproduce
    the blocks' mean-square means, shrunk to a prior one by ``prior_blocks`` pseudo-blocks."""

    def __init__(self, block_s: float = 3 * 3600.0, bin_s: float = 600.0, min_rows: int = 12,
                 prior_blocks: float = 2.0, bounds_s: tuple[float, float] = (300.0, 12 * 3600.0)):
        self.block_s, self.bin_s, self.min_rows = float(block_s), float(bin_s), int(min_rows)
        self.prior_blocks, self.bounds_s = float(prior_blocks), bounds_s
        self.blocks: list[tuple[float, list[float]]] = []
        """Closed blocks: (mean departure, the rows' offsets from the block's first, s)."""
        self._open: tuple[float, list[float], list[float]] | None = None
        """The block being filled: (its first row's epoch s, the departures, their offsets)."""

    def add(self, t: float, departure: float) -> None:
        """One row's departure at epoch second ``t`` (rows come in time order)."""
        if self._open is not None and t - self._open[0] >= self.block_s:
            self._close()
        if self._open is None:
            self._open = (float(t), [], [])
        self._open[1].append(float(departure))
        self._open[2].append(float(t) - self._open[0])

    def _close(self) -> None:
        assert self._open is not None
        _, deps, offsets = self._open
        if len(deps) >= self.min_rows:
            self.blocks.append((float(np.mean(deps)), offsets))
        self._open = None

    def reset(self) -> None:
        self.blocks, self._open = [], None

    def correlation_s(self, sigma: float, prior_s: float) -> float:
        """The correlation time (s, within ``bounds_s``) under which rows of 1-sigma
        ``sigma`` give the blocks' mean-square means: the solution of
        sum_b f_b(tau) + n0 f_0(tau) = n0 f_0(prior_s) + sum_b m_b^2 / sigma^2 (f: the
        variance factor of a block's mean, :func:`mean_variance_factor`; n0 pseudo-blocks of
        full rows at the prior). ``prior_s`` without a block."""
        blocks = list(self.blocks)
        if self._open is not None and len(self._open[1]) >= self.min_rows:
            blocks.append((float(np.mean(self._open[1])), self._open[2]))
        if not blocks or sigma <= 0.0:
            return float(prior_s)
        full = np.arange(0.0, self.block_s, self.bin_s)
        lo, hi = self.bounds_s
        prior_s = float(min(max(prior_s, lo), hi))
        target = self.prior_blocks * mean_variance_factor(full, prior_s) + sum(m * m for m, _ in blocks) / sigma**2

        def model(tau: float) -> float:
            return self.prior_blocks * mean_variance_factor(full, tau) + sum(
                mean_variance_factor(np.asarray(o), tau) for _, o in blocks)

        if model(lo) >= target:
            return lo
        if model(hi) <= target:
            return hi
        a, b = math.log(lo), math.log(hi)  # the factor grows with tau: bisect in log tau
        for _ in range(40):
            mid = 0.5 * (a + b)
            a, b = (mid, b) if model(math.exp(mid)) < target else (a, mid)
        return float(math.exp(0.5 * (a + b)))

    def state(self) -> dict[str, Any]:
        return {"blocks": [[m, list(o)] for m, o in self.blocks],
                "open": None if self._open is None else [self._open[0], list(self._open[1]), list(self._open[2])]}

    def load(self, state: dict[str, Any] | None) -> None:
        state = state or {}
        self.blocks = [(float(m), [float(x) for x in o]) for m, o in state.get("blocks", [])]
        op = state.get("open")
        self._open = None if op is None else (float(op[0]), [float(x) for x in op[1]], [float(x) for x in op[2]])
