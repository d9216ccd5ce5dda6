"""Routes: load, clean and resample onto the planning grid (MODEL.md section 1).

A :class:`Route` is a polyline with distance along the road, position, a cleaned
elevation profile and road speed limits. :func:`build_grid` cuts it into the planning
segments: ``step_km`` long, with a node at every control stop, at the finish and at every
speed-limit change, so that each segment has one slope, one heading and one limit.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace
from functools import lru_cache
from pathlib import Path
from typing import Any

import numpy as np
from scipy.ndimage import gaussian_filter1d

from strategist.config import RouteConfig
from strategist.errors import InputError
from strategist.model.geodesy import geodesic_azimuth_deg, geodesic_distance_m, wgs84

__all__ = [
    "Route",
    "ElevationReport",
    "PlanningGrid",
    "route_from_points",
    "route_from_config",
    "clean_elevation",
    "build_grid",
    "load_route",
]


# ------------------------------------------------------------------------ elevation
@dataclass(frozen=True)
class ElevationReport:
    """What elevation cleaning changed."""

    outliers_replaced: int
    max_grade_raw: float
    max_grade_clean: float
    steps_over_10pct_raw: int
    steps_over_10pct_clean: int


def _grades(distance_m: np.ndarray, alt_m: np.ndarray) -> np.ndarray:
    ds = np.diff(distance_m)
    return np.diff(alt_m) / np.where(ds > 0, ds, np.nan)


def clean_elevation(distance_m, alt_m, *, window_m: float = 2000.0, threshold_m: float = 25.0,
                    smooth_m: float = 300.0, sample_m: float = 25.0) -> tuple[np.ndarray, ElevationReport]:
    """Remove elevation outliers and smooth the profile in the distance domain.

    Outliers: a Hampel filter, points further than ``max(threshold_m, 3.5 MAD)`` from
    the running median over ``window_m``, are replaced by interpolation between their
    neighbours. The profile is then resampled every ``sample_m`` and smoothed with a
    Gaussian of standard deviation ``smooth_m``, which turns the survey's steps into
    ramps without flattening real hills (those are kilometres long).

    Parameters
    ----------
    distance_m : array
        Distance along the route, strictly increasing, m.
    alt_m : array
        Raw altitude, m. NaN marks missing values.

    Returns
    -------
    alt_clean_m : array
        Cleaned altitude at the same points, m.
    report : ElevationReport
    """
    s = np.asarray(distance_m, dtype=float)
    z = np.asarray(alt_m, dtype=float)
    raw_grades = np.abs(_grades(s, z))
    good = np.isfinite(z)
    if good.sum() < 2:
        raise InputError("fewer than two valid altitudes", field="alt_m")
    # Running median on a uniform grid (robust to uneven point spacing).
    grid = np.arange(s[0], s[-1] + sample_m, sample_m)
    zg = np.interp(grid, s[good], z[good])
    half = max(1, int(round(window_m / 2 / sample_m)))
    from scipy.ndimage import median_filter

    med = median_filter(zg, size=2 * half + 1, mode="nearest")
    dev = np.abs(zg - med)
    mad = median_filter(dev, size=2 * half + 1, mode="nearest")
    limit = np.maximum(threshold_m, 3.5 * 1.4826 * mad)
    med_at = np.interp(s, grid, med)
    lim_at = np.interp(s, grid, limit)
    outlier = good & (np.abs(z - med_at) > lim_at)
    good &= ~outlier
    zg = np.interp(grid, s[good], z[good])
    zg = gaussian_filter1d(zg, smooth_m / sample_m, mode="nearest")
    z_clean = np.interp(s, grid, zg)
    clean_grades = np.abs(_grades(s, z_clean))
    report = ElevationReport(
        outliers_replaced=int(outlier.sum() + (~np.isfinite(z)).sum()),
        max_grade_raw=float(np.nanmax(raw_grades)) if raw_grades.size else 0.0,
        max_grade_clean=float(np.nanmax(clean_grades)) if clean_grades.size else 0.0,
        steps_over_10pct_raw=int(np.sum(raw_grades > 0.1)),
        steps_over_10pct_clean=int(np.sum(clean_grades > 0.1)),
    )
    return z_clean, report


# ---------------------------------------------------------------------------- route
@dataclass(frozen=True)
class Route:
    """A cleaned route polyline.

    ``speed_limit_ms[i]`` applies from point ``i`` to point ``i + 1`` (NaN: no posted
    limit, only the car's own top speed).
    """

    name: str
    source: str
    distance_m: np.ndarray
    lat: np.ndarray
    lon: np.ndarray
    alt_m: np.ndarray
    speed_limit_ms: np.ndarray
    alt_raw_m: np.ndarray | None = None
    elevation_report: ElevationReport | None = None
    places: tuple[tuple[str, float], ...] = field(default=())
    """Named places (name, distance_m) the route knows, e.g. towns of a waypoint route."""
    smooth_m: float = 300.0
    """Elevation smoothing the route was cleaned with (to rebuild it from raw points)."""

    @property
    def length_m(self) -> float:
        return float(self.distance_m[-1])

    def position_at(self, distance_m) -> tuple[np.ndarray, np.ndarray]:
        """Latitude and longitude (degrees) at distances along the route."""
        d = np.asarray(distance_m, dtype=float)
        return np.interp(d, self.distance_m, self.lat), np.interp(d, self.distance_m, self.lon)

    def altitude_at(self, distance_m) -> np.ndarray:
        """Cleaned altitude (m) at distances along the route."""
        return np.interp(np.asarray(distance_m, dtype=float), self.distance_m, self.alt_m)

    def speed_limit_at(self, distance_m) -> np.ndarray:
        """Posted limit (m/s, NaN where none) in force at distances along the route."""
        d = np.asarray(distance_m, dtype=float)
        i = np.clip(np.searchsorted(self.distance_m, d, side="right") - 1, 0, len(self.distance_m) - 1)
        return self.speed_limit_ms[i]

    def heading_between(self, d0, d1) -> np.ndarray:
        """Geodesic azimuth (deg from north) of the chord from distance d0 to d1."""
        la0, lo0 = self.position_at(d0)
        la1, lo1 = self.position_at(d1)
        return geodesic_azimuth_deg(la0, lo0, la1, lo1)

    def limit_changes_m(self) -> np.ndarray:
        """Distances where the posted speed limit changes."""
        lim = np.nan_to_num(self.speed_limit_ms, nan=-1.0)
        idx = np.nonzero(np.diff(lim) != 0)[0] + 1
        return self.distance_m[idx]

    def truncated(self, end_m: float) -> "Route":
        """The route up to ``end_m`` (a point is added at ``end_m``)."""
        if end_m >= self.length_m:
            return self
        keep = self.distance_m < end_m
        lat_e, lon_e = self.position_at(end_m)
        cat = lambda a, v: np.concatenate([a[keep], np.atleast_1d(v)])  # noqa: E731
        return replace(
            self,
            distance_m=cat(self.distance_m, end_m),
            lat=cat(self.lat, lat_e),
            lon=cat(self.lon, lon_e),
            alt_m=cat(self.alt_m, self.altitude_at(end_m)),
            speed_limit_ms=cat(self.speed_limit_ms, self.speed_limit_at(end_m)),
            alt_raw_m=(None if self.alt_raw_m is None
                       else cat(self.alt_raw_m, np.interp(end_m, self.distance_m, self.alt_raw_m))),
            places=tuple(p for p in self.places if p[1] <= end_m),
        )


def route_from_points(lat, lon, alt_m, speed_limit_kmh=None, *, name: str = "route", source: str = "",
                      distance_m=None, smooth_m: float = 300.0) -> Route:
    """Build a :class:`Route` from raw points: geodesic distance, then cleaned elevation.

    Parameters
    ----------
    lat, lon : array
        Degrees (WGS84).
    alt_m : array
        Raw altitude, m (may hold faults; NaN for missing).
    speed_limit_kmh : array, optional
        Posted limit from each point to the next, km/h (NaN: none).
    distance_m : array, optional
        Distance along the road, m; default: cumulative geodesic distance.
    smooth_m : float
        Length scale of the elevation smoothing, m (see :func:`clean_elevation`).
    """
    lat = np.asarray(lat, dtype=float)
    lon = np.asarray(lon, dtype=float)
    alt = np.asarray(alt_m, dtype=float)
    n = len(lat)
    src = source or name
    if n < 2:
        raise InputError(f"a route needs at least 2 points, got {n}", source=src)
    for label, arr in (("lat", lat), ("lon", lon)):
        bad = np.nonzero(~np.isfinite(arr))[0]
        if bad.size:
            raise InputError(f"not a number at point {bad[0] + 1}", source=src, field=label)
    if np.any(np.abs(lat) > 90):
        i = int(np.nonzero(np.abs(lat) > 90)[0][0])
        raise InputError(f"latitude {lat[i]} out of range [-90, 90] at point {i + 1} (columns swapped?)", source=src,
                         field="lat")
    if np.any(np.abs(lon) > 180):
        i = int(np.nonzero(np.abs(lon) > 180)[0][0])
        raise InputError(f"longitude {lon[i]} out of range [-180, 180] at point {i + 1}", source=src, field="lon")
    limit = (np.full(n, np.nan) if speed_limit_kmh is None else np.asarray(speed_limit_kmh, dtype=float)) / 3.6
    if distance_m is None:
        step = geodesic_distance_m(lat[:-1], lon[:-1], lat[1:], lon[1:])
        keep = np.concatenate([[True], step > 0.01])  # drop repeated points
        lat, lon, alt, limit = lat[keep], lon[keep], alt[keep], limit[keep]
        step = step[keep[1:]]
        distance = np.concatenate([[0.0], np.cumsum(step)])
    else:
        distance = np.asarray(distance_m, dtype=float)
        if np.any(np.diff(distance) <= 0):
            raise InputError("distances must increase strictly", source=src, field="distance_m")
    if distance[-1] < 1000.0:
        raise InputError(f"route is only {distance[-1]:.0f} m long", source=src)
    alt_clean, report = clean_elevation(distance, alt, smooth_m=smooth_m)
    return Route(name, src, distance, lat, lon, alt_clean, limit, alt_raw_m=alt, elevation_report=report,
                 smooth_m=smooth_m)


def route_from_config(cfg: RouteConfig, source: str = "") -> Route:
    """Build the route of a waypoint config: densified great circles between places.

    Distances come from the waypoints' km (road distance, longer than the great circle).
    Between places the altitude is pvlib's global altitude grid
    (:func:`pvlib.location.lookup_altitude`, ~9 km cells), tied to the known elevation of
    each place over 20 km either side.
    """
    from strategist.iotools.pvlib_maps import altitude_m

    wp = cfg.waypoints
    km = np.array([w.km for w in wp])
    end_km = cfg.finish_km if cfg.finish_km is not None else km[-1]
    zones = cfg.speed_limits.zones
    breaks: list[Any] = [km, [end_km]] + [[z.from_km, z.to_km] for z in zones]
    sl = cfg.speed_limits
    for w in wp:
        if w.town_zone_km > 0:
            h = w.town_zone_km / 2
            breaks.append([w.km - h - sl.approach_km, w.km - h, w.km + h, w.km + h + sl.approach_km])
    pts = np.unique(np.concatenate([np.arange(0.0, km[-1], cfg.densify_km)] + [np.atleast_1d(b) for b in breaks]))
    pts = pts[(pts >= 0) & (pts <= km[-1])]
    # Position: along the great circle between consecutive waypoints, by fraction of km.
    lat = np.empty_like(pts)
    lon = np.empty_like(pts)
    geod = wgs84()
    seg = np.clip(np.searchsorted(km, pts, side="right") - 1, 0, len(wp) - 2)
    for i in range(len(wp) - 1):
        sel = seg == i
        if not sel.any():
            continue
        a, b = wp[i], wp[i + 1]
        az, _, dist = geod.inv(a.lon, a.lat, b.lon, b.lat)
        frac = (pts[sel] - a.km) / (b.km - a.km)
        lo, la, _ = geod.fwd(np.full(sel.sum(), a.lon), np.full(sel.sum(), a.lat), np.full(sel.sum(), az), frac * dist)
        lat[sel], lon[sel] = la, lo
    # Elevation: the global grid (28 m steps, ~9 km cells) sampled every 2 km, offset to
    # match the places, and smoothed over kilometres so its cell edges do not read as hills.
    coarse = np.unique(np.concatenate([np.arange(0.0, km[-1], 2.0), km]))
    c_lat, c_lon = np.interp(coarse, pts, lat), np.interp(coarse, pts, lon)
    # Where a great circle cuts a coast the grid holds sea-floor depths: the road is at the shore.
    grid_alt = np.maximum(altitude_m(c_lat, c_lon), 0.0)
    # Tie to each place's elevation over +-20 km only: a wrong grid cell at one town must
    # not tilt the whole leg to the next.
    off = np.array([w.elevation_m for w in wp]) - np.interp(km, coarse, grid_alt)
    weight = np.maximum(0.0, 1.0 - np.abs(coarse[:, None] - km[None, :]) / 20.0)
    alt = np.interp(pts, coarse, np.maximum(grid_alt + weight @ off, 0.0))
    # Speed limits: default, then explicit zones, then town zones with approaches.
    mid = np.concatenate([(pts[:-1] + pts[1:]) / 2, [pts[-1]]])
    limit = np.full_like(pts, sl.default_kmh)
    for z in zones:
        limit[(mid >= z.from_km) & (mid < z.to_km)] = z.limit_kmh
    for w in wp:
        if w.town_zone_km <= 0:
            continue
        h = w.town_zone_km / 2
        town = w.town_limit_kmh or sl.town_kmh
        appr = (mid >= w.km - h - sl.approach_km) & (mid < w.km + h + sl.approach_km)
        limit[appr] = np.minimum(limit[appr], max(sl.approach_kmh, town))
        limit[(mid >= w.km - h) & (mid < w.km + h)] = town
    route = route_from_points(lat, lon, alt, limit, name=cfg.name, source=source or cfg.name,
                              distance_m=pts * 1000.0, smooth_m=3000.0)
    route = replace(route, places=tuple((w.name, w.km * 1000.0) for w in wp))
    return route.truncated(end_km * 1000.0)


@lru_cache(maxsize=8)
def _route_from_toml(path: str, mtime_ns: int) -> Route:
    # Cached on (path, mtime): building a waypoint route samples pvlib's altitude grid.
    from strategist.config import load_route_config

    return route_from_config(load_route_config(path), source=path)


def load_route(path: str | Path | None = None) -> Route:
    """Load a route file: a waypoint TOML (the default), a GPX track or route, or a
    CSV/TSV of points (any other suffix: ``.csv``, ``.tsv``, ``.txt``, ...).

    CSV files may have a header (``lat, lon, alt_m[, speed_limit_kmh]``, other common
    spellings in any case accepted, units in parentheses such as ``Elevation (metres)``,
    other columns ignored: :mod:`strategist.iotools.route_csv`) or none (``lat,lon,alt``
    columns, as in published BWSC files); fields separated by commas, tabs, semicolons
    (then decimal commas are read) or whitespace.
    """
    from strategist.config import default_config

    if path is None:
        path = default_config("route")
    path = Path(path)
    suffix = path.suffix.lower()
    if suffix == ".toml":
        return _route_from_toml(str(path.resolve()), path.stat().st_mtime_ns if path.exists() else 0)
    if suffix == ".gpx":
        from strategist.iotools.gpx import read_route_gpx

        pts = read_route_gpx(path)
    else:
        from strategist.iotools.route_csv import read_route_csv  # .csv, .tsv, .txt, ...

        pts = read_route_csv(path)
    return route_from_points(pts["lat"], pts["lon"], pts["alt"], pts["limit"], name=pts["name"], source=pts["source"])


# ---------------------------------------------------------------------- planning grid
@dataclass(frozen=True)
class PlanningGrid:
    """The NLP's space grid: nodes ``s_0 < ... < s_N`` and per-segment route data."""

    node_m: np.ndarray
    seg_slope: np.ndarray
    """Mean slope of each segment, rise over run (positive uphill)."""
    seg_grade_std: np.ndarray
    """Standard deviation of the slope over 100 m steps inside each segment: the hills
    a segment's mean slope hides, which cost battery losses (they are convex in power)."""
    seg_heading_deg: np.ndarray
    seg_limit_ms: np.ndarray
    """Speed limit of each segment: road limit capped by the car's top speed."""
    seg_mid_lat: np.ndarray
    seg_mid_lon: np.ndarray
    seg_alt_m: np.ndarray
    node_lat: np.ndarray
    node_lon: np.ndarray
    stop_nodes: tuple[int, ...]
    stop_names: tuple[str, ...]
    stop_duration_s: tuple[float, ...]
    step_m: float

    @property
    def n_segments(self) -> int:
        return len(self.node_m) - 1

    @property
    def seg_length_m(self) -> np.ndarray:
        return np.diff(self.node_m)

    @property
    def seg_mid_m(self) -> np.ndarray:
        return 0.5 * (self.node_m[:-1] + self.node_m[1:])

    def segment_at(self, distance_m: float) -> int:
        """The segment holding ``distance_m`` (the last one at and past the finish, the
        first before the start)."""
        return int(np.clip(np.searchsorted(self.node_m, distance_m, side="right") - 1, 0, self.n_segments - 1))

    @property
    def node_limit_ms(self) -> np.ndarray:
        """Speed bound at nodes: the lower limit of the adjacent segments."""
        lim = self.seg_limit_ms
        return np.minimum(np.concatenate([lim[:1], lim]), np.concatenate([lim, lim[-1:]]))

    @property
    def stop_duration_at_node_s(self) -> np.ndarray:
        d = np.zeros(len(self.node_m))
        for n, dur in zip(self.stop_nodes, self.stop_duration_s):
            d[n] += dur
        return d

    def coarsened(self, factor: int) -> tuple[PlanningGrid, np.ndarray, np.ndarray]:
        """A grid of about ``factor`` of these segments in one, on a subset of these nodes
        (every control stop, the finish and every speed-limit change kept), for a cheap
        first solve. Returns it, its nodes' indices here, and for each of its segments
        the segment here at its middle (whose sun and weather it takes)."""
        n = self.n_segments
        keep = np.zeros(n + 1, dtype=bool)
        keep[::factor] = True
        keep[[0, n, *self.stop_nodes]] = True
        keep[1:-1] |= self.seg_limit_ms[1:] != self.seg_limit_ms[:-1]
        nodes = np.flatnonzero(keep)
        seg = np.searchsorted(nodes, np.arange(n), side="right") - 1  # its segment holding each of ours
        h = self.seg_length_m

        def mean(a):
            return np.bincount(seg, h * a, len(nodes) - 1) / np.bincount(seg, h, len(nodes) - 1)

        slope = mean(self.seg_slope)
        spread = np.sqrt(mean(self.seg_grade_std**2 + (self.seg_slope - slope[seg]) ** 2))
        mid = np.searchsorted(self.node_m, 0.5 * (self.node_m[nodes[:-1]] + self.node_m[nodes[1:]]), side="right") - 1
        grid = PlanningGrid(
            node_m=self.node_m[nodes], seg_slope=slope, seg_grade_std=spread, seg_heading_deg=self.seg_heading_deg[mid],
            seg_limit_ms=np.minimum.reduceat(self.seg_limit_ms, nodes[:-1]), seg_mid_lat=self.seg_mid_lat[mid],
            seg_mid_lon=self.seg_mid_lon[mid], seg_alt_m=self.seg_alt_m[mid], node_lat=self.node_lat[nodes],
            node_lon=self.node_lon[nodes], stop_nodes=tuple(int(k) for k in np.searchsorted(nodes, self.stop_nodes)),
            stop_names=self.stop_names, stop_duration_s=self.stop_duration_s, step_m=self.step_m * factor,
        )
        return grid, nodes, mid


def build_grid(route: Route, *, step_m: float, stops_m=(), stop_names=(), stop_duration_s=(),
               finish_m: float | None = None, car_max_speed_ms: float, max_grade: float = 0.12,
               min_segment_m: float = 100.0) -> PlanningGrid:
    """Cut a route into planning segments of about ``step_m``.

    Nodes are placed at every control stop, the finish and every speed-limit change
    (closer than ``min_segment_m`` to a node already there: merged), and the stretches
    between them are split evenly. Per segment: mean slope from the cleaned elevation,
    clipped to ``max_grade``; chord heading; the lowest posted limit inside it, capped by
    the car's top speed.
    """
    finish = route.length_m if finish_m is None else float(finish_m)
    if finish > route.length_m + 1.0:
        raise InputError(f"finish at km {finish / 1000:.1f} lies beyond the end of the route "
                         f"(km {route.length_m / 1000:.1f})",
                         field="finish_km")
    stops_m = np.asarray(stops_m, dtype=float)
    for name, s in zip(stop_names, stops_m):
        if not 0 < s < finish:
            raise InputError(f"control stop {name!r} at km {s / 1000:.1f} is not on the route "
                             f"(0 to {finish / 1000:.1f} km)",
                             field="control_stops")
    fixed = np.unique(np.concatenate([[0.0, finish], stops_m]))
    changes = route.limit_changes_m()
    changes = changes[(changes > 0) & (changes < finish)]
    soft: list[float] = []
    for c in changes:  # sorted; a limit change too close to a stop or another change is merged
        if np.min(np.abs(fixed - c)) >= min_segment_m and (not soft or c - soft[-1] >= min_segment_m):
            soft.append(float(c))
    breaks = np.unique(np.concatenate([fixed, soft]))
    nodes = [breaks[:1]]
    for a, b in zip(breaks[:-1], breaks[1:]):
        n = max(1, int(round((b - a) / step_m)))
        nodes.append(np.linspace(a, b, n + 1)[1:])
    node_m = np.concatenate(nodes)
    h = np.diff(node_m)
    alt_nodes = route.altitude_at(node_m)
    slope = np.clip(np.diff(alt_nodes) / h, -max_grade, max_grade)
    # Lowest posted limit inside each segment: sample the limit at route points inside it.
    seg_of_pt = np.searchsorted(node_m, route.distance_m, side="right") - 1
    lim = np.full(len(h), np.inf)
    inside = (seg_of_pt >= 0) & (seg_of_pt < len(h)) & np.isfinite(route.speed_limit_ms)
    np.minimum.at(lim, seg_of_pt[inside], route.speed_limit_ms[inside])
    lim_start = route.speed_limit_at(node_m[:-1])  # the limit in force where the segment starts
    lim = np.fmin(lim, np.where(np.isfinite(lim_start), lim_start, np.inf))
    lim = np.minimum(lim, car_max_speed_ms)
    mid = 0.5 * (node_m[:-1] + node_m[1:])
    mid_lat, mid_lon = route.position_at(mid)
    # Slope spread inside each segment, on 100 m steps of the cleaned profile.
    fine = np.unique(np.concatenate([np.arange(node_m[0], node_m[-1], 100.0), node_m]))
    fine_slope = np.clip(np.diff(route.altitude_at(fine)) / np.diff(fine), -max_grade, max_grade)
    fine_seg = np.searchsorted(node_m, 0.5 * (fine[:-1] + fine[1:]), side="right") - 1
    w = np.diff(fine)
    sw = np.bincount(fine_seg, w, len(h))
    mean = np.bincount(fine_seg, w * fine_slope, len(h)) / sw
    var = np.bincount(fine_seg, w * (fine_slope - mean[fine_seg]) ** 2, len(h)) / sw
    node_lat, node_lon = route.position_at(node_m)
    stop_nodes = tuple(int(np.argmin(np.abs(node_m - s))) for s in stops_m)
    return PlanningGrid(
        node_m=node_m,
        seg_slope=slope,
        seg_grade_std=np.sqrt(np.maximum(var, 0.0)),
        seg_heading_deg=route.heading_between(node_m[:-1], node_m[1:]),
        seg_limit_ms=lim,
        seg_mid_lat=mid_lat,
        seg_mid_lon=mid_lon,
        seg_alt_m=route.altitude_at(mid),
        node_lat=node_lat,
        node_lon=node_lon,
        stop_nodes=stop_nodes,
        stop_names=tuple(stop_names),
        stop_duration_s=tuple(float(x) for x in stop_duration_s),
        step_m=float(step_m),
    )
