"""Forecast data: the neutral form every forecast reader returns, and its checks.

:class:`ForecastSite` (one place: period-mean irradiance, W/m2, and wind and air
temperature at instants) and :class:`ForecastData` (the sites of one forecast), built by
:mod:`strategist.iotools.solcast` and :mod:`strategist.iotools.openmeteo` and made into
weather by :class:`strategist.model.forecast.ForecastWeather`.
"""

from __future__ import annotations

import datetime as dt
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import pandas as pd

from ..errors import InputError

_ZERO = dt.timedelta(0)

__all__ = ["ForecastSite", "ForecastData", "check_values", "PLAUSIBLE"]

_IRRADIANCE = (0.0, 1500.0, "W/m2")
PLAUSIBLE = {
    **{k: _IRRADIANCE for k in ("ghi", "dni", "dhi", "direct_horizontal", "ghi10", "ghi90", "dni10", "dni90")},
    "wind_speed": (0.0, 80.0, "m/s"),
    "wind_direction": (0.0, 360.0, "degrees"),
    "temp_air": (-60.0, 60.0, "degC"),
}
"""Plausible range and unit of each forecast field (lo, hi, unit): beyond it the value is
in the wrong units or wrong. The one table every reader and the checks below use."""


def _utc_index(times) -> pd.DatetimeIndex:
    if isinstance(times, pd.DatetimeIndex) and times.tz is not None and times.tz.utcoffset(None) == _ZERO:
        return times  # UTC already (an ensemble's members share their times: no copy each)
    idx = pd.DatetimeIndex(times)
    return idx.tz_localize("UTC") if idx.tz is None else idx.tz_convert("UTC")


def _epoch_s(times) -> np.ndarray:
    """Unix seconds (float) of datetimes; naive ones are taken as UTC."""
    return _utc_index(times).as_unit("ns").asi8.astype(float) / 1e9


def _opt(a) -> np.ndarray | None:
    return None if a is None else np.asarray(a, dtype=float)


@dataclass(frozen=True, eq=False)
class ForecastSite:
    """One forecast location: period-mean irradiance and instantaneous wind/temperature.

    Irradiance values are means over ``[period_start[i], period_end[i]]``, W/m2. Without
    ``dni`` the beam is ``ghi - dhi``; with neither, the weather splits the GHI by a
    decomposition model (:mod:`strategist.model.decomposition`).
    Wind (10 m, m/s, direction it blows *from*, degrees from north) and air temperature
    (2 m, degC) describe the instants ``met_time`` (default: the period midpoints).
    """

    latitude: float
    longitude: float
    period_start: pd.DatetimeIndex
    period_end: pd.DatetimeIndex
    ghi: np.ndarray
    dni: np.ndarray | None = None
    dhi: np.ndarray | None = None
    ghi10: np.ndarray | None = None
    ghi90: np.ndarray | None = None
    dni10: np.ndarray | None = None
    dni90: np.ndarray | None = None
    wind_speed: np.ndarray | None = None
    wind_direction: np.ndarray | None = None
    temp_air: np.ndarray | None = None
    met_time: pd.DatetimeIndex | None = None
    name: str = ""

    def __post_init__(self):
        set_ = object.__setattr__
        set_(self, "latitude", float(self.latitude))
        set_(self, "longitude", float(self.longitude))
        set_(self, "period_start", _utc_index(self.period_start))
        set_(self, "period_end", _utc_index(self.period_end))
        for k in ("ghi", "dni", "dhi", "ghi10", "ghi90", "dni10", "dni90", "wind_speed", "wind_direction", "temp_air"):
            set_(self, k, _opt(getattr(self, k)))
        if self.met_time is None:
            mid = self.period_start + (self.period_end - self.period_start) / 2
            set_(self, "met_time", mid)
        else:
            set_(self, "met_time", _utc_index(self.met_time))

    @property
    def label(self) -> str:
        where = f"({self.latitude:.4f}, {self.longitude:.4f})"
        return f"site {self.name!r} {where}" if self.name else f"site {where}"

    @property
    def has_wind(self) -> bool:
        return self.wind_speed is not None and self.wind_direction is not None

    @property
    def has_temperature(self) -> bool:
        return self.temp_air is not None


@dataclass(frozen=True, eq=False)
class ForecastData:
    """Forecast sites from one source, validated on construction.

    Parameters
    ----------
    sites : sequence of ForecastSite
    source : str
        Where the data came from (a file name), for error messages.
    provider : str
        'solcast', 'open-meteo', ... (for the weather's name).
    members : sequence of ForecastData
        An ensemble's members (:mod:`strategist.iotools.ensemble_data`), on the same sites
        and periods; the data itself is then their mean. Empty: a single forecast.
    member_names : sequence of str
        A name for each member ('icon_seamless member 07').
    """

    sites: tuple[ForecastSite, ...]
    source: str = "forecast"
    provider: str = "forecast"
    metadata: dict[str, Any] = field(default_factory=dict)
    members: tuple["ForecastData", ...] = ()
    member_names: tuple[str, ...] = ()

    def __post_init__(self):
        object.__setattr__(self, "sites", tuple(self.sites))
        object.__setattr__(self, "members", tuple(self.members))
        object.__setattr__(self, "member_names", tuple(self.member_names))
        if not self.sites:
            raise InputError("the forecast has no sites", source=self.source)
        for s in self.sites:
            _check_site(s, self.source)
        for attr, what in (("has_wind", "wind"), ("has_temperature", "air temperature")):
            flags = [getattr(s, attr) for s in self.sites]
            if any(flags) and not all(flags):
                lacking = next(s for s, f in zip(self.sites, flags) if not f)
                raise InputError(f"{lacking.label} has no {what} while other sites do; give it for every site "
                                 "or for none", source=self.source,
                                 field="wind_speed" if attr == "has_wind" else "temp_air")

    @property
    def start(self) -> pd.Timestamp:
        return min(s.period_start[0] for s in self.sites)

    @property
    def end(self) -> pd.Timestamp:
        return max(s.period_end[-1] for s in self.sites)

    @property
    def has_wind(self) -> bool:
        return all(s.has_wind for s in self.sites)

    @property
    def has_temperature(self) -> bool:
        return all(s.has_temperature for s in self.sites)


def check_values(values, field_name: str, source: str, where, *, lo=None, hi=None, unit: str = "",
                 hint: str = "") -> np.ndarray:
    """Finite values within ``[lo, hi]``, else an InputError naming the first bad one.

    ``where(i)`` describes record ``i`` (e.g. "record 12 (period_end 2025-08-24T03:00Z)").
    """
    v = np.asarray(values, dtype=float)
    bad = np.nonzero(~np.isfinite(v))[0]
    if bad.size:
        raise InputError(f"{where(bad[0])}: {field_name} is NaN or missing; "
                         f"expected a number{' in ' + unit if unit else ''}", source=source, field=field_name)
    if lo is not None:
        bad = np.nonzero(v < lo)[0]
        if bad.size:
            raise InputError(f"{where(bad[0])}: {field_name} = {v[bad[0]]:g} is below "
                             f"{lo:g}{' ' + unit if unit else ''}"
                             f"{'; ' + hint if hint else ''}", source=source, field=field_name)
    if hi is not None:
        bad = np.nonzero(v > hi)[0]
        if bad.size:
            raise InputError(f"{where(bad[0])}: {field_name} = {v[bad[0]]:g} exceeds {hi:g}{' ' + unit if unit else ''}"
                             f"{'; ' + hint if hint else ''}", source=source, field=field_name)
    return v


def _fmt_time(t: pd.Timestamp) -> str:
    return t.strftime("%Y-%m-%dT%H:%M:%SZ")


def _check_site(s: ForecastSite, source: str) -> None:
    label = s.label
    if not (-90.0 <= s.latitude <= 90.0) or not np.isfinite(s.latitude):
        raise InputError(f"{label}: latitude {s.latitude} is not within -90..90 degrees", source=source,
                         field="latitude")
    if not (-180.0 <= s.longitude <= 180.0) or not np.isfinite(s.longitude):
        raise InputError(f"{label}: longitude {s.longitude} is not within -180..180 degrees", source=source,
                         field="longitude")
    n = len(s.period_end)
    if n == 0:
        raise InputError(f"{label} has no records", source=source)
    if len(s.period_start) != n or len(s.ghi) != n:
        raise InputError(f"{label}: period_start, period_end and ghi differ in length", source=source)
    end, start = _epoch_s(s.period_end), _epoch_s(s.period_start)

    def where(i):
        return f"{label}, period ending {_fmt_time(s.period_end[i])}"

    if np.any(end <= start):
        i = int(np.argmax(end <= start))
        raise InputError(f"{where(i)}: the period must have a positive length", source=source, field="period")
    d = np.diff(end)
    if np.any(d == 0):
        i = int(np.argmax(d == 0)) + 1
        raise InputError(f"{where(i)}: duplicate time (two records end at the same instant)", source=source,
                         field="period_end")
    if np.any(d < 0):
        i = int(np.argmax(d < 0)) + 1
        raise InputError(f"{where(i)}: times are not sorted (it ends before the record before it); expected "
                         "records in time order", source=source, field="period_end")
    overlap = start[1:] < end[:-1] - 1e-3
    if np.any(overlap):
        i = int(np.argmax(overlap)) + 1
        raise InputError(f"{where(i)}: the period overlaps the previous one (it starts "
                         f"{(end[i - 1] - start[i]) / 60:g} min before that one ends)", source=source, field="period")
    hint = "irradiance must be a W/m2 mean over the period (not Wh/m2 per period or kW/m2)"
    for k in ("ghi", "dni", "dhi", "ghi10", "ghi90", "dni10", "dni90"):
        v = getattr(s, k)
        if v is None:
            continue
        if len(v) != n:
            raise InputError(f"{label}: {k} has {len(v)} values for {n} periods", source=source, field=k)
        lo, hi, unit = PLAUSIBLE[k]
        check_values(v, k, source, where, lo=lo, hi=hi, unit=unit, hint=hint)
    if 0.0 < np.max(s.ghi) <= 1.5:
        raise InputError(f"{label}: ghi never exceeds {np.max(s.ghi):g}; that looks like kW/m2, expected W/m2",
                         source=source, field="ghi")
    met_time = s.met_time
    assert met_time is not None  # (set in __post_init__)
    m = len(met_time)
    met_end = _epoch_s(met_time)
    if (s.has_wind or s.has_temperature) and m > 1 and np.any(np.diff(met_end) <= 0):
        raise InputError(f"{label}: wind/temperature times are not strictly increasing", source=source,
                         field="met_time")

    def met_where(i):
        return f"{label}, at {_fmt_time(met_time[i])}"

    if (s.wind_speed is None) != (s.wind_direction is None):
        raise InputError(f"{label}: wind needs both speed and direction", source=source,
                         field="wind_direction" if s.wind_direction is None else "wind_speed")
    for k, hint in (("wind_speed", "wind speed must be in m/s"), ("wind_direction", "direction in degrees from north"),
                    ("temp_air", "air temperature must be in degC")):
        lo, hi, unit = PLAUSIBLE[k]
        v = getattr(s, k)
        if v is None:
            continue
        if len(v) != m:
            raise InputError(f"{label}: {k} has {len(v)} values for {m} times", source=source, field=k)
        check_values(v, k, source, met_where, lo=lo, hi=hi, unit=unit, hint=hint)


