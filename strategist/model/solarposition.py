"""The sun's position (NREL SPA) for many places and times at once.

pvlib's :func:`pvlib.solarposition.spa_python` evaluates the whole SPA at every point:
the heliocentric series and the nutation (the costly part, hundreds of periodic terms)
depend on the time only, yet a forward simulation of a race asks for 30 000 points and a
table build for every place at every sample, each at its own time. Here the sun's
geocentric place (right ascension, declination, nutation, distance) is evaluated with
pvlib's own SPA functions (:mod:`pvlib.spa`) on an hourly grid and interpolated to each
time (they change by about a degree a day and smoothly: linear interpolation over an hour
is off by about 1e-6 deg); the Earth's rotation (sidereal time), the hour angle, the
parallax, the refraction and the angles at each place are evaluated exactly, point by
point, as in SPA. Over a span of more than :data:`MAX_SPAN_DAYS` it is pvlib's SPA as is.
"""

from __future__ import annotations

import numpy as np
import pandas as pd
import pvlib
from pvlib import spa

__all__ = ["spa_position", "GRID_S", "MAX_SPAN_DAYS", "SPA_VERSION"]

GRID_S = 3600.0
"""Spacing of the times where the sun's geocentric place is evaluated, s."""
MAX_SPAN_DAYS = 400.0
"""Longer spans than this go to pvlib's SPA point by point."""
PRESSURE_MBAR = 1013.25  # pvlib's default (sea level), as get_solarposition
TEMPERATURE_C = 12.0
ATMOS_REFRACT_DEG = 0.5667
SPA_VERSION = f"spa-1 pvlib {pvlib.__version__}"
"""Names what :func:`spa_position` computes, for caches of it: change it with the method."""


def _geocentric(unixtime: np.ndarray, delta_t: float) -> dict:
    """The time-only part of SPA (Reda and Andreas 2004, steps 3.1-3.8) at ``unixtime``."""
    jd = spa.julian_day(unixtime)
    jde = spa.julian_ephemeris_day(jd, delta_t)
    jce = spa.julian_ephemeris_century(jde)
    jme = spa.julian_ephemeris_millennium(jce)
    R = spa.heliocentric_radius_vector(jme)
    theta = spa.geocentric_longitude(spa.heliocentric_longitude(jme))
    beta = spa.geocentric_latitude(spa.heliocentric_latitude(jme))
    x = [spa.mean_elongation(jce), spa.mean_anomaly_sun(jce), spa.mean_anomaly_moon(jce),
         spa.moon_argument_latitude(jce), spa.moon_ascending_longitude(jce)]
    nutation = np.empty((2, len(jd)))
    spa.longitude_obliquity_nutation(jce, *x, nutation)
    delta_psi, delta_epsilon = nutation
    epsilon = spa.true_ecliptic_obliquity(spa.mean_ecliptic_obliquity(jme), delta_epsilon)
    lamd = spa.apparent_sun_longitude(theta, delta_psi, spa.aberration_correction(R))
    alpha = spa.geocentric_sun_right_ascension(lamd, epsilon, beta)
    delta = spa.geocentric_sun_declination(lamd, epsilon, beta)
    return {"R": R, "delta_psi": delta_psi, "epsilon": epsilon, "alpha": np.unwrap(alpha, period=360.0),
            "delta": delta}


def spa_position(latitude, longitude, times: pd.DatetimeIndex) -> pd.DataFrame:
    """Apparent zenith and azimuth (degrees, pvlib's conventions and defaults: sea level,
    12 degC) of the sun at each place and time, as :func:`pvlib.solarposition.spa_python`
    gives them to within about 1e-5 deg.

    Parameters
    ----------
    latitude, longitude : array
        Degrees, one per time (or scalars).
    times : pandas.DatetimeIndex
        Timezone-aware instants.

    Returns
    -------
    DataFrame indexed by ``times`` with ``apparent_zenith``, ``zenith`` and ``azimuth``.
    """
    times = pd.DatetimeIndex(times)
    n = len(times)
    lat = np.broadcast_to(np.asarray(latitude, dtype=float), (n,))
    lon = np.broadcast_to(np.asarray(longitude, dtype=float), (n,))
    if n == 0:
        return pd.DataFrame({"apparent_zenith": [], "zenith": [], "azimuth": []}, index=times)
    unixtime = times.as_unit("ns").asi8 / 1e9  # pandas keeps times in s, ms, us or ns
    t0, t1 = float(unixtime.min()), float(unixtime.max())
    if (t1 - t0) / 86400.0 > MAX_SPAN_DAYS:
        pos = pvlib.solarposition.spa_python(times, lat, lon)
        return pos[["apparent_zenith", "zenith", "azimuth"]]
    utc = times.tz_convert("UTC")
    delta_t = float(spa.calculate_deltat(utc.year[0], utc.month[0]))
    grid = np.arange(np.floor(t0 / GRID_S) * GRID_S, t1 + 2 * GRID_S, GRID_S)
    geo = {k: np.interp(unixtime, grid, v) for k, v in _geocentric(grid, delta_t).items()}
    # The Earth's rotation, exactly at each time (eq. 12-14), then the place's angles.
    jd = spa.julian_day(unixtime)
    v = spa.apparent_sidereal_time(spa.mean_sidereal_time(jd, spa.julian_century(jd)), geo["delta_psi"],
                                   geo["epsilon"])
    alpha, delta = np.mod(geo["alpha"], 360.0), geo["delta"]
    H = spa.local_hour_angle(v, lon, alpha)
    xi = spa.equatorial_horizontal_parallax(geo["R"])
    u = spa.uterm(lat)
    x, y = spa.xterm(u, lat, 0.0), spa.yterm(u, lat, 0.0)
    delta_alpha = spa.parallax_sun_right_ascension(x, xi, H, delta)
    delta_prime = spa.topocentric_sun_declination(delta, x, y, xi, delta_alpha, H)
    H_prime = spa.topocentric_local_hour_angle(H, delta_alpha)
    e0 = spa.topocentric_elevation_angle_without_atmosphere(lat, delta_prime, H_prime)
    e = spa.topocentric_elevation_angle(e0, spa.atmospheric_refraction_correction(PRESSURE_MBAR, TEMPERATURE_C, e0,
                                                                                  ATMOS_REFRACT_DEG))
    azimuth = spa.topocentric_azimuth_angle(spa.topocentric_astronomers_azimuth(H_prime, delta_prime, lat))
    return pd.DataFrame({"apparent_zenith": spa.topocentric_zenith_angle(e),
                         "zenith": spa.topocentric_zenith_angle(e0), "azimuth": azimuth}, index=times)
