"""Routes from GPX files (gpxpy): tracks, or routes when the file has no track points.

All track segments of all tracks are joined in file order into one polyline (a gap
between the end of one segment and the start of the next is bridged by a straight line
and counted in the distance); the elevation of each point is its ``<ele>`` (missing
values are filled by the elevation cleaning; a file without any elevation is an error,
since a flat profile would silently change the plan). GPX has no speed limits: combine
with :mod:`strategist.iotools.speed_limits`. Named waypoints (``<wpt>``) can be read as
places with :func:`read_gpx_places`.
"""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np

from ..errors import InputError
from . import read_text_file

__all__ = ["read_route_gpx", "parse_gpx_points", "read_gpx_places"]


def _parse(path: Path):
    try:
        import gpxpy
        import gpxpy.gpx
    except ImportError:  # pragma: no cover - gpxpy is a dependency
        raise InputError("reading GPX needs the gpxpy package (pip install gpxpy)", source=str(path)) from None
    text = read_text_file(path, "a GPX file")
    try:
        return gpxpy.parse(text), text
    except gpxpy.gpx.GPXException as exc:
        msg = str(exc)
        where = ""
        m = re.search(r"\.\.\. (.+?) \(", msg)
        if m:  # gpxpy names the bad value but not its line: find it
            for i, line in enumerate(text.splitlines(), 1):
                if m.group(1) in line:
                    where = f"line {i}: "
                    break
        raise InputError(f"{where}not valid GPX ({msg}); expected <trk>/<trkseg>/<trkpt lat=.. lon=..> "
                         "or <rte>/<rtept> elements", source=str(path)) from None


def parse_gpx_points(path: str | Path) -> tuple[np.ndarray, np.ndarray, np.ndarray, str]:
    """Latitude, longitude, elevation (NaN where missing) of a GPX file's route, and a name.

    Track points if the file has any (all tracks, all segments, in order), else route
    points (all routes, in order).
    """
    path = Path(path)
    gpx, _ = _parse(path)
    pts = [p for trk in gpx.tracks for seg in trk.segments for p in seg.points]
    kind = "track"
    name = next((t.name for t in gpx.tracks if t.name), None)
    if not pts:
        pts = [p for rte in gpx.routes for p in rte.points]
        kind = "route"
        name = next((r.name for r in gpx.routes if r.name), None)
    if not pts:
        what = f" (it holds {len(gpx.waypoints)} waypoint(s) only)" if gpx.waypoints else ""
        raise InputError(f"no track or route points{what}: expected <trk><trkseg><trkpt> or <rte><rtept>",
                         source=str(path))
    if len(pts) < 2:
        raise InputError(f"only {len(pts)} {kind} point: a route needs at least 2", source=str(path))
    lat = np.array([p.latitude for p in pts], dtype=float)
    lon = np.array([p.longitude for p in pts], dtype=float)
    ele = np.array([np.nan if p.elevation is None else p.elevation for p in pts], dtype=float)
    if not np.isfinite(ele).any():
        raise InputError(f"no elevation in any of the {len(pts)} {kind} points: expected <ele> in metres",
                         source=str(path), field="ele")
    return lat, lon, ele, name or gpx.name or path.stem


def read_route_gpx(path: str | Path, name: str | None = None) -> dict:
    """A GPX file's track (or route) points as data: ``lat``, ``lon`` (degrees) and
    ``alt`` (m) arrays, ``limit`` None, the ``name`` and the ``source``; the route is
    built from them by :func:`strategist.model.route.load_route`."""
    path = Path(path)
    lat, lon, ele, gname = parse_gpx_points(path)
    return {"lat": lat, "lon": lon, "alt": ele, "limit": None, "name": name or gname, "source": str(path)}


def read_gpx_places(path: str | Path) -> list:
    """The named waypoints (``<wpt>`` with ``<name>``) of a GPX file as places."""
    from .places import Place

    path = Path(path)
    gpx, _ = _parse(path)
    out = [Place(w.name.strip(), float(w.latitude), float(w.longitude), None, str(path))
           for w in gpx.waypoints if w.name and w.name.strip()]
    if not out:
        raise InputError("no named waypoints: expected <wpt lat=.. lon=..><name>..</name></wpt>", source=str(path))
    return out
