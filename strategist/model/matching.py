"""Coordinates to distance along the route: named places (control stops, the finish).

Geometry
--------
Route vertices and query points are placed on the WGS84 ellipsoid in Earth-centred,
Earth-fixed (ECEF) coordinates. The nearest point of the route to a query is its
orthogonal projection onto the nearest *segment* (the chord between two vertices), not the
nearest vertex; the offset is the horizontal part of the query-to-projection vector (the
component along the local vertical, the chord's sag below the ellipsoid, is removed). For
the short segments of a surveyed route (the 2017 BWSC file has up to 0.4 km) this is the
geodesic distance to within millimetres; the along-route distance is the vertex's
``distance_m`` plus the projection's fraction of the segment's length.

The global search uses a KD-tree of the vertices: all segments that can hold the nearest
point have a vertex within ``d_vertex + L_max / 2`` of the query. The GPS tracker
(:mod:`strategist.estimator.tracker`) searches only a window of the route around its last
position, and goes global only to (re)acquire or to explain a rejection.
"""

from __future__ import annotations

import math
import re
import weakref
from dataclasses import dataclass, replace
from typing import Iterable

import numpy as np

from strategist.errors import InputError
from strategist.model.geodesy import ecef_m as _ecef
from strategist.model.geodesy import ecef_up as _ecef_up

__all__ = [
    "RouteIndex",
    "RouteMatch",
    "MatchedPlace",
    "route_index",
    "place_on_route",
    "match_places",
    "stops_from_places",
    "stops_and_finish_from_places",
    "event_with_places",
    "event_on_route",
    "is_finish_name",
    "FINISH_NAME",
    "FINISH_TOLERANCE_M",
]

@dataclass(frozen=True)
class RouteMatch:
    """Where a point lies relative to the route."""

    distance_m: float
    """Distance along the route of the nearest route point, m."""
    offset_m: float
    """Horizontal distance from the point to the route, m."""
    segment: int
    """Index ``i`` of the nearest segment (from vertex ``i`` to ``i + 1``)."""


class RouteIndex:
    """Precomputed geometry of a route for nearest-segment queries (see module doc)."""

    def __init__(self, route):
        from scipy.spatial import cKDTree

        self.route = route
        self.distance_m = np.asarray(route.distance_m, dtype=float)
        p = _ecef(route.lat, route.lon)
        self._p = p[:-1]
        self._d = np.diff(p, axis=0)
        l2 = np.einsum("ij,ij->i", self._d, self._d)
        self._l2 = np.where(l2 > 0, l2, 1.0)
        self._seg_len = np.diff(self.distance_m)
        self.max_segment_m = float(np.sqrt(l2.max())) if len(l2) else 0.0
        self._tree = cKDTree(p)
        self.n_segments = len(self._seg_len)

    @property
    def length_m(self) -> float:
        return float(self.distance_m[-1])

    # -- core: project one query onto a contiguous range of segments
    def _project(self, q: np.ndarray, up: np.ndarray, i0: int, i1: int):
        """Offsets (m), along-route distances (m) for segments ``i0 .. i1 - 1``."""
        w = q - self._p[i0:i1]
        d = self._d[i0:i1]
        t = np.einsum("ij,ij->i", w, d) / self._l2[i0:i1]
        np.clip(t, 0.0, 1.0, out=t)
        r = w - t[:, None] * d
        rv = r @ up
        h2 = np.einsum("ij,ij->i", r, r) - rv * rv
        off = np.sqrt(np.maximum(h2, 0.0))
        s = self.distance_m[i0:i1] + t * self._seg_len[i0:i1]
        return off, s

    def _project_idx(self, q: np.ndarray, up: np.ndarray, seg: np.ndarray):
        w = q - self._p[seg]
        d = self._d[seg]
        t = np.clip(np.einsum("ij,ij->i", w, d) / self._l2[seg], 0.0, 1.0)
        r = w - t[:, None] * d
        rv = r @ up
        off = np.sqrt(np.maximum(np.einsum("ij,ij->i", r, r) - rv * rv, 0.0))
        return off, self.distance_m[seg] + t * self._seg_len[seg]

    def _near_segments(self, q: np.ndarray, radius_m: float | None) -> np.ndarray:
        """Indices of every segment that can hold a route point within ``radius_m`` of q
        (``None``: every segment that can hold the nearest point), sorted."""
        dv, _ = self._tree.query(q)
        r = (dv if radius_m is None else max(radius_m, dv)) + 0.5 * self.max_segment_m + 1.0
        verts = np.asarray(self._tree.query_ball_point(q, r), dtype=int)
        seg = np.concatenate([verts - 1, verts])
        return np.unique(seg[(seg >= 0) & (seg < self.n_segments)])

    def vertex_distance_m(self, lat: float, lon: float) -> float:
        """Straight-line distance from one position to the nearest route vertex, m: a
        bound on its offset from the route (the vertices lie on it), from one k-d tree
        query, where :meth:`nearest` also projects onto the segments around it."""
        q, _ = _ecef_up(float(lat), float(lon))
        return float(self._tree.query(q)[0])

    def nearest(self, lat: float, lon: float) -> RouteMatch:
        """The nearest route point to one position (global search)."""
        return self._nearest(*_ecef_up(float(lat), float(lon)))

    def _nearest(self, q: np.ndarray, up: np.ndarray) -> RouteMatch:
        seg = self._near_segments(q, None)
        off, s = self._project_idx(q, up, seg)
        k = int(np.argmin(off))
        return RouteMatch(float(s[k]), float(off[k]), int(seg[k]))

    def passes(self, lat: float, lon: float, radius_m: float, separation_m: float = 50.0) -> list[RouteMatch]:
        """The nearest point of every separate pass of the route within ``radius_m``.

        A pass is a local minimum of the distance from the point to the route, taken
        along the route; two minima are separate passes when the distance rises by at
        least ``separation_m`` between them (a loop, an out-and-back spur), else the
        nearer one stands for both (a wiggly road). Sorted by offset; a plain route gives
        at most one.
        """
        q, up = _ecef_up(float(lat), float(lon))
        return self._passes(q, up, radius_m, separation_m)

    def _passes(self, q, up, radius_m, separation_m: float = 50.0) -> list[RouteMatch]:
        seg = self._near_segments(q, radius_m)
        if seg.size == 0:
            return []
        off, s = self._project_idx(q, up, seg)
        keep = _local_passes(off, radius_m, separation_m, seg)
        out = [RouteMatch(float(s[k]), float(off[k]), int(seg[k])) for k in keep]
        return sorted(out, key=lambda m: m.offset_m)

    def window(self, lo_m: float, hi_m: float) -> tuple[int, int]:
        """Segment index range covering distances ``lo_m .. hi_m``."""
        i0 = max(0, int(np.searchsorted(self.distance_m, lo_m, side="right")) - 1)
        i1 = min(self.n_segments, int(np.searchsorted(self.distance_m, hi_m, side="left")) + 1)
        return i0, max(i1, i0 + 1)


def _local_passes(off: np.ndarray, radius_m: float, separation_m: float, seg: np.ndarray | None = None) -> list[int]:
    """Indices of the separate local minima of ``off`` (offsets of consecutive segments;
    ``seg``: their segment indices when not all consecutive) that lie within ``radius_m``."""
    n = off.size
    left = np.empty(n)
    right = np.empty(n)
    left[0] = right[-1] = np.inf
    left[1:] = off[:-1]
    right[:-1] = off[1:]
    gap = None
    if seg is not None:
        gap = np.diff(seg) > 1
        left[1:][gap] = np.inf
        right[:-1][gap] = np.inf
    mins = np.nonzero((off <= left) & (off < right) & (off <= radius_m))[0]
    if mins.size <= 1:
        return [int(k) for k in mins]
    out = [int(mins[0])]
    for b in mins[1:]:
        a = out[-1]
        if gap is not None and gap[a:b].any():
            ridge = np.inf
        else:
            ridge = float(off[a:b + 1].max())
        if ridge - max(off[a], off[b]) >= separation_m:
            out.append(int(b))
        elif off[b] < off[a]:
            out[-1] = int(b)
    return out


_INDEX_CACHE: dict[int, tuple[weakref.ref, RouteIndex]] = {}


def route_index(route) -> RouteIndex:
    """The (cached) :class:`RouteIndex` of a route; a RouteIndex is returned as is."""
    if isinstance(route, RouteIndex):
        return route
    key = id(route)
    hit = _INDEX_CACHE.get(key)
    if hit is not None and hit[0]() is route:
        return hit[1]
    idx = RouteIndex(route)

    # The cache bound now: at the interpreter's exit the module's globals are gone first.
    def forget(_r, k=key, cache=_INDEX_CACHE) -> None:
        cache.pop(k, None)

    try:
        ref = weakref.ref(route, forget)
    except TypeError:  # not weak-referenceable: do not cache
        return idx
    _INDEX_CACHE[key] = (ref, idx)
    return idx


# ----------------------------------------------------------------------- named places
def place_on_route(route, lat: float, lon: float, max_offset_m: float = 3000.0, *,
                   name: str | None = None, after_m: float | None = None) -> tuple[float, float]:
    """Distance along the route of a place, and how far the place is from the route.

    Parameters
    ----------
    route : Route or RouteIndex
    lat, lon : float
        The place, degrees WGS84.
    max_offset_m : float
        Farther than this from the route is an error.
    name : str, optional
        The place's name, for the error message.
    after_m : float, optional
        Where the route passes the place more than once, prefer the nearest pass at or
        beyond this distance (e.g. the previous place's).

    Returns
    -------
    (distance_m, offset_m)

    Raises
    ------
    InputError
        The place is farther than ``max_offset_m`` from every part of the route.
    """
    idx = route_index(route)
    if not (math.isfinite(lat) and math.isfinite(lon)) or abs(lat) > 90 or abs(lon) > 180:
        who = f"place {name!r}" if name else "place"
        raise InputError(f"{who} has invalid coordinates ({lat}, {lon}): expected degrees, "
                         "latitude in [-90, 90], longitude in [-180, 180]", field=name)
    passes = idx.passes(lat, lon, max_offset_m)
    if not passes:
        m = idx.nearest(lat, lon)
        who = f"place {name!r}" if name else f"position ({lat:.5f}, {lon:.5f})"
        raise InputError(
            f"{who} is {m.offset_m / 1000:.2f} km from the route (tolerance {max_offset_m / 1000:.2f} km); "
            f"the nearest route point is at km {m.distance_m / 1000:.1f}. "
            "Check the coordinates (lat, lon order, sign) or raise the tolerance.", field=name)
    best = passes[0]
    if after_m is not None and len(passes) > 1:
        later = [p for p in passes if p.distance_m >= after_m]
        if later:
            best = min(later, key=lambda p: p.offset_m)
    return best.distance_m, best.offset_m


@dataclass(frozen=True)
class MatchedPlace:
    name: str
    lat: float
    lon: float
    distance_m: float
    offset_m: float
    role: str
    """"start", "stop" or "finish"."""


def _place_fields(p) -> tuple[str, float, float, int | None, str | None]:
    if isinstance(p, dict):
        return str(p["name"]), float(p["lat"]), float(p["lon"]), p.get("row"), p.get("source")
    if isinstance(p, (tuple, list)):
        name, lat, lon = p[:3]
        return str(name), float(lat), float(lon), None, None
    return str(p.name), float(p.lat), float(p.lon), getattr(p, "row", None), getattr(p, "source", None)


FINISH_NAME = re.compile(r"\b(finish|adelaide(?![\s_-]*river)|timing[\s_-]*line|end)\b", re.IGNORECASE)
"""A place whose name matches this (the whole word ``finish``, ``adelaide``, ``timing line``
or ``end``, any case: ``Finish``, ``Adelaide (timing line)``, ``Route end``; not ``Adelaide
River``, a town 110 km south of Darwin) names the finish when it is the last place."""

FINISH_TOLERANCE_M = 50_000.0
"""A last place this close to the route's end is the finish. BWSC's timed section ends on
Adelaide's outskirts, about 22 km before the end of most published routes (Victoria Square);
the nearest control stop before it, Port Augusta, is some 280 km away."""


def is_finish_name(name: str) -> bool:
    """Whether a place's name says it is the finish (:data:`FINISH_NAME`)."""
    return FINISH_NAME.search(name) is not None


def match_places(route, places: Iterable, *, max_offset_m: float = 3000.0, start_tolerance_m: float = 2000.0,
                 finish_tolerance_m: float = FINISH_TOLERANCE_M) -> list[MatchedPlace]:
    """Put named places on the route, in route order.

    ``places`` are :class:`~strategist.iotools.places.Place` records, mappings with
    ``name, lat, lon`` or ``(name, lat, lon)`` tuples. Roles:

    - a first place within ``start_tolerance_m`` (2 km) of the route's start is its
      ``"start"``;
    - the last place (in route order, unless it is the start) is the ``"finish"`` when it
      lies within ``finish_tolerance_m`` (50 km) of the route's end, or when its name says
      so (:data:`FINISH_NAME`: the whole word ``finish``, ``adelaide``, ``timing line`` or
      ``end``, any case), wherever it is;
    - every other place is a ``"stop"``.
    """
    idx = route_index(route)
    out: list[MatchedPlace] = []
    prev = None
    for p in places:
        name, lat, lon, row, source = _place_fields(p)
        try:
            s, off = place_on_route(idx, lat, lon, max_offset_m, name=name, after_m=prev)
        except InputError as exc:
            raise InputError(exc.reason, source=source,
                             field=f"row {row} ({name})" if row is not None else name) from None
        out.append(MatchedPlace(name, lat, lon, s, off, "stop"))
        prev = s
    out.sort(key=lambda m: m.distance_m)
    if out and out[0].distance_m <= start_tolerance_m:
        out[0] = replace(out[0], role="start")
    if out and out[-1].role == "stop" and (idx.length_m - out[-1].distance_m <= finish_tolerance_m
                                           or is_finish_name(out[-1].name)):
        out[-1] = replace(out[-1], role="finish")
    return out


def stops_and_finish_from_places(route, places: Iterable, *, max_offset_m: float = 3000.0,
                                 duration_min: float = 30.0, start_tolerance_m: float = 2000.0,
                                 finish_tolerance_m: float = FINISH_TOLERANCE_M) -> tuple[list, float | None]:
    """Control stops (:class:`~strategist.config.ControlStop`, km along the route, in route
    order) from places, and the finish's km (None if no place is the finish).

    The roles are those of :func:`match_places`: a first place within 2 km of the route's
    start is the start, and the last place is the finish when it lies within 50 km of the
    route's end or its name says so (``finish``, ``Adelaide``, ``timing line``, ``end``);
    neither is a stop.

    Raises
    ------
    InputError
        A place lies farther than ``max_offset_m`` from the route (the message names it).
    """
    from strategist.config import ControlStop

    matched = match_places(route, places, max_offset_m=max_offset_m, start_tolerance_m=start_tolerance_m,
                           finish_tolerance_m=finish_tolerance_m)
    stops = [ControlStop(name=m.name, km=m.distance_m / 1000.0, duration_min=duration_min, lat=m.lat, lon=m.lon)
             for m in matched if m.role == "stop"]
    finish = next((m.distance_m / 1000.0 for m in matched if m.role == "finish"), None)
    return stops, finish


def stops_from_places(route, places: Iterable, *, max_offset_m: float = 3000.0, duration_min: float = 30.0,
                      start_tolerance_m: float = 2000.0, finish_tolerance_m: float = FINISH_TOLERANCE_M) -> list:
    """Control stops (:class:`~strategist.config.ControlStop`, km along the route) from places.

    The start and the finish (see :func:`stops_and_finish_from_places`) are not stops.
    Stops are returned in route order.

    Raises
    ------
    InputError
        A place lies farther than ``max_offset_m`` from the route (the message names it).
    """
    return stops_and_finish_from_places(route, places, max_offset_m=max_offset_m, duration_min=duration_min,
                                        start_tolerance_m=start_tolerance_m,
                                        finish_tolerance_m=finish_tolerance_m)[0]


def event_with_places(event, route, places: Iterable, source: str = "control stops"):
    """The event with its control stops replaced by ``places`` put on the route (a stops
    file, ``--stops``): a stop whose name is one of the event's keeps that stop's duration
    and closing time; a finish place (see :func:`stops_and_finish_from_places`) becomes
    the event's ``finish_km``. Bad input raises InputError naming ``source``."""
    stops, finish_km = stops_and_finish_from_places(route, places)
    return event.with_control_stops(stops, source=source, finish_km=finish_km)


def event_on_route(event, route, source: str = "event", max_offset_m: float = 3000.0):
    """The event with each control stop moved to where the route passes its coordinates
    (within ``max_offset_m``), keeping its name, duration and closing time: an event's km
    belong to the route they were measured on (the embedded one), its coordinates to any.

    Unchanged if the event has no stops or any stop lacks ``lat``/``lon``. Where the route
    passes a place twice, the pass after the previous stop is taken.

    Raises
    ------
    InputError
        A stop lies farther than ``max_offset_m`` from the route, or the stops come out of
        route order; the message names the stop (field ``control_stops[i]``).
    """
    stops = event.control_stops
    if not stops or any(s.lat is None or s.lon is None for s in stops):
        return event
    idx = route_index(route)
    moved, prev = [], None
    for i, st in enumerate(stops):
        try:
            s_m, _ = place_on_route(idx, st.lat, st.lon, max_offset_m, name=st.name, after_m=prev)
        except InputError as exc:
            raise InputError(f"{exc.reason} (placing the event's stops on route {route.name!r} by coordinates)",
                             source=source, field=f"control_stops[{i}] ({st.name})") from None
        if prev is not None and s_m <= prev:
            raise InputError(f"control stop {st.name!r} lies at km {s_m / 1000:.1f} of route {route.name!r}, not "
                             f"after the stop before it (km {prev / 1000:.1f}): the stops' coordinates are not in "
                             "the route's order (wrong direction or wrong route?)", source=source,
                             field=f"control_stops[{i}] ({st.name})")
        moved.append(st.model_copy(update={"km": s_m / 1000.0}))
        prev = s_m
    return event.with_control_stops(moved, source=source)
