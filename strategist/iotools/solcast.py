"""Solcast radiation-and-weather records: JSON (one site or several) and CSV.

One site, as the Solcast API returns it::

    {"forecasts": [{"period_end": "2025-08-24T00:30:00.0000000Z", "period": "PT30M",
                    "ghi": 412, "dni": 801, "dhi": 98, "air_temp": 24,
                    "wind_speed_10m": 4.1, "wind_direction_10m": 131, ...}, ...]}

(``estimated_actuals`` instead of ``forecasts`` for live/historic data, newest first).
Several sites along the route::

    {"sites": [{"latitude": -12.46, "longitude": 130.85, "name": "Darwin",
                "forecasts": [records]}, ...]}

CSV: Solcast's columns (``period_end,period,ghi,dni,dhi,air_temp,...``, or the older
CamelCase ``PeriodEnd,PeriodStart,Period,Ghi,...``), one site per file unless the file
has ``latitude``/``longitude`` columns (then one site per coordinate pair).

Every value is the mean over the period ending at ``period_end`` (UTC). As in
:mod:`pvlib.iotools.solcast`, :data:`VARIABLE_MAP` maps Solcast's names to the
strategist's (pvlib's) names and units.
"""

from __future__ import annotations

import io
import re
from dataclasses import dataclass
from typing import Callable, Sequence

import numpy as np
import pandas as pd

from ..errors import InputError
from .forecast_data import PLAUSIBLE, ForecastData, ForecastSite, check_values

__all__ = ["VARIABLE_MAP", "parse_solcast", "parse_solcast_records", "parse_solcast_csv", "parse_solcast_frame",
           "read_csv_text", "looks_like_solcast_csv"]


@dataclass(frozen=True)
class ParameterMap:
    solcast_name: str
    name: str
    """The name in :class:`~strategist.iotools.forecast_data.ForecastSite` (pvlib's where it has one)."""
    conversion: Callable = lambda x: x

    @property
    def lo(self) -> float:
        return PLAUSIBLE[self.name][0]

    @property
    def hi(self) -> float:
        return PLAUSIBLE[self.name][1]

    @property
    def unit(self) -> str:
        return PLAUSIBLE[self.name][2]


# Solcast name -> strategist name (its unit and plausible range: forecast_data.PLAUSIBLE).
VARIABLE_MAP = [
    ParameterMap(n, n) for n in ("ghi", "dni", "dhi", "ghi10", "ghi90", "dni10", "dni90")
] + [
    ParameterMap("air_temp", "temp_air"),
    ParameterMap("wind_speed_10m", "wind_speed"),
    ParameterMap("wind_direction_10m", "wind_direction"),
]
_BY_NAME = {p.solcast_name: p for p in VARIABLE_MAP}

# CSV headers, old and new: squashed lower-case name -> Solcast's JSON name.
_CSV_ALIASES = {
    "periodend": "period_end", "periodstart": "period_start", "period": "period",
    "ghi": "ghi", "dni": "dni", "dhi": "dhi", "ghi10": "ghi10", "ghi90": "ghi90", "dni10": "dni10", "dni90": "dni90",
    "airtemp": "air_temp", "windspeed10m": "wind_speed_10m", "winddirection10m": "wind_direction_10m",
    "latitude": "latitude", "lat": "latitude", "longitude": "longitude", "lon": "longitude", "lng": "longitude",
}

_HINTS = {
    "W/m2": "irradiance must be a W/m2 mean over the period",
    "degC": "air_temp must be in degC",
    "m/s": "wind_speed_10m must be in m/s",
    "degrees": "wind_direction_10m must be in degrees from north",
}


def _squash(name: str) -> str:
    return re.sub(r"[^a-z0-9]", "", str(name).strip().lower())


def looks_like_solcast_csv(header_line: str) -> bool:
    return any(_CSV_ALIASES.get(_squash(c)) == "period_end" for c in header_line.split(","))


def _period_seconds(values, source, where) -> np.ndarray:
    out = np.empty(len(values))
    cache: dict = {}
    for i, p in enumerate(values):
        if p not in cache:
            try:
                td = pd.Timedelta(str(p).strip())
                cache[p] = td.total_seconds() if str(p).strip().upper().startswith("P") else np.nan
            except (ValueError, TypeError):
                cache[p] = np.nan
        out[i] = cache[p]
        if not np.isfinite(out[i]) or out[i] <= 0:
            raise InputError(f"{where(i)}: period {p!r} is not an ISO 8601 duration such as 'PT30M'",
                             source=source, field="period")
    return out


def _times(values, source, where) -> pd.DatetimeIndex:
    try:
        idx = pd.to_datetime(pd.Series(values, dtype=object), utc=True, format="ISO8601")
        if idx.isna().any():
            raise ValueError
        # In nanoseconds here: a time pandas cannot hold so (year 1) is this field's error.
        return pd.DatetimeIndex(idx).as_unit("ns")
    except (ValueError, TypeError):
        for i, v in enumerate(values):
            try:
                if pd.isna(pd.to_datetime(v, utc=True, format="ISO8601").as_unit("ns")):
                    raise ValueError
            except (ValueError, TypeError):
                raise InputError(f"{where(i)}: period_end {v!r} is not an ISO 8601 time such as "
                                 "'2025-08-24T00:30:00Z'", source=source, field="period_end") from None
        raise InputError("period_end: unreadable times", source=source, field="period_end") from None


def _numbers(records: Sequence[dict], key: str, source: str, where) -> np.ndarray:
    out = np.empty(len(records))
    for i, r in enumerate(records):
        if key not in r:
            raise InputError(f"{where(i)} has no {key}", source=source, field=key)
        v = r[key]
        if isinstance(v, bool):
            v = None
        if isinstance(v, str):
            v = v.strip()
            if v == "":
                v = None
            else:
                try:
                    v = float(v)
                except ValueError:
                    raise InputError(f"{where(i)}: {key} = {r[key]!r} is not a number", source=source,
                                     field=key) from None
        if v is None:
            raise InputError(f"{where(i)}: {key} is empty or null; expected a number", source=source, field=key)
        try:
            out[i] = float(v)
        except (TypeError, ValueError):
            raise InputError(f"{where(i)}: {key} = {v!r} is not a number", source=source, field=key) from None
    return out


def parse_solcast_records(records, *, source: str = "forecast", latitude: float | None = None,
                          longitude: float | None = None, name: str = "", record_names=None,
                          site_label: str = "") -> ForecastSite:
    """One site's Solcast records (list of dicts, any order Solcast uses) as a ForecastSite."""
    if not isinstance(records, (list, tuple)) or not records:
        raise InputError(f"{site_label + ': ' if site_label else ''}expected a non-empty list of Solcast records",
                         source=source, field="forecasts")
    prefix = f"{site_label}, " if site_label else ""

    def where(i):
        r = records[i] if isinstance(records[i], dict) else {}
        pe = r.get("period_end")
        rec = record_names[i] if record_names is not None else f"record {i}"
        return f"{prefix}{rec}" + (f" (period_end {pe})" if pe else "")

    for i, r in enumerate(records):
        if not isinstance(r, dict):
            raise InputError(f"{where(i)} is not an object with period_end, period, ghi, ...", source=source)
    if latitude is None or longitude is None:
        raise InputError("a Solcast response for one site carries no location: give latitude and longitude, or use "
                         "the multi-site form {\"sites\": [{\"latitude\": .., \"longitude\": .., \"forecasts\": "
                         "[...]}]}", source=source, field="latitude")
    for key in ("period_end", "period", "ghi"):
        for i, r in enumerate(records):
            if key not in r or r[key] is None or (isinstance(r[key], str) and not r[key].strip()):
                raise InputError(f"{where(i)} has no {key}", source=source, field=key)
    end = _times([r["period_end"] for r in records], source, where)
    period = _period_seconds([r["period"] for r in records], source, where)
    present = [p for p in VARIABLE_MAP if any(p.solcast_name in r for r in records)]
    values = {}
    for p in present:
        v = _numbers(records, p.solcast_name, source, where)
        values[p.name] = check_values(p.conversion(v), p.solcast_name, source, where, lo=p.lo, hi=p.hi, unit=p.unit,
                                      hint=_HINTS[p.unit])
    # Order: Solcast lists forecasts oldest first, estimated actuals newest first.
    t = end.as_unit("ns").asi8
    d = np.diff(t)
    order = np.arange(len(t))
    if len(t) > 1:
        if np.any(d == 0):
            i = int(np.argmax(d == 0)) + 1
            raise InputError(f"{where(i)}: duplicate period_end", source=source, field="period_end")
        if np.all(d < 0):
            order = order[::-1]
        elif not np.all(d > 0):
            up = d[0] > 0
            i = int(np.argmax((d < 0) if up else (d > 0))) + 1
            raise InputError(f"{where(i)}: times are not sorted; expected period_end in increasing (or, as in "
                             "estimated_actuals, decreasing) order", source=source, field="period_end")
    end = end[order]
    start = end - pd.to_timedelta(period[order], unit="s")
    vals = {k: v[order] for k, v in values.items()}
    return ForecastSite(latitude=float(latitude), longitude=float(longitude), period_start=start, period_end=end,
                        name=name, **vals)


def _coordinate(site: dict, keys, source, where, what) -> float:
    for k in keys:
        if k in site:
            try:
                return float(site[k])
            except (TypeError, ValueError):
                raise InputError(f"{where}: {k} = {site[k]!r} is not a number", source=source, field=k) from None
    raise InputError(f"{where} has no {what}", source=source, field=what)


def _records_of(obj: dict, source: str, where: str):
    for key in ("forecasts", "estimated_actuals"):
        if key in obj:
            return obj[key], key
    raise InputError(f"{where} has neither 'forecasts' nor 'estimated_actuals'", source=source, field="forecasts")


def parse_solcast(obj, *, source: str = "forecast", latitude: float | None = None,
                  longitude: float | None = None) -> ForecastData:
    """Solcast JSON (already parsed): one site's response, the multi-site form, or a bare list of records."""
    if isinstance(obj, list):
        return ForecastData((parse_solcast_records(obj, source=source, latitude=latitude, longitude=longitude),),
                            source=source, provider="Solcast")
    if not isinstance(obj, dict):
        raise InputError("expected a Solcast JSON object", source=source)
    if "sites" in obj:
        sites_in = obj["sites"]
        if not isinstance(sites_in, list) or not sites_in:
            raise InputError("'sites' must be a non-empty list of {latitude, longitude, forecasts}", source=source,
                             field="sites")
        sites = []
        for j, s in enumerate(sites_in):
            where = f"site {j}"
            if not isinstance(s, dict):
                raise InputError(f"{where} is not an object", source=source, field="sites")
            lat: float | None = _coordinate(s, ("latitude", "lat"), source, where, "latitude")
            lon: float | None = _coordinate(s, ("longitude", "lon", "lng"), source, where, "longitude")
            name = str(s.get("name", ""))
            recs, key = _records_of(s, source, where)
            sites.append(parse_solcast_records(recs, source=source, latitude=lat, longitude=lon, name=name,
                                               site_label=f"{where}" + (f" ({name})" if name else "")))
        return ForecastData(tuple(sites), source=source, provider="Solcast")
    recs, key = _records_of(obj, source, "the object")
    lat = latitude if latitude is not None else obj.get("latitude")
    lon = longitude if longitude is not None else obj.get("longitude")
    return ForecastData((parse_solcast_records(recs, source=source, latitude=lat, longitude=lon),), source=source,
                        provider="Solcast")


def parse_solcast_csv(text: str, *, source: str = "forecast", latitude: float | None = None,
                      longitude: float | None = None) -> ForecastData:
    """Solcast CSV text (see the module docstring)."""
    return parse_solcast_frame(read_csv_text(text, source), source=source, latitude=latitude, longitude=longitude)


def read_csv_text(text: str, source: str) -> pd.DataFrame:
    """A CSV's cells as text (an InputError if it is not a readable CSV)."""
    try:
        return pd.read_csv(io.StringIO(text), dtype=str, keep_default_na=False, comment="#", skipinitialspace=True)
    except (pd.errors.ParserError, pd.errors.EmptyDataError, ValueError) as exc:
        raise InputError(f"not a readable CSV: {exc}", source=source) from None


def parse_solcast_frame(df: pd.DataFrame, *, source: str = "forecast", latitude: float | None = None,
                        longitude: float | None = None) -> ForecastData:
    """Solcast CSV cells (text, :func:`read_csv_text`) as ForecastData; the frame's index
    is each row's position in the file's data (row ``index + 2`` in messages)."""
    rename = {}
    for c in df.columns:
        key = _CSV_ALIASES.get(_squash(c))
        if key is not None:
            rename[c] = key
    df = df.rename(columns=rename)
    if "period_end" not in df.columns:
        raise InputError("CSV has no period_end (PeriodEnd) column", source=source, field="period_end")
    if "period" not in df.columns:
        if "period_start" in df.columns:
            pe = pd.to_datetime(df["period_end"], utc=True, format="ISO8601", errors="coerce")
            ps = pd.to_datetime(df["period_start"], utc=True, format="ISO8601", errors="coerce")
            df["period"] = [f"PT{int(round(s))}S" if np.isfinite(s) else "" for s in (pe - ps).dt.total_seconds()]
        else:
            raise InputError("CSV has no period (Period) column; expected ISO 8601 durations such as PT30M",
                             source=source, field="period")
    keep = [c for c in df.columns if c in _BY_NAME or c in ("period_end", "period", "latitude", "longitude")]
    records = df[keep].to_dict(orient="records")
    row_of = [int(i) + 2 for i in df.index]
    for r in records:
        for k in list(r):
            if k in _BY_NAME and r[k] == "":
                r[k] = None
    has_loc = "latitude" in df.columns and "longitude" in df.columns
    if not has_loc:
        site = parse_solcast_records(records, source=source, latitude=latitude, longitude=longitude,
                                     record_names=[f"row {r}" for r in row_of])
        return ForecastData((site,), source=source, provider="Solcast")
    groups: dict[tuple[str, str], list[int]] = {}
    for i, r in enumerate(records):
        groups.setdefault((r["latitude"], r["longitude"]), []).append(i)
    sites = []
    for (la, lo), rows in groups.items():
        try:
            lat, lon = float(la), float(lo)
        except ValueError:
            raise InputError(f"row {row_of[rows[0]]}: latitude/longitude {la!r}, {lo!r} are not numbers", source=source,
                             field="latitude") from None
        recs = [records[i] for i in rows]
        site = parse_solcast_records(recs, source=source, latitude=lat, longitude=lon,
                                     record_names=[f"row {row_of[i]}" for i in rows],
                                     site_label=f"site ({lat:g}, {lon:g})")
        sites.append(site)
    return ForecastData(tuple(sites), source=source, provider="Solcast")
