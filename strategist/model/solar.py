"""Array power from the sky (MODEL.md section 4, eq. 17-27 of the seed paper).

``P_sun = I_sun A_p eta_p`` (eq. 18) with ``I_sun`` the direct, sky-diffuse and
ground-reflected parts (eq. 19-26), which is pvlib's isotropic transposition
(:func:`pvlib.irradiance.get_total_irradiance` with ``model='isotropic'``). While driving
the array lies at the car's tilt and heading; at stops it is tilted to face the sun.

A measured array table (``array.table``: the direct beam's factor by sun elevation x
azimuth relative to the heading, canopy shading and curvature included) multiplies the
beam part of the tilted array's irradiance, read bilinearly in the table
(:class:`strategist.model.vehicle_tables.ArrayFactor`); the sky-diffuse and
ground-reflected parts stay isotropic. This is evaluated numerically where the sun is
(the NLP's cumulative tables, the forward simulation, the nowcast), never inside the
NLP, so a bilinear table needs no smoothing. The sun-facing array at stops keeps the
isotropic model (its sun is always head-on); parked without tracking it is the driving
array facing north, table included.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pandas as pd
import pvlib

from strategist.config import VehicleConfig
from strategist.model.memo import DiskMemo, PointMemo, points_key
from strategist.model.solarposition import SPA_VERSION, spa_position
from strategist.model.vehicle import battery_internal_power
from strategist.model.vehicle_tables import array_factor
from strategist.model.weather import Weather

__all__ = ["Sky", "sky_at", "solar_position", "array_power_driving", "array_power_sun_facing", "stored_charge_energy",
           "parked_stored_energy", "parked_stored_energy_spans", "parked_samples"]


@dataclass(frozen=True)
class Sky:
    """Sun position and irradiance at a set of places and times (one value each)."""

    apparent_zenith_deg: np.ndarray
    azimuth_deg: np.ndarray
    ghi: np.ndarray
    dni: np.ndarray
    dhi: np.ndarray


_POSITIONS = PointMemo()
_POSITIONS_ON_DISK = DiskMemo("sun", SPA_VERSION)
_POSITION_COLUMNS = ("apparent_zenith", "zenith", "azimuth")


def solar_position(latitude, longitude, times: pd.DatetimeIndex) -> pd.DataFrame:
    """The SPA solar position at each place and time (degrees,
    :func:`strategist.model.solarposition.spa_position`), memoised: the same grid and
    clock samples come back with every table build and speed search, and with the next
    command on the same route and dates (kept on disk)."""
    key = points_key(np.asarray(latitude, dtype=float), np.asarray(longitude, dtype=float), times.as_unit("ns").asi8)

    def compute():
        def spa():
            return spa_position(latitude, longitude, times)[list(_POSITION_COLUMNS)].to_numpy().T
        return pd.DataFrame(dict(zip(_POSITION_COLUMNS, _POSITIONS_ON_DISK.get(key, len(times), spa))), index=times)

    # A copy: a caller may write into its frame, the memo's stays as SPA gave it.
    return _POSITIONS.get(key, len(times), compute).copy()


def sky_at(weather: Weather, latitude, longitude, times: pd.DatetimeIndex) -> Sky:
    """Solar position (pvlib SPA) and the weather's irradiance, pointwise.

    Parameters
    ----------
    latitude, longitude : array
        Degrees, same length as ``times``.
    times : pandas.DatetimeIndex
        Timezone-aware instants.
    """
    lat = np.broadcast_to(np.asarray(latitude, dtype=float), (len(times),))
    lon = np.broadcast_to(np.asarray(longitude, dtype=float), (len(times),))
    pos = solar_position(lat, lon, times)
    irr = weather.irradiance(lat, lon, times, pos)
    return Sky(
        apparent_zenith_deg=pos["apparent_zenith"].to_numpy(),
        azimuth_deg=pos["azimuth"].to_numpy(),
        ghi=np.clip(irr["ghi"], 0.0, None),
        dni=np.clip(irr["dni"], 0.0, None),
        dhi=np.clip(irr["dhi"], 0.0, None),
    )


def _array_power(sky: Sky, vehicle: VehicleConfig, surface_tilt, surface_azimuth, table: bool = False) -> np.ndarray:
    """Array power at a tilt and azimuth, W; ``table``: the array table's factor on the beam."""
    arr = vehicle.array
    factor = array_factor(vehicle) if table else None
    poa = pvlib.irradiance.get_total_irradiance(
        surface_tilt=surface_tilt,
        surface_azimuth=surface_azimuth,
        solar_zenith=sky.apparent_zenith_deg,
        solar_azimuth=sky.azimuth_deg,
        dni=sky.dni,
        ghi=sky.ghi,
        dhi=sky.dhi,
        albedo=arr.albedo,
        model="isotropic",
    )
    if factor is None:
        poa = poa["poa_global"]
    else:
        rel_az = sky.azimuth_deg - np.asarray(surface_azimuth, dtype=float)
        f = factor(90.0 - sky.apparent_zenith_deg, rel_az)
        poa = np.nan_to_num(np.asarray(poa["poa_direct"], dtype=float), nan=0.0) * f + poa["poa_diffuse"]
    poa = np.nan_to_num(np.asarray(poa, dtype=float), nan=0.0)
    return np.clip(poa, 0.0, None) * arr.area_m2 * arr.efficiency * vehicle.correction.array_scale


def array_power_driving(sky: Sky, vehicle: VehicleConfig, heading_deg) -> np.ndarray:
    """Array power while driving, W: tilt ``array.tilt_deg`` facing the heading."""
    return _array_power(sky, vehicle, vehicle.array.tilt_deg, np.asarray(heading_deg, dtype=float), table=True)


def array_power_sun_facing(sky: Sky, vehicle: VehicleConfig) -> np.ndarray:
    """Array power when parked, W: tilted to face the sun (``Delta psi = 0``, tilt =
    zenith) if the car may do so, else as while driving facing north."""
    if not vehicle.array.sun_tracking_at_stops:
        return _array_power(sky, vehicle, vehicle.array.tilt_deg, 0.0, table=True)
    tilt = np.clip(sky.apparent_zenith_deg, 0.0, 90.0)
    return _array_power(sky, vehicle, tilt, sky.azimuth_deg)


def stored_charge_energy(power_w, dt_s, vehicle: VehicleConfig, axis=-1) -> np.ndarray:
    """Energy stored in the pack when the array charges it with ``power_w``, J.

    Each sample charges for ``dt_s`` through the charging resistance (eq. 6 with
    ``R_chg``); the sum runs over ``axis``.
    """
    p = np.asarray(power_w, dtype=float)
    stored = -battery_internal_power(-p, vehicle)
    return np.sum(stored * dt_s, axis=axis)


def _maybe_up(times: pd.DatetimeIndex, lat, lon) -> np.ndarray:
    """Whether the sun may be up (zenith below 96 deg by Spencer's analytic sun, which
    is within a degree of SPA) at each time and place (arrays broadcast together)."""
    utc = times.tz_convert("UTC")
    doy = np.asarray(utc.day_of_year)
    decl = pvlib.solarposition.declination_spencer71(doy)
    eot = pvlib.solarposition.equation_of_time_spencer71(doy)
    # pvlib's hour_angle, vectorised (it asks each timestamp for its UTC offset in Python):
    # 15 deg an hour from solar noon, in UTC hours (the same angle, up to whole turns).
    hours = np.asarray((utc - utc.normalize()) / pd.Timedelta(hours=1), dtype=float)
    ha = 15.0 * (hours - 12.0) + np.asarray(lon, dtype=float) + eot / 4.0
    zen = np.degrees(pvlib.solarposition.solar_zenith_analytical(np.radians(np.asarray(lat, dtype=float)),
                                                                 np.radians(ha), decl))
    return zen < 96.0


def _widen(up: np.ndarray, span: np.ndarray | None = None) -> np.ndarray:
    """``up`` with one sample of margin either side, within each span (``span``: each
    sample's span; None: all one span)."""
    prev, nxt = np.concatenate([[False], up[:-1]]), np.concatenate([up[1:], [False]])
    if span is not None:
        prev &= np.concatenate([[False], span[1:] == span[:-1]])
        nxt &= np.concatenate([span[:-1] == span[1:], [False]])
    return up | prev | nxt


def _sun_up_times(lat, lon, start: pd.Timestamp, end: pd.Timestamp, step_s: float) -> pd.DatetimeIndex:
    """Midpoints of ``step_s`` samples in [start, end] at which the sun may be up at any
    of the places (a cheap analytic pre-pass with a margin), so that SPA runs only there."""
    offs = np.arange(step_s / 2, (end - start).total_seconds(), step_s)
    times = pd.DatetimeIndex(start + pd.to_timedelta(offs, unit="s"))
    if len(times) == 0:
        return times
    lat, lon = np.atleast_1d(lat), np.atleast_1d(lon)
    pick = np.unique(np.linspace(0, len(lat) - 1, min(len(lat), 24)).astype(int))
    up = np.zeros(len(times), dtype=bool)
    for la, lo in zip(lat[pick], lon[pick]):
        up |= _maybe_up(times, la, lo)
    return times[_widen(up)]


def parked_stored_energy(weather: Weather, vehicle: VehicleConfig, latitude, longitude, start: pd.Timestamp,
                         end: pd.Timestamp, step_s: float = 300.0) -> np.ndarray:
    """Energy stored by the parked car's sun-facing array between two wall-clock
    instants, J, one value per place (midpoint rule on ``step_s`` samples).

    Used for the overnight charge (eq. 27) and, with the stop's interval, for a
    control stop's charge (eq. 32).
    """
    lat = np.atleast_1d(np.asarray(latitude, dtype=float))
    lon = np.atleast_1d(np.asarray(longitude, dtype=float))
    times = _sun_up_times(lat, lon, start, end, step_s)
    if len(times) == 0:
        return np.zeros(len(lat))
    tt = times[np.tile(np.arange(len(times)), len(lat))]
    sky = sky_at(weather, np.repeat(lat, len(times)), np.repeat(lon, len(times)), tt)
    p = array_power_sun_facing(sky, vehicle).reshape(len(lat), len(times))
    return stored_charge_energy(p, step_s, vehicle, axis=1)


def parked_stored_energy_spans(weather: Weather, vehicle: VehicleConfig, latitude, longitude, start, end,
                               step_s: float = 300.0) -> np.ndarray:
    """Energy stored by the parked car's sun-facing array over each of several spans, J:
    span ``i`` at (``latitude[i]``, ``longitude[i]``) from ``start[i]`` to ``end[i]``
    (wall-clock instants), each as :func:`parked_stored_energy` gives it.

    A forward run's camps and control stops in one evaluation of the sky: one call per
    span cost a forward run most of its time in the sky's fixed costs.
    """
    lat, lon, times, owner = parked_samples(latitude, longitude, start, end, step_s)
    if not len(times):
        return np.zeros(len(np.atleast_1d(latitude)))  # no sun in any span
    sky = sky_at(weather, lat, lon, times)
    stored = stored_charge_energy(array_power_sun_facing(sky, vehicle)[:, None], step_s, vehicle, axis=1)
    return np.bincount(owner, weights=stored, minlength=len(np.atleast_1d(latitude)))


def parked_samples(latitude, longitude, start, end, step_s: float = 300.0):
    """The samples :func:`parked_stored_energy_spans` takes: the midpoints of ``step_s``
    steps of each span at which the sun may be up there (with a sample's margin), as
    (lat, lon, times, span of each sample)."""
    lat = np.atleast_1d(np.asarray(latitude, dtype=float))
    lon = np.atleast_1d(np.asarray(longitude, dtype=float))
    none = (np.zeros(0), np.zeros(0), pd.DatetimeIndex([], tz="UTC"), np.zeros(0, dtype=int))
    # Every span's sample midpoints at once (as _sun_up_times takes them, span by span).
    start_ns = np.array([pd.Timestamp(t).value for t in start], dtype=np.int64)
    length_s = (np.array([pd.Timestamp(t).value for t in end], dtype=np.int64) - start_ns) / 1e9
    counts = np.maximum(np.ceil((length_s - step_s / 2) / step_s), 0).astype(int)
    if counts.sum() == 0:
        return none
    owner = np.repeat(np.arange(len(lat)), counts)
    first = np.concatenate([[0], np.cumsum(counts)[:-1]])
    offs_s = step_s / 2 + step_s * (np.arange(counts.sum()) - np.repeat(first, counts))
    times = pd.DatetimeIndex(start_ns[owner] + np.round(offs_s * 1e9).astype(np.int64), tz="UTC")
    up = _widen(_maybe_up(times, lat[owner], lon[owner]), owner)
    if not up.any():
        return none
    return lat[owner[up]], lon[owner[up]], times[up], owner[up]
