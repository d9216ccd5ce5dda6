"""A nowcast in the NLP's terms: a factor on the forecast's sun, without tables of its own.

A nowcast (:class:`strategist.estimator.nowcast.NowcastWeather`) believes the forecast's
irradiance times ``g(t) = 1 + (f - 1) exp(-(t - since) / tau)`` until the next driving day
opens. Array power is linear in irradiance, so under it:

- a segment's (or a control stop's) array energy is the forecast's, from the tables,
  times the mean of ``g`` over it, taken as the mean of ``g`` at its two clocks (``g``
  changes over hours, a segment lasts minutes: the trapezoid is off by (dt / tau)^2 / 12
  of the change); from the day's close on (a step of ``CAMP_STEP_S`` centred on the
  night's clock, as the tables' ``nights_begun``) the forecast's sun again;
- the night after that day charges each row with the nowcast's own stored energy (the
  evening's sun is scaled, the morning's after the open is not): the night columns of a
  segment whose clocks lie near that night are scaled by the row's ratio of the two
  energies (:data:`NIGHT_MARGIN_S` around the columns' ramps; the other nights' columns
  are flat there, so only this night's share changes).

A re-plan on a nowcast then uses the forecast's tables and NLP as they are, the factor's
numbers among the NLP's parameters: building tables and NLP for each nowcast took 3-4 s,
a third of a closed-loop race.
"""

from __future__ import annotations

from dataclasses import dataclass

import casadi as ca
import numpy as np
import pandas as pd

from strategist.model.tables import CAMP_STEP_S, EnvironmentTables, night_energy_rows, night_ramp

__all__ = ["SunScale", "sun_scale", "sun_weight", "night_window", "NEUTRAL", "NIGHT_FAMILY", "NIGHT_MARGIN_S"]

NIGHT_FAMILY = ("night", "night_late", "night_early", "night_centred", "night_next")
"""The tables' columns of the overnight charge (linear in each row's night energy)."""
NIGHT_MARGIN_S = 1800.0
"""How far beyond the night columns' own ramps a segment's clocks count as near the night, s."""
NIGHT_EDGE_S = 600.0
"""Width of the smooth edges of that window, s."""
FAR_CLOCK_S = 1.0e9
"""A race clock beyond any race: the close of a nowcast that runs to the finish."""
NEUTRAL = (0.0, 0.0, 0.0, FAR_CLOCK_S, 1.0)
"""(excess, since, rate, close, gain) of no nowcast and no learned gain: g = 1 everywhere."""


@dataclass(frozen=True)
class SunScale:
    """A nowcast as the NLP's parameters.

    ``g(t) = 1 + excess exp(-(t - since_clock_s) / decay_s)`` on the race clock ``t`` of
    the nowcast's day, 1 from ``close_clock_s`` (its night's clock) on, on top of the
    learned ``gain`` (the array's and the forecast's learned bias, every day);
    ``night_ratio``: per segment row of the tables, that night's stored energy under the
    nowcast over the gained forecast's (1 where the day is the last).
    """

    excess: float
    since_clock_s: float
    decay_s: float
    close_clock_s: float
    night_ratio: np.ndarray
    gain: float = 1.0

    @property
    def parameters(self) -> tuple[float, float, float, float, float]:
        """(excess, since, rate, close, gain), the NLP's scalar parameters (see :func:`sun_weight`)."""
        return (self.excess, self.since_clock_s, 1.0 / self.decay_s, self.close_clock_s, self.gain)

    @classmethod
    def constant(cls, gain: float, n_rows: int) -> "SunScale":
        """No nowcast, the learned gain only."""
        return cls(0.0, 0.0, 1.0, FAR_CLOCK_S, np.ones(n_rows), float(gain))


def sun_weight(clock_s, excess, since_clock_s, rate_per_s, close_clock_s, lib, gain=1.0):
    """The factor on the forecast's sun at race clocks (dimensionless): the learned
    ``gain`` times the nowcast's ``g``."""
    exp, fmax = (ca.exp, ca.fmax) if lib is ca else (np.exp, np.maximum)
    open_day = 1.0 - night_ramp((clock_s - close_clock_s) / CAMP_STEP_S + 0.5, lib)
    return gain * (1.0 + excess * exp(-fmax(clock_s - since_clock_s, 0.0) * rate_per_s) * open_day)


def night_window(clock_s, close_clock_s, before_s: float, after_s: float, lib):
    """1 where the night columns of the night at ``close_clock_s`` change (from
    ``before_s`` before it to ``after_s`` after it, widened by :data:`NIGHT_MARGIN_S`), 0
    away from it, smooth over :data:`NIGHT_EDGE_S`."""
    lo = close_clock_s - before_s - NIGHT_MARGIN_S
    hi = close_clock_s + after_s + NIGHT_MARGIN_S
    return night_ramp((clock_s - lo) / NIGHT_EDGE_S + 1.0, lib) * (1.0 - night_ramp((clock_s - hi) / NIGHT_EDGE_S, lib))


def either(a, b):
    """Smooth 'a or b' of two weights in [0, 1]."""
    return a + b - a * b


def sun_scale(nowcast, tables: EnvironmentTables, grid, calendar, vehicle, now: pd.Timestamp,
              gain: float = 1.0) -> SunScale | None:
    """The NLP's parameters of a nowcast believed at ``now``, on tables built from its
    base forecast (``gain`` times the tables' array energy: the learned array and bias,
    which ``nowcast`` and ``vehicle`` already carry); None where it changes nothing the
    plan can see (``now`` outside the driving windows: the nowcast ends at the next open).

    ``nowcast``: a :class:`~strategist.estimator.nowcast.NowcastWeather` (its ``base``,
    ``factor``, ``since``, ``decay_s``).
    """
    d = calendar.driving_day(now)
    if d is None:
        return None
    since_clock = float(calendar.day_starts_s[d] + (nowcast.since - calendar.opens[d]).total_seconds())
    ratio = np.ones(tables.n_segment_rows)
    if d < calendar.n_days - 1:
        close = float(calendar.nights()[d].clock_s)
        base = tables.night_energy_j[: tables.n_segment_rows, d]
        new = night_energy_rows(grid, calendar, nowcast, vehicle, nights=[d])[: tables.n_segment_rows, 0]
        ratio = np.divide(new, gain * base, out=np.ones_like(base), where=base > 1.0)
    else:
        close = FAR_CLOCK_S
    return SunScale(excess=nowcast.factor - 1.0, since_clock_s=since_clock, decay_s=nowcast.decay_s,
                    close_clock_s=close, night_ratio=ratio, gain=float(gain))
