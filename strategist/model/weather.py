"""Weather: what the sky and the air do at given places and times.

A weather source is anything with the methods of :class:`Weather`, evaluated pointwise on
equal-length arrays of latitude, longitude and time. The planner never looks inside one:
clear sky (the embedded default), a Solcast or an Open-Meteo forecast all reach the
solver the same way, through the tables of :mod:`strategist.model.tables`.
"""

from __future__ import annotations

import threading
from typing import Protocol, runtime_checkable

import numpy as np
import pandas as pd
import pvlib

from strategist.iotools.pvlib_maps import linke_turbidity_days

__all__ = ["Weather", "ClearSkyWeather", "ScaledWeather", "linke_turbidity", "extra_radiation", "wind_components",
           "wind_from_components", "tailwind"]


@runtime_checkable
class Weather(Protocol):
    """A source of irradiance, wind and air temperature along the route."""

    name: str

    def irradiance(self, latitude, longitude, times: pd.DatetimeIndex,
                   solar_position: pd.DataFrame) -> dict[str, np.ndarray]:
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


TURBIDITY_GRID_DEG = 0.25


class _TurbidityNodes:
    """pvlib's monthly Linke turbidity, interpolated to days, at the 0.25 degree grid
    nodes asked for so far (read once, all new nodes in one read of pvlib's map): a
    sorted key per node and its year of daily values, looked up for thousands of points
    at once."""

    def __init__(self):
        self._lock = threading.Lock()
        self._keys = np.zeros(0, dtype=np.int64)
        self._years = np.zeros((0, 366))

    @staticmethod
    def key(i_lat, j_lon) -> np.ndarray:
        return (np.asarray(i_lat, dtype=np.int64) + 1000) * 10000 + (np.asarray(j_lon, dtype=np.int64) + 1000)

    @staticmethod
    def _years_at(keys: np.ndarray) -> np.ndarray:
        step = TURBIDITY_GRID_DEG
        lat = np.clip((keys // 10000 - 1000) * step, -90.0, 90.0)
        lon = ((keys % 10000 - 1000) * step + 180.0) % 360.0 - 180.0
        return linke_turbidity_days(lat, lon)

    def at(self, keys: np.ndarray, day_of_year0: np.ndarray) -> np.ndarray:
        """The turbidity at nodes ``keys`` on days ``day_of_year0`` (0 = 1 January)."""
        with self._lock:
            missing = np.setdiff1d(keys, self._keys)
            if len(missing):
                keys_all = np.concatenate([self._keys, missing])
                years = np.concatenate([self._years, self._years_at(missing)])
                order = np.argsort(keys_all)
                self._keys, self._years = keys_all[order], years[order]
            return self._years[np.searchsorted(self._keys, keys), day_of_year0]


_TURBIDITY = _TurbidityNodes()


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
        out += w * _TURBIDITY.at(_TurbidityNodes.key(i0 + di, j0 + dj), doy)
    return out


def extra_radiation(times: pd.DatetimeIndex) -> np.ndarray:
    """Extraterrestrial normal irradiance, W/m2 (pvlib's ``get_extra_radiation``,
    Spencer), one value per instant: evaluated once per distinct day of year (in UTC,
    as pvlib reads it)."""
    days, inverse = np.unique(np.asarray(times.tz_convert("UTC").dayofyear), return_inverse=True)
    return np.asarray(pvlib.irradiance.get_extra_radiation(days.astype(float)), dtype=float)[inverse.ravel()]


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
            dni_extra = extra_radiation(times)
            cs = pvlib.clearsky.ineichen(zen, am_abs, tl, altitude=alt, dni_extra=dni_extra)
        return {k: np.nan_to_num(np.asarray(cs[k], dtype=float), nan=0.0) for k in ("ghi", "dni", "dhi")}

    def wind(self, latitude, longitude, times):
        return None

    def air_temperature(self, latitude, longitude, times):
        return None


class ScaledWeather:
    """Another weather's irradiance times a constant ``factor`` (a forecast's learned bias:
    the sun a forecast promised over the sun the car measured); wind and temperature as
    the base's. ``base`` stays reachable (the forecast's own quantiles, its sites)."""

    def __init__(self, base: Weather, factor: float):
        self.base = base
        self.factor = float(factor)
        self.name = f"{getattr(base, 'name', 'weather')}, sun x{self.factor:.3f} (learned bias)"
        self.has_wind = getattr(base, "has_wind", False)

    def irradiance(self, latitude, longitude, times, solar_position):
        irr = self.base.irradiance(latitude, longitude, times, solar_position)
        return {k: np.asarray(irr[k], dtype=float) * self.factor for k in ("ghi", "dni", "dhi")}

    def wind(self, latitude, longitude, times):
        return self.base.wind(latitude, longitude, times)

    def air_temperature(self, latitude, longitude, times):
        return self.base.air_temperature(latitude, longitude, times)


# ------------------------------------------------------------------ wind geometry
def wind_components(speed_ms, from_deg) -> tuple[np.ndarray, np.ndarray]:
    """The air's velocity east and north, m/s, of a wind of ``speed_ms`` blowing *from*
    ``from_deg`` (degrees clockwise from north, the meteorological convention)."""
    frm = np.radians(np.asarray(from_deg, dtype=float))
    speed = np.asarray(speed_ms, dtype=float)
    return -speed * np.sin(frm), -speed * np.cos(frm)


def wind_from_components(u_east_ms, v_north_ms) -> tuple[np.ndarray, np.ndarray]:
    """Speed (m/s) and direction it blows from (degrees from north) of the air's velocity."""
    u, v = np.asarray(u_east_ms, dtype=float), np.asarray(v_north_ms, dtype=float)
    return np.hypot(u, v), np.degrees(np.arctan2(-u, -v)) % 360.0


def tailwind(u_east, v_north, heading_deg):
    """The air's velocity (or its integral) projected on a heading (degrees clockwise from
    north): positive behind the car."""
    h = np.radians(np.asarray(heading_deg, dtype=float))
    return u_east * np.sin(h) + v_north * np.cos(h)


def crosswind(u_east, v_north, heading_deg):
    """The air's velocity (or its integral) across a heading, positive from the car's
    left to its right (only its size matters: a car's drag is symmetric in yaw)."""
    h = np.radians(np.asarray(heading_deg, dtype=float))
    return u_east * np.cos(h) - v_north * np.sin(h)
