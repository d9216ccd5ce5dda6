"""Route points from CSV/TSV text, with or without a header.

With a header, columns are found by name, in any order and any case (``lat``/``latitude``,
``lon``/``lng``/``long``/``longitude``, ``alt_m``/``alt``/``altitude``/``elevation``/``elev``/
``ele``/``height``, optional ``speed_limit_kmh``/``speed_limit``/``limit``); a unit may follow
in parentheses or brackets (``Elevation (metres)``, ``Altitude [ft]``, ``Speed limit (mph)``)
or as a suffix (``alt_ft``, ``speed_limit_ms``): altitude in m or ft, limits in km/h, m/s or
mph, all converted (to m, km/h); another unit is an error naming the column. Other columns
(``Distance (KMs)``, ``Time``, ...) are ignored. So a team's export such as
``Latitude;Longitude;Elevation (metres);Distance (KMs)`` reads as it is. Without a header,
the columns are ``lat, lon, alt`` and an optional fourth, the speed limit in km/h, as in
the published BWSC route files.

Fields are separated by tabs (TSV), semicolons, commas or whitespace, found from the first
row (tab, then semicolon, then comma); with semicolons, decimal commas (``-12,46``) are
read as decimal points. Blank lines and ``#`` comments are skipped. An empty altitude is
a missing value (filled by the elevation cleaning); an empty speed limit means no posted
limit there.
"""

from __future__ import annotations

import math
import re
from pathlib import Path

import numpy as np

from ..errors import InputError
from . import detect_delimiter, read_text_file, split_fields, table_lines

__all__ = ["read_route_csv", "parse_route_table"]

_ALIASES = {
    "lat": {"lat", "latitude", "lat_deg", "latitude_deg"},
    "lon": {"lon", "lng", "long", "longitude", "lon_deg", "longitude_deg"},
    "alt": {"alt", "alt_m", "altitude", "altitude_m", "elevation", "elevation_m", "elev", "elev_m", "ele", "ele_m",
            "height", "height_m", "z", "alt_ft", "altitude_ft", "elevation_ft", "elev_ft", "ele_ft", "height_ft"},
    "limit": {"speed_limit_kmh", "speed_limit", "limit_kmh", "vmax_kmh", "max_speed_kmh", "limit",
              "speed_limit_ms", "limit_ms", "speed_limit_mph", "limit_mph"},
}
_WANT = {"lat": "lat", "lon": "lon", "alt": "alt_m", "limit": "speed_limit_kmh"}
_EXPECTED = ("expected columns lat (or latitude), lon (or longitude, lng), alt_m (or altitude, elevation, ele; "
             "m or ft) and optionally speed_limit_kmh, in any order, a unit in parentheses allowed, other columns "
             "ignored; or no header and lat, lon, alt[, speed_limit_kmh]")
# Unit -> factor to the strategist's unit (degrees, m, km/h); "" is the column's default.
_UNITS = {
    "lat": {"": 1.0, "deg": 1.0, "degree": 1.0, "degrees": 1.0, "°": 1.0, "dd": 1.0, "decimal_degrees": 1.0,
            "wgs84": 1.0},
    "alt": {"": 1.0, "m": 1.0, "metre": 1.0, "metres": 1.0, "meter": 1.0, "meters": 1.0, "m_amsl": 1.0,
            "amsl": 1.0, "masl": 1.0, "ft": 0.3048, "feet": 0.3048, "foot": 0.3048},
    "limit": {"": 1.0, "kmh": 1.0, "km_h": 1.0, "kph": 1.0, "kmph": 1.0, "ms": 3.6, "m_s": 3.6, "mps": 3.6,
              "mph": 1.609344},
}
_UNITS["lon"] = _UNITS["lat"]
_SUFFIX_UNIT = {"_ms": "ms", "_mph": "mph", "_kmh": "kmh", "_ft": "ft", "_m": "m", "_deg": "deg"}
_UNIT_IN_BRACKETS = re.compile(r"[(\[]([^)\]]*)[)\]]")


def _header_name(token: str) -> str:
    """A header cell as a column name: lower case, the unit in brackets removed, runs of
    spaces, hyphens, dots and slashes as ``_`` (``'Elevation (metres)'`` -> ``elevation``)."""
    name = _UNIT_IN_BRACKETS.sub(" ", token.strip().lower())
    return re.sub(r"[\s\-./]+", "_", name).strip("_")


def _unit_name(text: str) -> str:
    return re.sub(r"[\s\-./]+", "_", text.strip().lower()).strip("_")


def _header_unit(token: str, name: str) -> str:
    """The unit a header cell states: in brackets (``Elevation (metres)``), else as the
    name's suffix (``alt_ft``, ``speed_limit_ms``), else ''."""
    m = _UNIT_IN_BRACKETS.search(token)
    if m:
        return _unit_name(m.group(1))
    for suffix, unit in _SUFFIX_UNIT.items():
        if name.endswith(suffix):
            return unit
    return ""


def _split(line: str, delim: str | None, decimal_comma: bool = False) -> list[str]:
    parts = [p.strip("'") for p in split_fields(line, delim)]
    if decimal_comma:
        parts = [p.replace(",", ".") for p in parts]
    return parts


def _is_header(tokens: list[str]) -> bool:
    """A header names at least one known column or holds no number at all; a row with
    numbers and no known name is data (so a typo is reported as a bad field of row 1)."""
    names = {_header_name(h) for h in tokens}
    known = any(names & aliases for aliases in _ALIASES.values())
    return known or not any(_is_number(t) for t in tokens if t)


def _is_number(token: str) -> bool:
    try:
        float(token)
    except ValueError:
        return False
    return True


def parse_route_table(text: str, source: str) -> dict[str, np.ndarray]:
    """Columns ``lat``, ``lon``, ``alt`` (and ``limit`` if present) parsed from text."""
    lines = table_lines(text)
    if not lines:
        raise InputError(f"empty file ({_EXPECTED})", source=source)
    if lines[0][1].lstrip().startswith("<"):
        raise InputError("looks like XML (GPX?), not a CSV of lat, lon, altitude: name GPX files *.gpx",
                         source=source)
    delim = detect_delimiter(lines[0][1])
    decimal_comma = delim == ";" and any("," in ln for _, ln in lines[:50])
    first = _split(lines[0][1], delim, decimal_comma)
    if _is_header(first):
        columns, scale = _header_columns(first, source)
        rows, names = lines[1:], first
    else:  # lat, lon, alt[, limit], as in the published BWSC route files
        columns = {"lat": 0, "lon": 1, "alt": 2}
        if len(first) >= 4:
            columns["limit"] = 3
        scale = {k: 1.0 for k in columns}
        rows, names = lines, ["lat", "lon", "alt", "speed_limit_kmh"][: max(len(first), 3)]
    if len(rows) < 2:
        raise InputError(f"only {len(rows)} data row(s): a route needs at least 2 points", source=source)
    out = _parse_rows(rows, columns, names, delim, decimal_comma, source)
    # Positions are checked as read (degrees), limits once converted to km/h.
    for key, bound, label in (("lat", 90.0, "latitude"), ("lon", 180.0, "longitude")):
        bad = np.abs(out[key]) > bound
        if bad.any():
            r = int(np.nonzero(bad)[0][0])
            hint = " (columns swapped? expected lat, lon, altitude)" if key == "lat" else ""
            raise InputError(f"row {rows[r][0]}: {label} {out[key][r]} out of range [-{bound:g}, {bound:g}]{hint}",
                             source=source, field=_field(names, columns[key], key))
    for key in out:
        if scale[key] != 1.0:
            out[key] *= scale[key]
    if "limit" in out:
        lim = out["limit"]
        bad = np.isfinite(lim) & ((lim <= 0) | (lim > 200))
        if bad.any():
            r = int(np.nonzero(bad)[0][0])
            raise InputError(f"row {rows[r][0]}: speed limit {lim[r]:g} km/h outside (0, 200]", source=source,
                             field=_field(names, columns["limit"], "speed_limit_kmh"))
    return out


def _field(names: list[str], j: int, default: str) -> str:
    """Column ``j``'s name as the file has it (``default`` past the names a headerless file has)."""
    return names[j] if j < len(names) else default


def _header_columns(first: list[str], source: str) -> tuple[dict[str, int], dict[str, float]]:
    """From a header row: each column's index by key, and its factor to our unit."""
    header = [_header_name(h) for h in first]
    columns = {}
    for key, aliases in _ALIASES.items():
        found = [j for j, h in enumerate(header) if h in aliases]
        if len(found) > 1:
            raise InputError(f"header {first} repeats column(s) for {_WANT[key]}: "
                             f"{', '.join(repr(first[j]) for j in found)} (keep one)", source=source,
                             field="header")
        if found:
            columns[key] = found[0]
    missing = [k for k in ("lat", "lon", "alt") if k not in columns]
    if missing:
        raise InputError(f"header {first} has no column for {', '.join(_WANT[m] for m in missing)} ({_EXPECTED})",
                         source=source, field="header")
    scale = {}
    for key, j in columns.items():
        unit = _header_unit(first[j], header[j])
        if unit not in _UNITS[key]:
            raise InputError(f"column {first[j]!r}: unit {unit!r} not understood (expected "
                             f"{', '.join(sorted(u for u in _UNITS[key] if u))})", source=source, field=first[j])
        scale[key] = _UNITS[key][unit]
    return columns, scale


def _parse_rows(rows: list[tuple[int, str]], columns: dict[str, int], names: list[str], delim: str | None,
                decimal_comma: bool, source: str) -> dict[str, np.ndarray]:
    """The columns' values, row by row, in the file's units (an empty altitude or limit: NaN)."""
    ncol = max(columns.values()) + 1
    out = {k: np.empty(len(rows)) for k in columns}
    for r, (lineno, line) in enumerate(rows):
        tokens = _split(line, delim, decimal_comma)
        if len(tokens) < ncol:
            want = ", ".join(str(names[j]) if j < len(names) else _WANT[k] for k, j in sorted(columns.items(),
                                                                                            key=lambda kv: kv[1]))
            raise InputError(f"row {lineno}: {len(tokens)} column(s), expected at least {ncol} ({want})",
                             source=source)
        for key, j in columns.items():
            tok = tokens[j]
            try:
                val = float(tok) if tok else math.nan
            except ValueError:
                raise InputError(f"row {lineno}: {tok!r} is not a number", source=source,
                                 field=_field(names, j, key)) from None
            if key != "alt" and key != "limit" and not math.isfinite(val):
                raise InputError(f"row {lineno}: {tok!r} is not a finite number", source=source,
                                 field=_field(names, j, key))
            out[key][r] = val
    return out


def read_route_csv(path: str | Path, name: str | None = None) -> dict:
    """A route CSV/TSV file's points as data: ``lat``, ``lon`` (degrees), ``alt`` (m)
    and ``limit`` (km/h, NaN: none; or None) arrays, the ``name`` and the ``source``; the
    route is built from them by :func:`strategist.model.route.load_route`."""
    path = Path(path)
    text = read_text_file(path, "a CSV/TSV of lat, lon, altitude")
    cols = parse_route_table(text, str(path))
    return {"lat": cols["lat"], "lon": cols["lon"], "alt": cols["alt"], "limit": cols.get("limit"),
            "name": name or path.stem, "source": str(path)}
