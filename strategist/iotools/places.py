"""Named places (control stops, towns) from a small table: ``lat, lon, name``.

The published BWSC stop files look like ``-14.464216,  132.261955, Katherine`` (no
header, padded with spaces, no trailing newline). Accepted here:

- with or without a header; with one, columns are found by name (``lat``/``latitude``,
  ``lon``/``lng``/``longitude``, ``name``/``place``/``town``/``stop``), in any order;
- without one, ``lat, lon, name`` or ``name, lat, lon`` (told apart by which fields are
  numbers);
- comma, tab or semicolon separated (quoted names may hold the separator), or separated
  by whitespace only (then the name is everything after the two numbers);
- any whitespace around fields, blank lines and ``#`` comments.

Each place is a :class:`Place` that keeps its file and row for error messages; pass them
to :func:`strategist.model.matching.stops_from_places` to put them on a route.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

from ..errors import InputError
from . import detect_delimiter, read_text_file, split_fields, table_lines

__all__ = ["Place", "read_places", "parse_places"]

_ALIASES = {
    "lat": {"lat", "latitude", "lat_deg", "latitude_deg", "y"},
    "lon": {"lon", "lng", "long", "longitude", "lon_deg", "longitude_deg", "x"},
    "name": {"name", "place", "place_name", "town", "stop", "stop_name", "location", "label", "control_stop"},
}


@dataclass(frozen=True)
class Place:
    """A named position, degrees WGS84."""

    name: str
    lat: float
    lon: float
    row: int | None = None
    """Line of the file it came from (1-based), if any."""
    source: str | None = None


def _number(tok: str) -> float | None:
    try:
        v = float(tok)
    except ValueError:
        return None
    return v if math.isfinite(v) else None


def _rows(text: str) -> list[tuple[int, list[str]]]:
    lines = table_lines(text)
    if not lines:
        return []
    delim = detect_delimiter(lines[0][1])
    out = []
    for lineno, ln in lines:
        if delim is None:
            parts = ln.split()
            # lat lon Name With Spaces  /  Name With Spaces lat lon
            if len(parts) > 3:
                if _number(parts[0]) is not None and _number(parts[1]) is not None:
                    parts = parts[:2] + [" ".join(parts[2:])]
                elif _number(parts[-1]) is not None and _number(parts[-2]) is not None:
                    parts = [" ".join(parts[:-2])] + parts[-2:]
        else:
            parts = split_fields(ln, delim)
        out.append((lineno, [p.strip() for p in parts]))
    return out


def parse_places(text: str, source: str = "places") -> list[Place]:
    """Places from the text of a table (see the module doc)."""
    rows = _rows(text)
    if not rows:
        raise InputError("empty file: expected rows of lat, lon, name", source=source)
    first = rows[0][1]
    header = [h.lower().replace(" ", "_") for h in first]
    known = {k: next((j for j, h in enumerate(header) if h in names), None) for k, names in _ALIASES.items()}
    numeric = [_number(t) is not None for t in first]
    if any(v is not None for v in known.values()) and sum(numeric) < 2:
        missing = [k for k, j in known.items() if j is None]
        if missing:
            raise InputError(f"header {first} has no column for {', '.join(missing)} (expected lat, lon, name)",
                             source=source, field="header")
        cols = {k: j for k, j in known.items() if j is not None}  # (all of them)
        data = rows[1:]
    else:
        if len(first) < 3:
            raise InputError(f"row {rows[0][0]}: {len(first)} field(s), expected lat, lon, name", source=source)
        if numeric[0] and numeric[1]:
            cols = {"lat": 0, "lon": 1, "name": 2}
        elif numeric[-2] and numeric[-1] and not numeric[0]:
            cols = {"name": 0, "lat": len(first) - 2, "lon": len(first) - 1}
        else:
            raise InputError(f"row {rows[0][0]}: {first} is neither a header nor lat, lon, name "
                             "(two numbers and a name)", source=source)
        data = rows
    if not data:
        raise InputError("no places after the header (expected rows of lat, lon, name)", source=source)
    need = max(cols.values()) + 1
    places: list[Place] = []
    seen: dict[str, int] = {}
    for lineno, parts in data:
        if len(parts) < need:
            raise InputError(f"row {lineno}: {len(parts)} field(s), expected {need} (lat, lon, name)", source=source)
        vals = {}
        for key in ("lat", "lon"):
            tok = parts[cols[key]]
            v = _number(tok)
            if v is None:
                raise InputError(f"row {lineno}: {tok!r} is not a number (expected {key} in degrees)",
                                 source=source, field=key)
            vals[key] = v
        name = parts[cols["name"]]
        if not name:
            raise InputError(f"row {lineno}: empty name", source=source, field="name")
        if abs(vals["lat"]) > 90:
            raise InputError(f"row {lineno}: latitude {vals['lat']} out of range [-90, 90] (columns swapped? "
                             "expected lat, lon, name)", source=source, field="lat")
        if abs(vals["lon"]) > 180:
            raise InputError(f"row {lineno}: longitude {vals['lon']} out of range [-180, 180]", source=source,
                             field="lon")
        key = name.casefold()
        if key in seen:
            raise InputError(f"row {lineno}: place {name!r} listed twice (also row {seen[key]})", source=source,
                             field="name")
        seen[key] = lineno
        places.append(Place(name, vals["lat"], vals["lon"], lineno, source))
    return places


def read_places(path: str | Path) -> list[Place]:
    """Read a table of named places (see the module doc), in file order."""
    path = Path(path)
    text = read_text_file(path, "a CSV of lat, lon, name")
    return parse_places(text, str(path))
