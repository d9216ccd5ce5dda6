"""Distances, bearings and Earth-centred positions on the WGS84 ellipsoid (pyproj's
geodesics), vectorised.

The one place the project measures the Earth: the route's distances and headings, the
forecast's distances to its sites.
"""

from __future__ import annotations

import math
from functools import lru_cache

import numpy as np

__all__ = ["geodesic_distance_m", "geodesic_distance_nearest_m", "geodesic_azimuth_deg", "wgs84", "ecef_m", "ecef_up"]

MEAN_RADIUS_M = 6371008.8
"""The Earth's mean radius (IUGG), for the sphere that picks the nearest points."""
SPHERE_ERROR = 0.01
"""A bound on the relative difference of great-circle distances on that sphere from
WGS84 geodesics (at most about 0.56 %)."""


WGS84_A_M = 6378137.0
"""WGS84's semi-major axis, m."""
WGS84_F = 1.0 / 298.257223563
"""WGS84's flattening."""
_E2 = WGS84_F * (2.0 - WGS84_F)


def ecef_m(lat_deg, lon_deg) -> np.ndarray:
    """Earth-centred, Earth-fixed coordinates (m) of points on the WGS84 surface, shape (..., 3)
    (the route matcher's projections)."""
    la = np.radians(np.asarray(lat_deg, dtype=float))
    lo = np.radians(np.asarray(lon_deg, dtype=float))
    sl, cl = np.sin(la), np.cos(la)
    n = WGS84_A_M / np.sqrt(1.0 - _E2 * sl * sl)
    return np.stack([n * cl * np.cos(lo), n * cl * np.sin(lo), n * (1.0 - _E2) * sl], axis=-1)


def ecef_up(lat_deg: float, lon_deg: float) -> tuple[np.ndarray, np.ndarray]:
    """ECEF position (m) and local vertical (unit normal) of one surface point."""
    la, lo = math.radians(lat_deg), math.radians(lon_deg)
    sl, cl, so, co = math.sin(la), math.cos(la), math.sin(lo), math.cos(lo)
    n = WGS84_A_M / math.sqrt(1.0 - _E2 * sl * sl)
    return (np.array([n * cl * co, n * cl * so, n * (1.0 - _E2) * sl]),
            np.array([cl * co, cl * so, sl]))


@lru_cache(maxsize=1)
def wgs84():
    """The WGS84 ellipsoid's geodesics (a ``pyproj.Geod``, made once)."""
    import pyproj

    return pyproj.Geod(ellps="WGS84")


def geodesic_distance_m(lat1, lon1, lat2, lon2) -> np.ndarray:
    """WGS84 geodesic distance between points, metres (vectorised, broadcasting)."""
    lat1, lon1, lat2, lon2 = np.broadcast_arrays(*(np.asarray(a, dtype=float) for a in (lat1, lon1, lat2, lon2)))
    _, _, dist = wgs84().inv(lon1.ravel(), lat1.ravel(), lon2.ravel(), lat2.ravel())
    return np.asarray(dist, dtype=float).reshape(lat1.shape)


def _unit_vectors(lat, lon) -> np.ndarray:
    la, lo = np.radians(np.asarray(lat, dtype=float)), np.radians(np.asarray(lon, dtype=float))
    return np.stack([np.cos(la) * np.cos(lo), np.cos(la) * np.sin(lo), np.sin(la)], axis=-1)


def geodesic_distance_nearest_m(lat, lon, lat2, lon2, k: int) -> np.ndarray:
    """WGS84 geodesic distance from each point (``lat``, ``lon``: 1-d) to each of the
    points 2 (1-d), metres, shape (points, points 2), computed exactly for each point's
    ``k`` nearest points 2 (and any as near as they, within the sphere's error) and
    infinite for the others.

    Where only the nearest few matter (a forecast's site weights), this spends the
    geodesics on those: the sphere's great circles pick them, with a margin wider than
    the sphere's error, so every one of the ``k`` nearest on the ellipsoid is among them.
    """
    lat, lon, lat2, lon2 = (np.asarray(x, dtype=float) for x in (lat, lon, lat2, lon2))
    if len(lat2) <= k:
        return geodesic_distance_m(lat[:, None], lon[:, None], lat2[None, :], lon2[None, :])
    chord = np.linalg.norm(_unit_vectors(lat, lon)[:, None, :] - _unit_vectors(lat2, lon2)[None, :, :], axis=2)
    sphere = 2.0 * MEAN_RADIUS_M * np.arcsin(np.clip(chord / 2.0, 0.0, 1.0))
    kth = np.partition(sphere, k - 1, axis=1)[:, k - 1:k]
    rows, cols = np.nonzero(sphere <= kth * (1.0 + SPHERE_ERROR) / (1.0 - SPHERE_ERROR) + 1.0)
    out = np.full(sphere.shape, np.inf)
    out[rows, cols] = geodesic_distance_m(lat[rows], lon[rows], lat2[cols], lon2[cols])
    return out


def geodesic_azimuth_deg(lat1, lon1, lat2, lon2) -> np.ndarray:
    """Forward azimuth from point 1 to point 2, degrees clockwise from north in [0, 360)."""
    az, _, _ = wgs84().inv(np.asarray(lon1, float), np.asarray(lat1, float),
                           np.asarray(lon2, float), np.asarray(lat2, float))
    return np.mod(np.asarray(az, dtype=float), 360.0)
