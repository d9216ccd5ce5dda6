"""Nowcast: correct the forecast's sun by what the car's own array measured lately.

A forecast (clear sky by default) is most wrong about the next few hours when the day
has already turned out cloudier, or hazier, than forecast. The car measures that: its
array power. Over the last driving hours the ratio of measured to modelled array power
(the modelled power from the planning weather through the same panel model as the
plan, :func:`strategist.model.solar.array_power_driving`) is the sun factor; the re-plan then
believes the forecast's irradiance times a factor that starts there and relaxes back to
the forecast with a time constant of hours (clouds move on), until the next driving day
opens: tomorrow is the forecast's again. Array power is linear in irradiance, so one
factor scales all three components, and the NLP needs no tables of its own for a nowcast
(:mod:`strategist.model.sun_scale`).

Without array-power telemetry nothing changes: the plan believes the forecast.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pandas as pd

from strategist.config import VehicleConfig
from strategist.model.solar import array_power_driving, sky_at
from strategist.model.weather import Weather

__all__ = ["ArraySamples", "NowcastWeather", "sun_factor", "nowcast_weather"]

MIN_SAMPLES = 20
"""Fewer measurements than this (a few minutes of driving) say nothing yet."""
MIN_MODELLED_J = 50.0 * 600.0
"""Modelled array energy over the window below this (dawn, dusk): no factor, J."""
FACTOR_RANGE = (0.2, 1.3)
"""Measured / modelled is clipped here: beyond it the sensor, not the sky, is wrong."""
DEAD_BAND = 0.03
"""A factor this close to 1 is the forecast's own accuracy: plan on the forecast."""


@dataclass(frozen=True)
class ArraySamples:
    """Array power measured while driving: epoch seconds, distance along the route (m),
    array power (W); in time order."""

    time_s: np.ndarray
    distance_m: np.ndarray
    power_w: np.ndarray

    def __len__(self) -> int:
        return len(self.time_s)


def sun_factor(samples: ArraySamples | None, route, weather: Weather, vehicle: VehicleConfig) -> float | None:
    """Measured over modelled array energy of the samples (dimensionless), or None when
    there are too few samples or too little sun to tell.

    The samples are weighted as the energy integral (trapezoid in time), so uneven
    telemetry rates do not bias the ratio.
    """
    if samples is None or len(samples) < MIN_SAMPLES:
        return None
    t = np.asarray(samples.time_s, dtype=float)
    s = np.asarray(samples.distance_m, dtype=float)
    times = pd.DatetimeIndex(pd.to_datetime(t, unit="s", utc=True))
    lat, lon = route.position_at(s)
    ahead = np.minimum(s + 50.0, route.length_m)
    heading = route.heading_between(np.maximum(ahead - 100.0, 0.0), ahead)
    modelled = array_power_driving(sky_at(weather, lat, lon, times), vehicle, heading)
    w = np.zeros(len(t))
    dt = np.diff(t)
    dt = np.where(dt > 600.0, 0.0, dt)  # a gap (a stop, the night) is no measurement
    w[:-1] += 0.5 * dt
    w[1:] += 0.5 * dt
    e_model = float(np.sum(w * modelled))
    if e_model < MIN_MODELLED_J:
        return None
    ratio = float(np.sum(w * np.asarray(samples.power_w, dtype=float))) / e_model
    return float(np.clip(ratio, *FACTOR_RANGE))


class NowcastWeather:
    """A weather's irradiance times ``1 + (factor - 1) exp(-(t - since) / decay_s)`` for
    t after ``since`` (``factor`` before it) and before ``until`` (1 from then on); wind
    and temperature unchanged.

    Parameters
    ----------
    base : Weather
    factor : float
        Measured / modelled array power at ``since`` (dimensionless).
    since : pandas.Timestamp
        When the factor was measured (the newest sample).
    decay_s : float
        Time constant of the return to the base forecast, s.
    until : pandas.Timestamp, optional
        When the base forecast holds again (the next driving day's open; None: never).
    """

    def __init__(self, base: Weather, factor: float, since: pd.Timestamp, decay_s: float,
                 until: pd.Timestamp | None = None):
        self.base = base
        self.factor = float(factor)
        self.since = pd.Timestamp(since)
        self.decay_s = float(decay_s)
        self.until = None if until is None else pd.Timestamp(until)
        self.name = f"{getattr(base, 'name', 'forecast')}, sun x{self.factor:.2f} now (array power nowcast)"

    def scale(self, times: pd.DatetimeIndex) -> np.ndarray:
        """The factor on the base irradiance at ``times`` (dimensionless)."""
        times = pd.DatetimeIndex(times)
        age = (times - self.since).total_seconds().to_numpy()
        g = 1.0 + (self.factor - 1.0) * np.exp(-np.maximum(age, 0.0) / self.decay_s)
        return g if self.until is None else np.where(times < self.until, g, 1.0)

    def irradiance(self, latitude, longitude, times, solar_position):
        irr = self.base.irradiance(latitude, longitude, times, solar_position)
        g = self.scale(times)
        return {k: np.asarray(irr[k], dtype=float) * g for k in ("ghi", "dni", "dhi")}

    def wind(self, latitude, longitude, times):
        return self.base.wind(latitude, longitude, times)

    def air_temperature(self, latitude, longitude, times):
        return self.base.air_temperature(latitude, longitude, times)


def nowcast_weather(base: Weather, samples: ArraySamples | None, route, vehicle: VehicleConfig, decay_s: float,
                    now: pd.Timestamp, until: pd.Timestamp | None = None) -> tuple[Weather, float | None]:
    """The weather a re-plan made at ``now`` should believe, and the measured sun factor
    (None: none).

    The base weather itself when there is no factor, or what is left of it at ``now``
    (yesterday's clouds by this morning) is within :data:`DEAD_BAND` of 1, or
    ``decay_s`` is 0 (nowcast off). ``until``: when the forecast holds again (the next
    driving day's open; see :class:`NowcastWeather`)."""
    if decay_s <= 0:
        return base, None
    f = sun_factor(samples, route, base, vehicle)
    if f is None or samples is None:  # (no samples: no factor)
        return base, None
    since = pd.Timestamp(float(samples.time_s[-1]), unit="s", tz="UTC")
    weather = NowcastWeather(base, f, since, decay_s, until)
    if abs(weather.scale(pd.DatetimeIndex([pd.Timestamp(now)]))[0] - 1.0) < DEAD_BAND:
        return base, f
    return weather, f
