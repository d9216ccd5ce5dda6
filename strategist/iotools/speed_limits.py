"""Speed-limit ranges along the route: a table of ``from_km, to_km, limit_kmh``.

A team's survey often comes as a point file without limits plus a short table of signed
limits by distance. This module reads such a table and writes it onto a
:class:`~strategist.model.route.Route`'s ``speed_limit_ms``.

The table may have a header (columns found by name: ``from_km``/``start_km``/``from``,
``to_km``/``end_km``/``to``, ``limit_kmh``/``speed_limit_kmh``/``limit``; a limit column
named ``..._ms`` or ``..._mph`` is converted; optional ``reason``/``note``) or none
(``from_km, to_km, limit_kmh[, reason]``). Comma, tab, semicolon or whitespace separated;
blank lines and ``#`` comments are skipped.

Rows apply in order, a later row overriding an earlier one where they overlap (as the
``zones`` of a waypoint route config). Outside every range the route keeps the limits it
had (from its own column, or none), unless ``default_kmh`` is given.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

from ..errors import InputError
from . import detect_delimiter, read_text_file, split_fields, table_lines

__all__ = ["SpeedRange", "read_speed_limits", "parse_speed_limits", "apply_speed_limits"]

_FROM = {"from_km", "start_km", "from", "km_from", "begin_km", "start"}
_TO = {"to_km", "end_km", "to", "km_to", "stop_km", "end"}
_LIMIT = {"limit_kmh": 1.0, "speed_limit_kmh": 1.0, "limit": 1.0, "speed_limit": 1.0, "kmh": 1.0,
          "max_speed_kmh": 1.0, "vmax_kmh": 1.0,
          "limit_ms": 3.6, "speed_limit_ms": 3.6, "limit_m_s": 3.6,
          "limit_mph": 1.609344, "speed_limit_mph": 1.609344}
_REASON = {"reason", "note", "notes", "comment", "description", "name"}


@dataclass(frozen=True)
class SpeedRange:
    """A posted limit from ``from_km`` to ``to_km`` along the route."""

    from_km: float
    to_km: float
    limit_kmh: float
    reason: str = ""
    row: int | None = None
    source: str | None = None


def _number(tok: str) -> float | None:
    try:
        return float(tok)
    except ValueError:
        return None


def parse_speed_limits(text: str, source: str = "speed limits") -> list[SpeedRange]:
    """Speed-limit ranges from the text of a table (see the module doc)."""
    lines = table_lines(text)
    if not lines:
        raise InputError("empty file: expected rows of from_km, to_km, limit_kmh", source=source)
    delim = detect_delimiter(lines[0][1])

    def split(ln: str) -> list[str]:
        return split_fields(ln, delim)

    first = split(lines[0][1])
    if all(_number(t) is None for t in first[:3]):
        header = [h.strip().lower().replace(" ", "_").replace("/", "_") for h in first]
        find = lambda names: next((j for j, h in enumerate(header) if h in names), None)  # noqa: E731
        c_from, c_to, c_lim, c_reason = find(_FROM), find(_TO), find(_LIMIT), find(_REASON)
        missing = [n for n, c in (("from_km", c_from), ("to_km", c_to), ("limit_kmh", c_lim)) if c is None]
        if missing:
            raise InputError(f"header {first} has no column for {', '.join(missing)} "
                             "(expected from_km, to_km, limit_kmh)", source=source, field="header")
        assert c_from is not None and c_to is not None and c_lim is not None  # (none missing)
        scale = _LIMIT[header[c_lim]]
        data = lines[1:]
        names = first
    else:
        c_from, c_to, c_lim, c_reason, scale = 0, 1, 2, 3, 1.0
        data = lines
        names = ["from_km", "to_km", "limit_kmh", "reason"]
    if not data:
        raise InputError("no ranges after the header (expected rows of from_km, to_km, limit_kmh)", source=source)
    need = max(c_from, c_to, c_lim) + 1
    out: list[SpeedRange] = []
    for lineno, ln in data:
        parts = split(ln)
        if delim is None and len(parts) > need:  # whitespace table: the reason is the rest
            parts = parts[:need] + [" ".join(parts[need:])]
        if len(parts) < need:
            raise InputError(f"row {lineno}: {len(parts)} field(s), expected {need} (from_km, to_km, limit_kmh)",
                             source=source)
        vals = []
        for c in (c_from, c_to, c_lim):
            v = _number(parts[c])
            if v is None or not math.isfinite(v):
                raise InputError(f"row {lineno}: {parts[c]!r} is not a number", source=source, field=names[c])
            vals.append(v)
        a, b, lim = vals[0], vals[1], vals[2] * scale
        if a < 0:
            raise InputError(f"row {lineno}: from_km {a} is negative", source=source, field=names[c_from])
        if b <= a:
            raise InputError(f"row {lineno}: to_km {b} must exceed from_km {a}", source=source, field=names[c_to])
        if not 0 < lim <= 200:
            raise InputError(f"row {lineno}: limit {vals[2]} is outside (0, 200] km/h", source=source,
                             field=names[c_lim])
        reason = parts[c_reason] if c_reason is not None and c_reason < len(parts) else ""
        out.append(SpeedRange(a, b, lim, reason, lineno, source))
    return out


def read_speed_limits(path: str | Path) -> list[SpeedRange]:
    """Read a speed-limit table file (see the module doc)."""
    path = Path(path)
    text = read_text_file(path, "a CSV of from_km, to_km, limit_kmh")
    return parse_speed_limits(text, str(path))


def apply_speed_limits(route, ranges, *, default_kmh: float | None = None, snap_m: float = 0.5):
    """The route with the ranges' limits written onto its ``speed_limit_ms``.

    Route points are inserted at range ends that fall between points (farther than
    ``snap_m`` from one), so each limit starts and ends exactly where the table says.
    ``ranges`` are :class:`SpeedRange` records or anything with ``from_km``, ``to_km`` and
    ``limit_kmh`` (e.g. :class:`~strategist.config.SpeedZone`). A range that ends beyond
    the route's end is cut there; one that starts at or beyond it is an error.
    """
    ranges = list(ranges)
    length = route.length_m
    bounds = []
    for k, r in enumerate(ranges):
        row = getattr(r, "row", None)
        where = f"row {row}" if row is not None else f"range {k + 1}"
        if not (0 <= r.from_km < r.to_km) or not (0 < r.limit_kmh <= 200):
            raise InputError(f"{where}: expected 0 <= from_km < to_km and a limit in (0, 200] km/h, got "
                             f"{r.from_km}, {r.to_km}, {r.limit_kmh}", source=getattr(r, "source", None))
        if r.from_km * 1000.0 >= length:
            raise InputError(f"{where}: from_km {r.from_km} is at or beyond the end of the route "
                             f"(km {length / 1000:.3f})", source=getattr(r, "source", None), field="from_km")
        bounds += [r.from_km * 1000.0, min(r.to_km * 1000.0, length)]
    s = np.asarray(route.distance_m, dtype=float)
    b = np.unique(np.asarray(bounds, dtype=float))
    if b.size:
        j = np.clip(np.searchsorted(s, b), 1, len(s) - 1)
        near = np.minimum(np.abs(s[j] - b), np.abs(s[j - 1] - b))
        b = b[(near > snap_m) & (b > 0) & (b < length)]
    if b.size:
        new_s = np.unique(np.concatenate([s, b]))
        interp = lambda a: np.interp(new_s, s, a)  # noqa: E731
        seg = np.clip(np.searchsorted(s, new_s, side="right") - 1, 0, len(s) - 1)
        route = replace(route, distance_m=new_s, lat=interp(route.lat), lon=interp(route.lon),
                        alt_m=interp(route.alt_m), speed_limit_ms=np.asarray(route.speed_limit_ms, float)[seg],
                        alt_raw_m=None if route.alt_raw_m is None else interp(route.alt_raw_m))
        s = new_s
    limit = np.array(route.speed_limit_ms, dtype=float, copy=True)
    mid = np.concatenate([0.5 * (s[:-1] + s[1:]), [s[-1]]])
    if default_kmh is not None:
        if not 0 < default_kmh <= 200:
            raise InputError(f"default limit {default_kmh} km/h outside (0, 200]", field="default_kmh")
        limit[:] = default_kmh / 3.6
    for r in ranges:
        inside = (mid >= r.from_km * 1000.0) & (mid < r.to_km * 1000.0)
        limit[inside] = r.limit_kmh / 3.6
    limit[-1] = limit[-2] if len(limit) > 1 else limit[-1]
    return replace(route, speed_limit_ms=limit)
