"""A stand-in for the truth: another weather with seeded, smooth clouds and wind.

The closed-loop simulator drives the car in it while the planner plans on a forecast
(or on the clear sky) that does not know it.
"""

from __future__ import annotations

import numpy as np

from strategist.model.weather import ClearSkyWeather, Weather

__all__ = ["PerturbedWeather"]


class PerturbedWeather:
    """Another weather with seeded, smooth clouds and wind: a stand-in for the truth.

    Irradiance is the base weather's times a cloud factor in [1 - cloud_depth, 1] that
    varies smoothly over hours and hundreds of kilometres (a sum of a few random waves,
    fixed by ``seed``); the wind blows at about ``wind_ms`` from a seeded direction that
    veers slowly. Same seed, same weather.
    """

    def __init__(self, base: Weather | None = None, *, seed: int = 0, cloud_depth: float = 0.1, wind_ms: float = 1.5,
                 waves: int = 6):
        rng = np.random.default_rng(seed)
        self.base = base or ClearSkyWeather()
        self.name = f"perturbed {getattr(self.base, 'name', 'weather')} (seed {seed})"
        self.cloud_depth = float(cloud_depth)
        self.wind_ms = float(wind_ms)
        # Waves in time (periods 2-30 h) and space (wavelengths 150-1500 km).
        self._w = rng.uniform(2 * np.pi / (30 * 3600), 2 * np.pi / (2 * 3600), waves)
        self._k = rng.uniform(2 * np.pi / 1500.0, 2 * np.pi / 150.0, (waves, 2)) * rng.choice([-1, 1], (waves, 2))
        self._phase = rng.uniform(0, 2 * np.pi, waves)
        self._dir0 = rng.uniform(0, 360)
        self._veer = rng.uniform(-30, 30)

    def _field(self, latitude, longitude, times) -> np.ndarray:
        t = np.asarray(times.asi8, dtype=float) / {"ns": 1e9, "us": 1e6, "ms": 1e3, "s": 1.0}[times.unit]
        x = np.stack([np.asarray(latitude, dtype=float) * 111.0, np.asarray(longitude, dtype=float) * 100.0], axis=-1)
        waves = np.sin(t[:, None] * self._w + x @ self._k.T + self._phase)
        return np.clip(0.5 + 0.5 * waves.mean(axis=1) * np.sqrt(len(self._w)), 0.0, 1.0)

    def irradiance(self, latitude, longitude, times, solar_position):
        irr = self.base.irradiance(latitude, longitude, times, solar_position)
        f = 1.0 - self.cloud_depth * self._field(latitude, longitude, times)
        # Clouds take the beam first; the diffuse part rises a little as the beam falls.
        dni = irr["dni"] * f**2
        dhi = irr["dhi"] * (1.0 + 0.5 * (1.0 - f))
        ghi = irr["ghi"] * f
        return {"ghi": ghi, "dni": dni, "dhi": np.minimum(dhi, np.maximum(ghi, 0.0))}

    def wind(self, latitude, longitude, times):
        f = self._field(np.asarray(latitude) + 7.0, np.asarray(longitude) - 3.0, times)
        speed = self.wind_ms * (0.5 + f)
        direction = np.mod(self._dir0 + self._veer * (2 * f - 1), 360.0)
        return speed, direction

    def air_temperature(self, latitude, longitude, times):
        return None
