"""Open-Meteo forecast JSON: one location, or the multi-location form (a list of responses).

A response (``/v1/forecast?latitude=..&longitude=..&hourly=shortwave_radiation,...``)::

    {"latitude": -12.5, "longitude": 130.875, "utc_offset_seconds": 34200,
     "timezone": "Australia/Darwin", "timezone_abbreviation": "ACST", "elevation": 31.0,
     "hourly_units": {"time": "iso8601", "shortwave_radiation": "W/m²", "wind_speed_10m": "km/h", ...},
     "hourly": {"time": ["2025-08-24T00:00", ...], "shortwave_radiation": [0.0, ...], ...}}

Used: ``shortwave_radiation`` (GHI), ``direct_normal_irradiance`` (DNI),
``diffuse_radiation`` (DHI) or ``direct_radiation`` (beam on the horizontal; with none
of the three the GHI is split by a decomposition model, :mod:`strategist.model.decomposition`), and
optionally ``wind_speed_10m``, ``wind_direction_10m``, ``temperature_2m`` (also the
older ``windspeed_10m``/``winddirection_10m`` spellings), from a ``minutely_15`` block,
an ``hourly`` block, or both (then the 15-min values, continued by the hourly ones beyond
their end).

Semantics (Open-Meteo's documentation): radiation is the *mean over the preceding*
hour (15 min for ``minutely_15``), so the value labelled 10:00 describes 09:00-10:00;
the ``_instant`` variants are not used. Wind and temperature are instantaneous at the
label. Times are local wall-clock times of ``timezone`` (no offset in the file;
``utc_offset_seconds`` is used when the zone name is unknown), or Unix seconds (UTC) with
``timeformat=unixtime``. Units are those the response declares in ``hourly_units``/
``minutely_15_units`` (wind in km/h, m/s, mph or kn; temperature in degC or degF).
Leading and trailing nulls (outside the models' span) are dropped; any other null is an error.
"""

from __future__ import annotations

from zoneinfo import ZoneInfo, ZoneInfoNotFoundError

import numpy as np
import pandas as pd

from ..errors import InputError
from .forecast_data import PLAUSIBLE, ForecastData, ForecastSite, check_values

__all__ = ["VARIABLE_MAP", "BLOCKS", "parse_openmeteo", "parse_openmeteo_location"]

BLOCKS = {"minutely_15": 900.0, "hourly": 3600.0}
"""Blocks used and the length of their periods, s."""

# Open-Meteo name(s) -> ForecastSite name, kind of unit.
VARIABLE_MAP = {
    "ghi": (("shortwave_radiation",), "radiation"),
    "dni": (("direct_normal_irradiance",), "radiation"),
    "dhi": (("diffuse_radiation",), "radiation"),
    "direct_horizontal": (("direct_radiation",), "radiation"),
    "wind_speed": (("wind_speed_10m", "windspeed_10m"), "speed"),
    "wind_direction": (("wind_direction_10m", "winddirection_10m"), "direction"),
    "temp_air": (("temperature_2m",), "temperature"),
}

_RADIATION_UNITS = {"w/m²": 1.0, "w/m2": 1.0, "w/m^2": 1.0, "w m-2": 1.0, "wm-2": 1.0, "w m⁻²": 1.0}
_SPEED_UNITS = {"km/h": 1.0 / 3.6, "kmh": 1.0 / 3.6, "m/s": 1.0, "ms": 1.0, "mph": 0.44704, "mp/h": 0.44704,
                "kn": 0.514444, "kt": 0.514444, "knots": 0.514444}
_DIRECTION_UNITS = {"°", "deg", "degrees", "°n"}
_TEMPERATURE_UNITS = {"°c": "C", "c": "C", "degc": "C", "celsius": "C", "°f": "F", "f": "F", "degf": "F",
                      "fahrenheit": "F", "k": "K", "kelvin": "K"}
_DEFAULT_UNITS = {"radiation": "W/m²", "speed": "km/h", "direction": "°", "temperature": "°C"}
_EXPECTED = {"radiation": "W/m²", "speed": "km/h, m/s, mph or kn", "direction": "°",
             "temperature": "°C or °F"}


def _convert(values: np.ndarray, kind: str, unit: str | None, source: str, field: str) -> np.ndarray:
    declared = _DEFAULT_UNITS[kind] if unit is None else str(unit)
    u = declared.strip().lower()
    if kind == "radiation" and u in _RADIATION_UNITS:
        return values * _RADIATION_UNITS[u]
    if kind == "speed" and u in _SPEED_UNITS:
        return values * _SPEED_UNITS[u]
    if kind == "direction" and u in _DIRECTION_UNITS:
        return values
    if kind == "temperature" and u in _TEMPERATURE_UNITS:
        t = _TEMPERATURE_UNITS[u]
        return values if t == "C" else (values - 32.0) * 5.0 / 9.0 if t == "F" else values - 273.15
    raise InputError(f"unit {declared!r} not understood; expected {_EXPECTED[kind]}", source=source, field=field)


YEARS = (1970, 2200)
"""Years a forecast's times may lie in."""


def _local_times(raw: list, loc: dict, block: str, unit: str | None, source: str, where: str) -> pd.DatetimeIndex:
    """The block's times in UTC (the last few remembered: an ensemble's members at a
    location share them)."""
    try:
        key = (tuple(raw), loc.get("timezone"), loc.get("utc_offset_seconds"), block, unit)
        hash(key)
    except TypeError:  # unhashable entries: bad times, reported by the parse
        return _parse_times(raw, loc, block, unit, source, where)
    hit = _TIMES.get(key)
    if hit is None:
        hit = _parse_times(raw, loc, block, unit, source, where)
        _TIMES[key] = hit
        while len(_TIMES) > _TIMES_KEPT:
            _TIMES.pop(next(iter(_TIMES)))
    return hit


_TIMES: dict = {}
_TIMES_KEPT = 64


def _parse_times(raw: list, loc: dict, block: str, unit: str | None, source: str, where: str) -> pd.DatetimeIndex:
    if not raw:
        raise InputError(f"{where}: {block}.time is empty", source=source, field=f"{block}.time")
    if all(isinstance(x, (int, float)) and not isinstance(x, bool) for x in raw) or (unit or "").lower() == "unixtime":
        try:
            return pd.DatetimeIndex(pd.to_datetime(np.asarray(raw, dtype=float), unit="s", utc=True))
        except (ValueError, TypeError):
            raise InputError(f"{where}: {block}.time is not Unix seconds", source=source,
                             field=f"{block}.time") from None
    try:
        naive = pd.DatetimeIndex(pd.to_datetime(pd.Series(raw, dtype=object), format="ISO8601"))
    except (ValueError, TypeError):
        bad = next((i for i, x in enumerate(raw) if _bad_time(x)), 0)
        raise InputError(f"{where}: {block}.time[{bad}] = {raw[bad]!r} is not an ISO 8601 time such as "
                         "'2025-08-24T10:00'", source=source, field=f"{block}.time") from None
    # pandas parses year 1 or 9999 at a coarse unit; shifting it to UTC overflows. A
    # forecast lies in the years of Unix time the rest of the project counts in.
    years = naive.year
    if len(years) and (years.min() < YEARS[0] or years.max() > YEARS[1]):
        bad = int(np.argmax((years < YEARS[0]) | (years > YEARS[1])))
        raise InputError(f"{where}: {block}.time[{bad}] = {raw[bad]!r} is outside the years {YEARS[0]}-{YEARS[1]}",
                         source=source, field=f"{block}.time")
    if naive.tz is not None:
        return naive.tz_convert("UTC")
    zone = loc.get("timezone")
    offset = loc.get("utc_offset_seconds")
    if zone is not None:
        try:
            tz = ZoneInfo(str(zone))
        except (ZoneInfoNotFoundError, ValueError):
            tz = None
        if tz is not None:
            try:
                return naive.tz_localize(tz, ambiguous="infer", nonexistent="shift_forward").tz_convert("UTC")
            except (ValueError, TypeError) as exc:
                if offset is None:
                    raise InputError(f"{where}: local times do not fit time zone {zone!r}: {exc}", source=source,
                                     field="timezone") from None
    if offset is None:
        raise InputError(f"{where}: the times are local but the response has neither 'timezone' nor "
                         "'utc_offset_seconds'", source=source, field="utc_offset_seconds")
    try:
        off = float(offset)
    except (TypeError, ValueError):
        raise InputError(f"{where}: utc_offset_seconds {offset!r} is not a number", source=source,
                         field="utc_offset_seconds") from None
    return (naive - pd.Timedelta(seconds=off)).tz_localize("UTC")


def _bad_time(x) -> bool:
    try:
        return pd.isna(pd.to_datetime(x, format="ISO8601"))
    except (ValueError, TypeError):
        return True


def _series(block_obj: dict, names, n: int, source: str, field_prefix: str):
    for name in names:
        if name in block_obj:
            raw = block_obj[name]
            if not isinstance(raw, list) or len(raw) != n:
                raise InputError(f"{field_prefix}.{name} has {len(raw) if isinstance(raw, list) else 'no'} values for "
                                 f"{n} times", source=source, field=f"{field_prefix}.{name}")
            return name, raw
    return None, None


def _numeric(raw: list, source: str, field: str, where) -> np.ndarray:
    out = np.empty(len(raw))
    for i, x in enumerate(raw):
        if x is None:
            out[i] = np.nan
        elif isinstance(x, (int, float)) and not isinstance(x, bool):
            out[i] = float(x)
        else:
            raise InputError(f"{where(i)}: {field} = {x!r} is not a number", source=source, field=field)
    return out


def _parse_block(loc: dict, block: str, source: str, where: str) -> dict | None:
    obj = loc.get(block)
    if obj is None:
        return None
    if not isinstance(obj, dict) or "time" not in obj:
        raise InputError(f"{where}: '{block}' has no 'time' list", source=source, field=f"{block}.time")
    units = loc.get(f"{block}_units") or {}
    if not isinstance(units, dict):
        raise InputError(f"{where}: '{block}_units' is not an object", source=source, field=f"{block}_units")
    raw_t = obj["time"]
    if not isinstance(raw_t, list):
        raise InputError(f"{where}: {block}.time is not a list", source=source, field=f"{block}.time")
    times = _local_times(raw_t, loc, block, units.get("time"), source, where)
    n = len(times)

    def at(i):
        return f"{where}, {block} time {raw_t[i]}"

    out = {}
    names_used = {}
    for key, (names, kind) in VARIABLE_MAP.items():
        name, raw = _series(obj, names, n, source, block)
        if name is None:
            continue
        field = f"{block}.{name}"
        vals = _numeric(raw, source, field, at)
        out[key] = _convert(vals, kind, units.get(name), source, f"{block}_units.{name}")
        names_used[key] = name
    if "ghi" not in out:
        return {"times": times, "values": {}, "names": names_used, "raw_t": raw_t}
    # Drop the leading and trailing rows without radiation (outside the models' span); any
    # other null is an error.
    valid_rad = np.all([np.isfinite(out[k]) for k in out if VARIABLE_MAP[k][1] == "radiation"], axis=0)
    if not valid_rad.any():
        raise InputError(f"{where}: {block}.shortwave_radiation has no values (all null)", source=source,
                         field=f"{block}.shortwave_radiation")
    ok = np.nonzero(valid_rad)[0]
    first, last = int(ok[0]), int(ok[-1]) + 1
    for key, vals in out.items():
        lo, hi, unit = PLAUSIBLE[key]
        field = f"{block}.{names_used[key]}"
        declared = units.get(names_used[key], _DEFAULT_UNITS[VARIABLE_MAP[key][1]])
        check_values(vals[first:last], field, source, lambda i: at(i + first), lo=lo, hi=hi, unit=unit,
                     hint=f"check {block}_units (declared {declared!r})")
    return {"times": times[first:last], "values": {k: v[first:last] for k, v in out.items()}, "names": names_used,
            "raw_t": raw_t[first:last]}


def _check_spacing(times: pd.DatetimeIndex, step: float, block: str, raw_t, source: str, where: str) -> None:
    t = times.as_unit("ns").asi8 / 1e9
    d = np.diff(t)
    if d.size == 0:
        return
    bad = np.nonzero(d <= 0)[0]
    if bad.size:
        i = int(bad[0]) + 1
        what = "duplicate" if d[bad[0]] == 0 else "out of order"
        raise InputError(f"{where}: {block}.time[{i}] = {raw_t[i]} is {what}; expected increasing times",
                         source=source, field=f"{block}.time")
    bad = np.nonzero(d < step - 1.0)[0]
    if bad.size:
        i = int(bad[0]) + 1
        raise InputError(f"{where}: {block}.time[{i}] = {raw_t[i]} is {d[bad[0]] / 60:g} min after the previous one; "
                         f"'{block}' values are {step / 60:g}-min means", source=source, field=f"{block}.time")


def parse_openmeteo_location(loc: dict, *, source: str = "forecast", index: int | None = None) -> ForecastSite:
    """One Open-Meteo response as a ForecastSite."""
    where = "the response" if index is None else f"location {index}"
    if not isinstance(loc, dict):
        raise InputError(f"{where} is not a JSON object", source=source)
    if loc.get("error"):
        raise InputError(f"{where} is an Open-Meteo error: {loc.get('reason', 'no reason given')}", source=source,
                         field="error")
    for k in ("latitude", "longitude"):
        if k not in loc:
            raise InputError(f"{where} has no {k}", source=source, field=k)
        if not isinstance(loc[k], (int, float)) or isinstance(loc[k], bool) or not np.isfinite(loc[k]):
            raise InputError(f"{where}: {k} = {loc[k]!r} is not a number", source=source, field=k)
    blocks = {}
    for block in BLOCKS:
        parsed = _parse_block(loc, block, source, where)
        if parsed is not None and parsed["values"]:
            _check_spacing(parsed["times"], BLOCKS[block], block, parsed["raw_t"], source, where)
            blocks[block] = parsed
    if not blocks:
        present = [b for b in BLOCKS if b in loc]
        if present:
            raise InputError(f"{where}: '{present[0]}' has no shortwave_radiation", source=source,
                             field=f"{present[0]}.shortwave_radiation")
        raise InputError(f"{where} has neither an 'hourly' nor a 'minutely_15' block", source=source, field="hourly")
    parts = []
    covered_to = -np.inf
    for block in ("minutely_15", "hourly"):
        if block not in blocks:
            continue
        b = blocks[block]
        end = b["times"]
        t = end.as_unit("ns").asi8 / 1e9
        start_s = t - BLOCKS[block]
        keep = start_s >= covered_to - 1.0
        if not keep.any():
            continue
        parts.append((block, end[keep], start_s[keep], {k: v[keep] for k, v in b["values"].items()}))
        covered_to = max(covered_to, float(t[keep][-1]))
    keys = set.intersection(*(set(p[3]) for p in parts))
    if "ghi" not in keys:
        raise InputError(f"{where}: shortwave_radiation missing from one of the blocks", source=source,
                         field="shortwave_radiation")
    end = pd.DatetimeIndex(np.concatenate([p[1].as_unit("ns").asi8 for p in parts])).tz_localize("UTC")
    start_ns = np.round(np.concatenate([p[2] for p in parts]) * 1e9).astype(np.int64)  # as ints: a fast path
    start = pd.DatetimeIndex(start_ns, tz="UTC")
    vals = {k: np.concatenate([p[3][k] for p in parts]) for k in keys}
    ghi = vals["ghi"]
    dni = vals.get("dni")
    dhi = vals.get("dhi")
    if dhi is None and "direct_horizontal" in vals:
        dhi = np.clip(ghi - vals["direct_horizontal"], 0.0, None)
    wind = "wind_speed" in keys and "wind_direction" in keys
    if ("wind_speed" in keys) != ("wind_direction" in keys):
        raise InputError(f"{where}: wind needs both wind_speed_10m and wind_direction_10m", source=source,
                         field="wind_direction_10m" if "wind_speed" in keys else "wind_speed_10m")
    name = str(loc.get("name", loc.get("location_id", "")) or "")
    return ForecastSite(latitude=float(loc["latitude"]), longitude=float(loc["longitude"]), period_start=start,
                        period_end=end, ghi=ghi, dni=dni, dhi=dhi,
                        wind_speed=vals["wind_speed"] if wind else None,
                        wind_direction=vals["wind_direction"] if wind else None,
                        temp_air=vals.get("temp_air"), met_time=end, name=name)


def parse_openmeteo(obj, *, source: str = "forecast") -> ForecastData:
    """Open-Meteo JSON (already parsed): one response or a list of them."""
    if isinstance(obj, dict):
        return ForecastData((parse_openmeteo_location(obj, source=source),), source=source, provider="Open-Meteo")
    if isinstance(obj, list) and obj:
        sites = tuple(parse_openmeteo_location(loc, source=source, index=i) for i, loc in enumerate(obj))
        return ForecastData(sites, source=source, provider="Open-Meteo")
    raise InputError("expected an Open-Meteo response (object) or a non-empty list of them", source=source)
