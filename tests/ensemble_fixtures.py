"""Ensemble forecasts for the tests, made by hand: members whose sun is a known factor of
one base forecast's, so what each member does to a plan is known.

The base is an Open-Meteo- or Solcast-shaped forecast of a synthetic truth
(:mod:`forecast_fixtures`); member ``m``'s shortwave radiation is the base's times
``factor(m, day)`` (one factor per member and local day), so the members are biased
(a member's mean factor away from 1) or unbiased, as the test draws them.
"""

from __future__ import annotations

import copy

import numpy as np
import pandas as pd

from forecast_fixtures import TZ, epoch_s, openmeteo_multi

RADIATION = ("shortwave_radiation", "direct_normal_irradiance", "diffuse_radiation")


def daily_factors(n_members: int, n_days: int, *, seed: int, bias: float = 1.0, spread: float = 0.15,
                  low: float = 0.2, high: float = 1.25) -> np.ndarray:
    """Factors (members, days) on the base's sun: ``bias`` times a seeded day-to-day
    spread, correlated from one day to the next (a member is a whole week's weather)."""
    rng = np.random.default_rng(seed)
    z = rng.standard_normal((n_members, n_days))
    for d in range(1, n_days):
        z[:, d] = 0.6 * z[:, d - 1] + 0.8 * z[:, d]
    return np.clip(bias * (1.0 + spread * z), low, high)


def _day_of(labels_s: np.ndarray, first_day: str) -> np.ndarray:
    t0 = pd.Timestamp(first_day, tz=TZ).timestamp()
    return np.floor((labels_s - 1800.0 - t0) / 86400.0).astype(int)  # the hour before the label


def openmeteo_ensemble(weather, sites, first_day: str, days: int, factors: np.ndarray, *, model: str = "",
                       ghi_only: bool = True, base=None) -> list[dict]:
    """An Open-Meteo Ensemble API response per site (a list): member ``m`` has the base's
    radiation times ``factors[m, day]``; member 0 under the variables' own names, the
    others with ``_memberNN`` (and ``_<model>`` after, when ``model`` is given).
    ``base``: the base responses, if made already (:func:`forecast_fixtures.openmeteo_multi`)."""
    base = copy.deepcopy(base) if base is not None else openmeteo_multi(weather, sites, first_day, days)
    tail = f"_{model}" if model else ""
    for loc in base:
        hourly, units = loc["hourly"], loc["hourly_units"]
        labels = [pd.Timestamp(t, tz=TZ) for t in hourly["time"]]
        day = np.clip(_day_of(epoch_s(pd.DatetimeIndex(labels)), first_day), 0, factors.shape[1] - 1)
        names = ("shortwave_radiation",) if ghi_only else RADIATION
        for name in RADIATION:
            values = np.asarray(hourly.pop(name), dtype=float)
            unit = units.pop(name)
            if name not in names:
                continue
            for m in range(len(factors)):
                key = name + (f"_member{m:02d}" if m else "") + tail
                hourly[key] = [round(float(x), 1) for x in np.clip(values * factors[m, day], 0.0, 1400.0)]
                units[key] = unit
    return base
