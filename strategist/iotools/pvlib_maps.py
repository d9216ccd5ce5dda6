"""Readers of the global maps pvlib ships (``pvlib/data``), many points per read.

pvlib's :func:`pvlib.location.lookup_altitude` and
:func:`pvlib.clearsky.lookup_linke_turbidity` open their HDF5 file and decompress a
chunk for every single point: a route's 1500 altitudes or a forecast's few hundred
turbidity nodes took a second or two. These read the block of the map that covers all
the points at once and give the same values (``tests/test_physics.py`` compares them
with pvlib's own, point by point).

Both maps are 2160 x 4320 cells of 5 arc-minutes, rows from 90 N to 90 S and columns
from 180 W to 180 E (pvlib's documentation of ``LinkeTurbidities.h5``):
``Altitude.h5`` holds ``Altitude`` (uint8: 28 m steps from -450 m, 255 no data),
``LinkeTurbidities.h5`` holds ``LinkeTurbidity`` (uint8, 20 x the monthly Linke
turbidity, January to December).
"""

from __future__ import annotations

import calendar
from pathlib import Path

import h5py
import numpy as np
import pandas as pd
import pvlib

__all__ = ["altitude_m", "linke_turbidity_days"]

_DATA = Path(pvlib.__file__).parent / "data"
_ROWS, _COLS = 2160, 4320


def _index(degrees, coordinate: str) -> np.ndarray:
    """The map cell of each latitude or longitude (pvlib's ``_degrees_to_index``:
    the nearest cell centre, half a cell of slack at the map's edges)."""
    lo, hi, n = (90.0, -90.0, _ROWS) if coordinate == "latitude" else (-180.0, 180.0, _COLS)
    scale = n / (hi - lo)
    index = (np.asarray(degrees, dtype=float) - (lo + 0.5 / scale)) * scale
    if np.any(index > n - 1 + 0.500001) or np.any(index < -0.500001):
        raise ValueError(f"a {coordinate} is out of range ({min(lo, hi):g}, {max(lo, hi):g})")
    return np.clip(np.around(index), 0, n - 1).astype(np.int64)


def _cells(path: Path, name: str, latitude, longitude) -> np.ndarray:
    """The map's values at each point's cell, from one read of the block covering them."""
    i, j = _index(latitude, "latitude"), _index(longitude, "longitude")
    with h5py.File(path, "r") as f:
        block = f[name][i.min():i.max() + 1, j.min():j.max() + 1]
    return block[i - i.min(), j - j.min()]


def altitude_m(latitude, longitude) -> np.ndarray:
    """Altitude (m) of each place in pvlib's low-resolution map, as
    :func:`pvlib.location.lookup_altitude` gives it (no data: 0 m)."""
    lat = np.atleast_1d(np.asarray(latitude, dtype=float))
    lon = np.atleast_1d(np.asarray(longitude, dtype=float))
    if len(lat) == 0:
        return np.zeros(0)
    raw = _cells(_DATA / "Altitude.h5", "Altitude", lat, lon).astype(float)
    return np.where(raw == 255, 0.0, raw * 28.0 - 450.0)


_MDAYS = [0] + [calendar.monthrange(2001, m)[1] for m in range(1, 13)]
"""Days of each month of a common year (calendar.mdays, which typeshed does not know)."""


def _month_middles(year: int) -> np.ndarray:
    """Day of year of each month's middle, with December before and January after."""
    mdays = np.array(_MDAYS[1:], dtype=float)
    ydays = 365
    if calendar.isleap(year):
        mdays[1] += 1
        ydays = 366
    return np.concatenate([[-_MDAYS[-1] / 2.0], np.cumsum(mdays) - mdays / 2.0,
                           [ydays + _MDAYS[1] / 2.0]])


def linke_turbidity_days(latitude, longitude) -> np.ndarray:
    """Linke turbidity at each place on the 366 days from 1 January 2001 (a common year,
    then 1 January 2002), shape (places, 366): the map's monthly values interpolated to
    days between the months' middles, as :func:`pvlib.clearsky.lookup_linke_turbidity`
    does for those dates."""
    lat = np.atleast_1d(np.asarray(latitude, dtype=float))
    lon = np.atleast_1d(np.asarray(longitude, dtype=float))
    if len(lat) == 0:
        return np.zeros((0, 366))
    monthly = _cells(_DATA / "LinkeTurbidities.h5", "LinkeTurbidity", lat, lon).astype(float)
    padded = np.concatenate([monthly[:, -1:], monthly, monthly[:, :1]], axis=1)
    doy = np.asarray(pd.date_range("2001-01-01", periods=366, freq="1D").dayofyear, dtype=float)
    middles = _month_middles(2001)
    return np.stack([np.interp(doy, middles, row) for row in padded]) / 20.0
