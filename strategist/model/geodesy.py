"""Distances and bearings on the WGS84 ellipsoid (pyproj's geodesics), vectorised.

The one place the project measures the Earth: the route's distances and headings, the
forecast's distances to its sites.
"""

from __future__ import annotations

from functools import lru_cache

import numpy as np

__all__ = ["geodesic_distance_m", "geodesic_azimuth_deg", "wgs84"]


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


def geodesic_azimuth_deg(lat1, lon1, lat2, lon2) -> np.ndarray:
    """Forward azimuth from point 1 to point 2, degrees clockwise from north in [0, 360)."""
    az, _, _ = wgs84().inv(np.asarray(lon1, float), np.asarray(lat1, float),
                           np.asarray(lon2, float), np.asarray(lat2, float))
    return np.mod(np.asarray(az, dtype=float), 360.0)
