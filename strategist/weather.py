"""Weather: what the sky and the air do at given places and times.

A weather source is anything with the methods of :class:`Weather`, evaluated pointwise on
equal-length arrays of latitude, longitude and time. The planner never looks inside one:
clear sky (the embedded default), a Solcast or an Open-Meteo forecast all reach the
solver the same way, through the tables of :mod:`strategist.tables`.
"""

from __future__ import annotations

from functools import lru_cache
from typing import Protocol, runtime_checkable

import numpy as np
import pandas as pd
import pvlib

__all__ = ["Weather", "ClearSkyWeather", "linke_turbidity"]


@runtime_checkable
class Weather(Protocol):
    """A source of irradiance, wind and air temperature along the route."""

    name: str

    def irradiance(self, latitude, longitude, times: pd.DatetimeIndex, solar_position: pd.DataFrame) -> dict[str, np.ndarray]:
        """Global horizontal, direct normal and diffuse horizontal irradiance, W/m2.

        Parameters
        ----------
        latitude, longitude : array
            Degrees, one per time.
        times : pandas.DatetimeIndex
            Timezone-aware instants (not period labels).
        solar_position : pandas.DataFrame
            pvlib solar position at those places and times (``apparent_zenith``, ...).

        Returns
        -------
        dict with arrays ``ghi``, ``dni``, ``dhi``.
        """

    def wind(self, latitude, longitude, times: pd.DatetimeIndex) -> tuple[np.ndarray, np.ndarray] | None:
        """10 m wind speed (m/s) and the direction it blows *from* (deg from north); None: calm."""

    def air_temperature(self, latitude, longitude, times: pd.DatetimeIndex) -> np.ndarray | None:
        """Air temperature at 2 m, degC; None: use the vehicle's standard air density."""


@lru_cache(maxsize=4096)
def _turbidity_year(lat_node: float, lon_node: float) -> np.ndarray:
    # pvlib's monthly climatology interpolated to days; one h5 read per grid node.
    days = pd.date_range("2001-01-01", periods=366, freq="1D", tz="UTC")
    return pvlib.clearsky.lookup_linke_turbidity(days, lat_node, lon_node).to_numpy()


TURBIDITY_GRID_DEG = 0.25


def linke_turbidity(latitude, longitude, times: pd.DatetimeIndex) -> np.ndarray:
    """Linke turbidity from pvlib's climatology, per point, daily.

    pvlib's map is a nearest-cell lookup, so the clear sky would jump at cell edges (a
    few percent of the low-sun energy a parked car collects). We sample it on a
    0.25 degree grid and interpolate bilinearly between the grid nodes instead.
    """
    step = TURBIDITY_GRID_DEG
    lat = np.broadcast_to(np.asarray(latitude, dtype=float), (len(times),))
    lon = np.broadcast_to(np.asarray(longitude, dtype=float), (len(times),))
    doy = np.asarray(times.tz_convert("UTC").day_of_year) - 1
    i0, j0 = np.floor(lat / step).astype(np.int64), np.floor(lon / step).astype(np.int64)
    fy, fx = lat / step - i0, lon / step - j0
    out = np.zeros(len(doy))
    for di, dj, w in ((0, 0, (1 - fy) * (1 - fx)), (1, 0, fy * (1 - fx)), (0, 1, (1 - fy) * fx), (1, 1, fy * fx)):
        key = (i0 + di + 1000) * 10000 + (j0 + dj + 1000)
        uniq, inverse = np.unique(key, return_inverse=True)
        inverse = inverse.ravel()
        for k, u in enumerate(uniq):
            sel = inverse == k
            node_lat = np.clip((u // 10000 - 1000) * step, -90.0, 90.0)
            node_lon = ((u % 10000 - 1000) * step + 180.0) % 360.0 - 180.0
            out[sel] += w[sel] * _turbidity_year(float(node_lat), float(node_lon))[doy[sel]]
    return out


class ClearSkyWeather:
    """Cloudless sky from pvlib: Ineichen-Perez clear-sky model with Linke turbidity
    from pvlib's bundled climatology (works offline); calm air, standard density.

    Parameters
    ----------
    altitude_m : float or callable, optional
        Site altitude for the clear-sky model; a callable ``f(lat, lon) -> m``, or a
        constant. Default 0 m (the Stuart Highway lies at 0-700 m; the model's altitude
        correction is a few percent).
    """

    name = "clear sky (pvlib Ineichen)"

    def __init__(self, altitude_m=0.0):
        self._altitude = altitude_m

    def irradiance(self, latitude, longitude, times, solar_position):
        lat = np.asarray(latitude, dtype=float)
        lon = np.asarray(longitude, dtype=float)
        alt = self._altitude(lat, lon) if callable(self._altitude) else np.full(lat.shape, float(self._altitude))
        zen = solar_position["apparent_zenith"].to_numpy()
        with np.errstate(divide="ignore", invalid="ignore"):  # the sun below the horizon gives NaN: 0 W/m2
            am_rel = pvlib.atmosphere.get_relative_airmass(zen)
            am_abs = pvlib.atmosphere.get_absolute_airmass(am_rel, pvlib.atmosphere.alt2pres(alt))
            tl = linke_turbidity(lat, lon, times)
            dni_extra = pvlib.irradiance.get_extra_radiation(times).to_numpy()
            cs = pvlib.clearsky.ineichen(zen, am_abs, tl, altitude=alt, dni_extra=dni_extra)
        return {k: np.nan_to_num(np.asarray(cs[k], dtype=float), nan=0.0) for k in ("ghi", "dni", "dhi")}

    def wind(self, latitude, longitude, times):
        return None

    def air_temperature(self, latitude, longitude, times):
        return None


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
