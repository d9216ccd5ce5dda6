"""Route points from CSV/TSV text, with or without a header.

With a header, columns are found by name (``lat``/``latitude``, ``lon``/``lng``/
``longitude``, ``alt_m``/``alt``/``altitude``/``elevation``/``ele``, optional
``speed_limit_kmh``; a limit column named ``..._ms`` or ``..._mph`` is converted to km/h).
Without one, the columns are ``lat, lon, alt`` and an optional fourth, the speed limit in
km/h, as in the published BWSC route files.

Fields are separated by tabs (TSV), semicolons, commas or whitespace, found from the first
row (tab, then semicolon, then comma); with semicolons, decimal commas (``-12,46``) are
read as decimal points. Blank lines and ``#`` comments are skipped. An empty altitude is
a missing value (filled by the elevation cleaning); an empty speed limit means no posted
limit there.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from ..errors import InputError
from . import read_text_file

__all__ = ["read_route_csv", "parse_route_table"]

_ALIASES = {
    "lat": {"lat", "latitude", "lat_deg", "latitude_deg"},
    "lon": {"lon", "lng", "long", "longitude", "lon_deg", "longitude_deg"},
    "alt": {"alt", "alt_m", "altitude", "altitude_m", "elevation", "elevation_m", "ele", "height_m", "z"},
    "limit": {"speed_limit_kmh", "speed_limit", "limit_kmh", "vmax_kmh", "max_speed_kmh", "limit",
              "speed_limit_ms", "limit_ms", "speed_limit_mph", "limit_mph"},
}
_LIMIT_SCALE = {"speed_limit_ms": 3.6, "limit_ms": 3.6, "speed_limit_mph": 1.609344, "limit_mph": 1.609344}


def _split(line: str, delim: str | None, decimal_comma: bool = False) -> list[str]:
    parts = line.split(delim) if delim else line.split()
    parts = [p.strip().strip('"').strip("'") for p in parts]
    if decimal_comma:
        parts = [p.replace(",", ".") for p in parts]
    return parts


def _detect_delimiter(line: str) -> str | None:
    for d in ("\t", ";", ","):
        if d in line:
            return d
    return None


def _is_header(tokens: list[str]) -> bool:
    """A header names at least one known column or holds no number at all; a row with
    numbers and no known name is data (so a typo is reported as a bad field of row 1)."""
    names = {h.lower().replace(" ", "_") for h in tokens}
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
    lines = [(i + 1, ln) for i, ln in enumerate(text.splitlines()) if ln.strip() and not ln.lstrip().startswith("#")]
    if not lines:
        raise InputError("empty file: expected rows of lat, lon, altitude", source=source)
    if lines[0][1].lstrip().startswith("<"):
        raise InputError("looks like XML (GPX?), not a CSV of lat, lon, altitude: name GPX files *.gpx",
                         source=source)
    delim = _detect_delimiter(lines[0][1])
    decimal_comma = delim == ";" and any("," in ln for _, ln in lines[:50])
    first = _split(lines[0][1], delim, decimal_comma)
    has_header = _is_header(first)
    if not has_header:
        columns = {"lat": 0, "lon": 1, "alt": 2}
        if len(first) >= 4:
            columns["limit"] = 3
        rows = lines
        names = ["lat", "lon", "alt", "speed_limit_kmh"][: len(first)]
    else:
        header = [h.lower().replace(" ", "_") for h in first]
        duplicate = sorted({h for h in header if h and header.count(h) > 1})
        if duplicate:
            raise InputError(f"header {first} repeats column(s) {', '.join(duplicate)}", source=source, field="header")
        columns = {}
        for key, aliases in _ALIASES.items():
            for j, h in enumerate(header):
                if h in aliases:
                    columns[key] = j
                    break
        missing = [k for k in ("lat", "lon", "alt") if k not in columns]
        if missing:
            want = {"lat": "lat", "lon": "lon", "alt": "alt_m"}
            raise InputError(
                f"header {first} has no column for {', '.join(want[m] for m in missing)} "
                "(expected lat, lon, alt_m[, speed_limit_kmh])", source=source, field="header")
        rows = lines[1:]
        names = first
    if len(rows) < 2:
        raise InputError(f"only {len(rows)} data row(s): a route needs at least 2 points", source=source)
    ncol = max(columns.values()) + 1
    out = {k: np.empty(len(rows)) for k in columns}
    for r, (lineno, line) in enumerate(rows):
        tokens = _split(line, delim, decimal_comma)
        if len(tokens) < ncol:
            raise InputError(f"row {lineno}: {len(tokens)} column(s), expected at least {ncol}", source=source)
        for key, j in columns.items():
            tok = tokens[j]
            try:
                val = float(tok) if tok else math.nan
            except ValueError:
                raise InputError(f"row {lineno}: {tok!r} is not a number", source=source,
                                 field=names[j] if j < len(names) else key) from None
            if key != "alt" and key != "limit" and not math.isfinite(val):
                raise InputError(f"row {lineno}: {tok!r} is not a finite number", source=source,
                                 field=names[j] if j < len(names) else key)
            out[key][r] = val
    for key, bound, label in (("lat", 90.0, "latitude"), ("lon", 180.0, "longitude")):
        bad = np.abs(out[key]) > bound
        if bad.any():
            r = int(np.nonzero(bad)[0][0])
            hint = " (columns swapped? expected lat, lon, altitude)" if key == "lat" else ""
            raise InputError(f"row {rows[r][0]}: {label} {out[key][r]} out of range [-{bound:g}, {bound:g}]{hint}",
                             source=source, field=names[columns[key]] if columns[key] < len(names) else key)
    if "limit" in out:
        if has_header:
            out["limit"] *= _LIMIT_SCALE.get(header[columns["limit"]], 1.0)
        lim = out["limit"]
        bad = np.isfinite(lim) & ((lim <= 0) | (lim > 200))
        if bad.any():
            r = int(np.nonzero(bad)[0][0])
            raise InputError(f"row {rows[r][0]}: speed limit {lim[r]:g} km/h outside (0, 200]", source=source,
                             field=names[columns["limit"]] if columns["limit"] < len(names) else "speed_limit_kmh")
    return out


def read_route_csv(path: str | Path, name: str | None = None):
    """Read a route CSV/TSV file into a cleaned :class:`~strategist.route.Route`."""
    from ..route import route_from_points

    path = Path(path)
    text = read_text_file(path, "a CSV/TSV of lat, lon, altitude")
    cols = parse_route_table(text, str(path))
    return route_from_points(cols["lat"], cols["lon"], cols["alt"], cols.get("limit"),
                             name=name or path.stem, source=str(path))
