"""Closed-loop race cases the tests and benchmarks make themselves: truths the loop does
not know (seeded cloud fields that drift, winds the forecast lacks), forecasts of them
that are late, unbiased or biased for days, and cars that are not what their TOML says.

- :func:`cloud_field`: a clear-sky index K(lat, lon, t) in latitude bands and half
  hours, drifting north over the days, half its cells clear;
- :func:`truth_and_forecast`: the truth and a Solcast multi-site forecast of it, an hour
  late; ``bias`` > 0 makes the forecast that much too bright for the whole week (the
  truth is darker by that share), < 0 too dark; ``skill`` is the share of the truth's
  clouds the forecast knows (the rest is another field);
- :func:`ensemble_truth_and_forecast`: an ensemble forecast of members and a truth drawn
  as they are but held out of it;
- :func:`car_with_errors`: the car with seeded errors of drag, rolling resistance,
  array and a standing load, within the bounds given.
"""

from __future__ import annotations

import numpy as np
import pandas as pd

from forecast_fixtures import SyntheticWeather, event_window, route_sites, solcast_multisite

FIRST_DAYS = {"aug": "2025-08-24", "oct": "2025-10-19"}


def cloud_field(seed: int, first_day: str, days: int = 9, clear_share: float = 0.5, low: float = 0.55):
    """K(lat, lon, t_epoch_s) of seeded half-hourly clouds in 1-degree latitude bands that
    drift north at 0.5-1.5 degrees a day; ``clear_share`` of the cells are clear, the
    others uniform in [low, 1]."""
    rng = np.random.default_rng(seed)
    t0 = pd.Timestamp(first_day, tz="Australia/Darwin").timestamp()
    period, cell = 1800.0, 1.0
    n_t = int(days * 86400 / period) + 2
    lats = np.arange(-45.0, -5.0, cell)
    field = rng.uniform(low, 1.0, (len(lats), n_t))
    field[rng.uniform(size=field.shape) < clear_share] = 1.0
    drift = rng.uniform(0.5, 1.5) / 86400.0

    def k(lat, lon, t):
        lat, t = np.broadcast_arrays(np.asarray(lat, float), np.asarray(t, float))
        i = np.clip(((lat - lats[0] - drift * (t - t0)) / cell).astype(int), 0, len(lats) - 1)
        j = np.clip(((t - t0) / period).astype(int), 0, n_t - 1)
        return field[i, j]

    return k


def wind_field(seed: int, first_day: str, steady_ms: float = 1.5):
    """(u, v)(lat, lon, t) of a seeded steady wind and a slow swing, m/s."""
    rng = np.random.default_rng(seed)
    t0 = pd.Timestamp(first_day, tz="Australia/Darwin").timestamp()
    u0, v0 = rng.normal(0.0, steady_ms, 2)
    phase = rng.uniform(0, 2 * np.pi)

    def wind_uv(lat, lon, t):
        swing = np.sin(2 * np.pi * (np.asarray(t) - t0) / (2.5 * 86400.0) + phase)
        return u0 + 1.0 * swing, v0 + 0.5 * swing

    return wind_uv


def truth_and_forecast(seed: int, first_day: str, *, bias: float = 0.03, skill: float = 1.0, lag_h: float = 1.0,
                       days: int = 9, site_spacing_km: float = 150.0):
    """(truth weather, forecast weather): the truth's clouds are ``skill`` of the
    forecast's field (an hour late) and the rest another seeded field, times ``1 - bias``
    (the forecast ``bias`` too bright); the forecast is Solcast-shaped, without wind,
    P10 = 0.75 of its median."""
    from strategist.model.forecast import read_forecast
    from strategist.model.route import load_route

    known = cloud_field(seed, first_day, days)
    other = cloud_field(seed + 10_000, first_day, days)
    lag = lag_h * 3600.0

    def k_truth(lat, lon, t):
        t = np.asarray(t, dtype=float)
        mix = skill * known(lat, lon, t + lag) + (1.0 - skill) * other(lat, lon, t)
        return np.clip((1.0 - bias) * mix, 0.0, 1.0)

    truth = SyntheticWeather(k=k_truth, wind_uv=wind_field(seed, first_day),
                             name=f"moving clouds and wind (seed {seed}, forecast {bias:+.0%} bright)")
    believed = SyntheticWeather(k=lambda lat, lon, t: known(lat, lon, np.asarray(t)),
                                name=f"forecast (seed {seed})")
    start, end = event_window(first_day, str((pd.Timestamp(first_day) + pd.Timedelta(days=days - 1)).date()))
    forecast = read_forecast(solcast_multisite(believed, route_sites(load_route(), site_spacing_km), start, end))
    return truth, forecast


def ensemble_weeks(seed: int, first_day: str, n: int, *, skill: float = 0.6, day_spread: float = 0.08,
                   days: int = 9) -> list:
    """``n`` weeks drawn alike (clear-sky index fields K(lat, lon, t)): each shares ``skill``
    of its clouds with the one field a forecast knows and has the rest from a field of its
    own, times a day-to-day brightness of its own (an AR(1) over the days, ``day_spread``
    1-sigma: a regime lasts days, which the error model's hours do not say). Week ``m``
    takes an ``lag_s`` and a ``dim`` factor: ``weeks[m](lag_s=0.0, dim=1.0)``."""
    known = cloud_field(seed, first_day, days)
    rng = np.random.default_rng([seed, 27])
    z = rng.standard_normal((n, days + 1))
    for d in range(1, days + 1):
        z[:, d] = 0.7 * z[:, d - 1] + np.sqrt(1 - 0.7**2) * z[:, d]
    regime = np.clip(1.0 + day_spread * z, 0.5, 1.3)
    t0 = pd.Timestamp(first_day, tz="Australia/Darwin").timestamp()

    def week(m: int):
        own = cloud_field(seed * 1000 + 50_000 + m, first_day, days)

        def make(lag_s: float = 0.0, dim: float = 1.0):
            def k(lat, lon, t):
                t = np.asarray(t, dtype=float)
                day = np.clip(((t - t0) // 86400.0).astype(int), 0, days)
                mix = skill * known(lat, lon, t + lag_s) + (1.0 - skill) * own(lat, lon, t)
                return np.clip(dim * regime[m, day] * mix, 0.0, 1.0)

            return k

        return make

    return [week(m) for m in range(n)]


def member_table(weeks, first_day: str, *, days: int = 9, site_spacing_km: float = 300.0) -> dict:
    """A table of members (JSON: ``{"members": [...]}``) of ``weeks`` as Solcast-shaped
    multi-site forecasts, their P10 the members' own (none per member)."""
    from strategist.model.route import load_route

    start, end = event_window(first_day, str((pd.Timestamp(first_day) + pd.Timedelta(days=days - 1)).date()))
    sites = route_sites(load_route(), site_spacing_km)
    return {"members": [{"member": f"m{m:02d}",
                         "sites": solcast_multisite(SyntheticWeather(k=w()), sites, start, end,
                                                    percentiles=False)["sites"]}
                        for m, w in enumerate(weeks)]}


def ensemble_truth_and_forecast(seed: int, first_day: str, *, members: int = 20, bias: float = 0.0,
                                lag_h: float = 1.0, days: int = 9, site_spacing_km: float = 300.0, **kw):
    """(truth weather, ensemble forecast): ``members`` + 1 weeks of :func:`ensemble_weeks`,
    the first the truth (held out of the ensemble, its known clouds an hour late, times
    ``1 - bias``, with a wind the forecast lacks), the others the ensemble's members."""
    from strategist.model.forecast import read_forecast

    weeks = ensemble_weeks(seed, first_day, members + 1, days=days, **kw)
    truth = SyntheticWeather(k=weeks[0](lag_s=lag_h * 3600.0, dim=1.0 - bias), wind_uv=wind_field(seed, first_day),
                             name=f"a week like the ensemble's members (seed {seed}, held out, {bias:+.0%} darker)")
    table = member_table(weeks[1:], first_day, days=days, site_spacing_km=site_spacing_km)
    return truth, read_forecast(table)


def car_with_errors(vehicle, seed: int, *, drag: float = 0.15, rolling: float = 0.15, array: float = 0.15,
                    standing_w: tuple[float, float] = (0.0, 50.0)):
    """The car as it really is: its TOML's drag area, C_r and array efficiency each off by
    a seeded uniform error within +-``drag``, ``rolling``, ``array``, and a standing load
    in ``standing_w`` (W) added. Returns (vehicle, errors as a dict)."""
    rng = np.random.default_rng([seed, 23])
    e = {"drag": rng.uniform(-drag, drag), "rolling": rng.uniform(-rolling, rolling),
         "array": rng.uniform(-array, array), "standing_w": rng.uniform(*standing_w)}
    b, a, m = vehicle.body, vehicle.array, vehicle.motor
    true = vehicle.model_copy(update={
        "name": f"{vehicle.name} (as it really is, seed {seed})",
        "body": b.model_copy(update={"drag_coefficient": b.drag_coefficient * (1 + e["drag"]),
                                     "rolling_resistance": b.rolling_resistance * (1 + e["rolling"]),
                                     "rolling_resistance_per_kmh": b.rolling_resistance_per_kmh * (1 + e["rolling"])}),
        "array": a.model_copy(update={"efficiency": a.efficiency * (1 + e["array"])}),
        "motor": m.model_copy(update={"auxiliary_power_w": m.auxiliary_power_w + e["standing_w"]}),
    })
    return true, e
