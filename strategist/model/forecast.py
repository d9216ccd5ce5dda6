"""Forecasts as weather: Solcast and Open-Meteo files made into a :class:`~strategist.model.weather.Weather`.

Every reader (:mod:`strategist.iotools.solcast`, :mod:`strategist.iotools.openmeteo`)
turns its format into one neutral representation, :class:`ForecastData`: sites with a
latitude and longitude, each with a time series of *period means* (irradiance over
``[period_start, period_end]``, W/m2) and of wind and air temperature at given instants
(``met_time``). :class:`ForecastWeather` evaluates that pointwise, as the planner asks:

- **Time.** Both Solcast and Open-Meteo report irradiance as means over the period that
  *ends* at the timestamp: a 30-min record ending 10:30 describes 10:00-10:30. Each
  period's mean is turned into a clear-sky index ``K = GHI / GHI_clear`` (and a beam
  index ``K_b = DNI / DNI_clear``, both against the fallback's clear sky averaged over the
  same period at the site), placed at the period's midpoint (pvlib's convention) and
  interpolated linearly between midpoints. The irradiance at an instant is the index
  times the clear sky *there and then*, so the sun's daily shape comes from the clear-sky
  model, not from straight lines between half-hourly means, and a day's energy is kept
  (the linear interpolant through the midpoints has the same integral as the step
  function of the means).
- **Space.** Between sites the indices (and the wind's east/north components, and the
  temperature) are mixed with modified-Shepard (Franke-Nielson) inverse-distance weights
  over the two nearest sites, which go continuously to zero as a site stops being one of
  the two nearest: no jumps along the route. Farther than ``max_distance_km`` from every site the forecast
  fades out to the fallback over ``distance_blend_km``.
- **Edges.** Beyond the forecast's horizon and in gaps between records the indices relax
  to 1 (the fallback's clear sky) over ``blend_hours`` with a smooth step; the wind
  relaxes to the fallback's (calm for clear sky), the temperature to the site's mean
  daily cycle in the forecast (or the fallback's, if it has one).
- **Consistency.** ``GHI = K GHI_clear``, ``DNI = K_b DNI_clear`` (capped so the beam
  never exceeds the global) and ``DHI = GHI - DNI cos(z)``: with ``K = K_b = 1`` this is
  exactly the clear sky.
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from typing import Any

import numpy as np
import pandas as pd

from strategist.errors import InputError
from strategist.iotools.forecast_data import ForecastData, ForecastSite, _epoch_s, _fmt_time
from strategist.iotools.forecast_files import detect_format, forecast_body, load_forecast_data
from strategist.model.decomposition import MODELS as DECOMPOSITIONS
from strategist.model.decomposition import split_dni
from strategist.model.geodesy import geodesic_distance_nearest_m
from strategist.model.memo import PointMemo, points_key
from strategist.model.solarposition import spa_position
from strategist.model.weather import ClearSkyWeather, Weather, wind_components, wind_from_components

__all__ = ["ForecastSite", "ForecastData", "ForecastWeather", "read_forecast", "load_forecast_data", "forecast_body",
           "detect_format"]

CLEAR_MIN_W_M2 = 25.0
"""Periods whose clear-sky mean GHI is below this carry no clear-sky index (night, the
sun at the horizon): the index there is interpolated from the neighbouring periods."""
INDEX_MAX = 1.6
"""Cap on the clear-sky and beam indices (cloud enhancement over a period stays well below)."""
NIGHT_ENERGY_MAX_FRACTION = 0.1
"""A forecast putting more than this fraction of its energy where the sun is down has its
times wrong (local time labelled UTC, period start taken for period end...)."""
SUBSTEP_S = 300.0


# ----------------------------------------------------------------------------- geometry
def _smoothstep(x):
    x = np.clip(x, 0.0, 1.0)
    return x * x * (3.0 - 2.0 * x)


def _site_weights(d_km: np.ndarray) -> np.ndarray:
    """Spatial weights (n_points, n_sites), rows summing to 1: modified Shepard (Franke &
    Nielson) inverse distance over the two nearest sites, ``((R - d) / (R d))**2`` with
    ``R`` the distance to the third nearest, so a site's weight reaches zero continuously
    as it drops out of the two nearest (plain ``1/d**2`` with only two sites)."""
    n_pts, n_sites = d_km.shape
    if n_sites == 1:
        return np.ones((n_pts, 1))
    d = np.maximum(d_km, 1e-6)
    if n_sites == 2:
        w = 1.0 / d**2
    else:
        R = np.partition(d, 2, axis=1)[:, 2:3]
        w = (np.clip(R - d, 0.0, None) / (R * d)) ** 2
    exact = d_km <= 1e-6
    if exact.any():
        rows = exact.any(axis=1)
        w[rows] = exact[rows].astype(float)
    s = w.sum(axis=1, keepdims=True)
    # Equidistant second and third sites and nothing else (w = 0 everywhere) cannot
    # happen for the nearest site (R > d_nearest unless all three tie): fall back to plain IDW.
    tie = s[:, 0] <= 0
    if tie.any():
        w[tie] = 1.0 / d[tie] ** 2
        s = w.sum(axis=1, keepdims=True)
    return w / s


def _merge_intervals(lo: np.ndarray, hi: np.ndarray, tol: float = 1.0) -> tuple[np.ndarray, np.ndarray]:
    out_lo, out_hi = [lo[0]], [hi[0]]
    for a, b in zip(lo[1:], hi[1:]):
        if a <= out_hi[-1] + tol:
            out_hi[-1] = max(out_hi[-1], b)
        else:
            out_lo.append(a)
            out_hi.append(b)
    return np.array(out_lo), np.array(out_hi)


def _distance_to_intervals(t: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    """Seconds from each t to the nearest covered interval (0 inside one)."""
    i = np.searchsorted(lo, t, side="right") - 1
    ic = np.clip(i, 0, len(lo) - 1)
    after_prev = np.where(i >= 0, t - hi[ic], np.inf)
    inn = np.clip(i + 1, 0, len(lo) - 1)
    before_next = np.where(i + 1 < len(lo), lo[inn] - t, np.inf)
    return np.clip(np.minimum(after_prev, before_next), 0.0, None)


def _sky_of(k, kb, clear: dict, solar_position: pd.DataFrame) -> dict[str, np.ndarray]:
    """GHI, DNI, DHI (W/m2) of the clear-sky and beam indices ``k``, ``kb`` (shape (n,)
    or (members, n)) against the clear sky ``clear`` there: ``GHI = K GHI_clear``,
    ``DNI = K_b DNI_clear`` capped so the beam never exceeds the global,
    ``DHI = GHI - DNI cos(z)``."""
    ghi_c = np.nan_to_num(np.asarray(clear["ghi"], dtype=float))
    dni_c = np.nan_to_num(np.asarray(clear["dni"], dtype=float))
    cosz = np.clip(np.cos(np.radians(solar_position["apparent_zenith"].to_numpy())), 0.0, None)
    ghi = k * ghi_c
    dni = kb * dni_c
    over = dni * cosz > ghi
    dni = np.where(over, np.where(cosz > 0, ghi / np.where(cosz > 0, cosz, 1.0), 0.0), dni)
    dhi = np.clip(ghi - dni * cosz, 0.0, None)
    return {"ghi": ghi, "dni": dni, "dhi": dhi}


def _interp_rows(x: np.ndarray, xp: np.ndarray, fp: np.ndarray) -> np.ndarray:
    """:func:`numpy.interp` of ``x`` in each row of ``fp`` (shape (members, len(xp))) at once."""
    if len(xp) == 1:
        return np.repeat(fp[:, :1], len(x), axis=1)
    j = np.clip(np.searchsorted(xp, x, side="right") - 1, 0, len(xp) - 2)
    f = np.clip((x - xp[j]) / (xp[j + 1] - xp[j]), 0.0, 1.0)
    return fp[:, j] * (1.0 - f) + fp[:, j + 1] * f


@dataclass(frozen=True)
class _MemberSeries:
    """An ensemble's indices at one site, a row per member."""

    k_t: np.ndarray
    k: np.ndarray
    kb_t: np.ndarray
    kb: np.ndarray


# ----------------------------------------------------------------------------- weather
_SITE_WEIGHTS = PointMemo()
"""Each forecast's site weights by the places asked for (see ``ForecastWeather._space``)."""


@dataclass(frozen=True)
class _SiteSeries:
    lat: float
    lon: float
    k_t: np.ndarray
    k: np.ndarray
    kb_t: np.ndarray
    kb: np.ndarray
    cov_lo: np.ndarray
    cov_hi: np.ndarray
    met_t: np.ndarray
    u: np.ndarray | None
    v: np.ndarray | None
    temp: np.ndarray | None
    temp_profile: np.ndarray | None
    """Mean air temperature by UTC hour of day (24 values), for beyond the horizon."""


def _index_series(mid, value, clear, ok):
    """Index ``value / clear`` at the period midpoints where ``ok`` (night: none);
    ``value`` of shape (n,) or (members, n)."""
    ok = ok & (clear > 1e-6)
    value = np.asarray(value, dtype=float)
    if not ok.any():
        return np.array([mid[0]]), np.ones(value.shape[:-1] + (1,))
    return mid[ok], np.clip(value[..., ok] / clear[ok], 0.0, INDEX_MAX)


@dataclass(frozen=True)
class PeriodSky:
    """A site's forecast periods against the clear sky: each period cut into substeps (at
    least 6, at most ``SUBSTEP_S`` apart), the sun and the clear sky at each substep, and
    the clear sky's means over each period (W/m2)."""

    t0: np.ndarray
    """Period starts, Unix s."""
    t1: np.ndarray
    """Period ends, Unix s."""
    first: np.ndarray
    """The index of each period's first substep."""
    n_sub: np.ndarray
    times: pd.DatetimeIndex
    """The substeps' instants."""
    zenith_deg: np.ndarray
    """True solar zenith at each substep."""
    ghi_clear: np.ndarray
    dni_clear: np.ndarray
    c_ghi: np.ndarray
    c_dni: np.ndarray
    c_beam: np.ndarray
    """The period means of clear-sky GHI, DNI and DNI cos(z) (the beam on the horizontal)."""

    @property
    def mid(self) -> np.ndarray:
        return 0.5 * (self.t0 + self.t1)

    def mean(self, x) -> np.ndarray:
        """Period means of substep values (the last axis)."""
        x = np.nan_to_num(np.asarray(x, dtype=float))
        return np.add.reduceat(x, self.first, axis=-1) / self.n_sub

    def substeps(self, x) -> np.ndarray:
        """Period values (the last axis) repeated at each of the period's substeps."""
        return np.repeat(np.asarray(x, dtype=float), self.n_sub, axis=-1)


def site_indices(sky: PeriodSky, ghi, dni, dhi, decomposition: str = "erbs"):
    """The clear-sky and beam indices of one site's period means, at the period midpoints
    where the sun is up: ``(k_t, k, kb_t, kb)``; ``ghi``, ``dni``, ``dhi`` (W/m2, None:
    not given) of shape (n,) or (members, n). With neither DNI nor DHI the DNI is split
    from the GHI by ``decomposition`` (:mod:`strategist.model.decomposition`), each
    period's GHI spread over its substeps as the clear sky goes."""
    day = sky.c_ghi >= CLEAR_MIN_W_M2
    mid = sky.mid
    k_t, k = _index_series(mid, ghi, sky.c_ghi, day)
    if dni is None and dhi is None:
        k_period = np.clip(np.where(sky.c_ghi > 1e-6, ghi / np.where(sky.c_ghi > 1e-6, sky.c_ghi, 1.0), 0.0), 0.0,
                           INDEX_MAX)
        ghi_sub = sky.substeps(k_period) * sky.ghi_clear
        dni = sky.mean(split_dni(ghi_sub, sky.zenith_deg, sky.times, decomposition, ghi_clear_w_m2=sky.ghi_clear,
                                 dni_clear_w_m2=sky.dni_clear))
    if dni is not None:
        kb_t, kb = _index_series(mid, dni, sky.c_dni, day)
    else:  # the beam on the horizontal, against the clear sky's
        kb_t, kb = _index_series(mid, np.clip(ghi - dhi, 0.0, None), sky.c_beam, day)
    return k_t, k, kb_t, kb


def _diurnal_profile(t_s: np.ndarray, temp: np.ndarray) -> np.ndarray:
    hour = (t_s % 86400.0) / 3600.0
    bins = np.floor(hour).astype(int) % 24
    prof = np.full(24, np.nan)
    for h in range(24):
        sel = bins == h
        if sel.any():
            prof[h] = float(np.mean(temp[sel]))
    have = np.nonzero(np.isfinite(prof))[0]
    if have.size == 0:
        return np.full(24, float(np.mean(temp)))
    x = np.concatenate([have - 24, have, have + 24]).astype(float)
    y = np.tile(prof[have], 3)
    return np.interp(np.arange(24, dtype=float), x, y)


def _profile_at(profile: np.ndarray, t_s: np.ndarray) -> np.ndarray:
    hour = (t_s % 86400.0) / 3600.0 - 0.5  # bin h is the mean over [h, h+1): centred at h + 0.5
    x = np.arange(-1, 26, dtype=float)
    return np.interp(hour, x, profile[np.arange(-1, 26) % 24])


class ForecastWeather:
    """A :class:`~strategist.model.weather.Weather` from a forecast (see the module docstring).

    Parameters
    ----------
    data : ForecastData
    fallback : Weather, optional
        The clear-sky reference for the indices and the weather beyond the forecast;
        default :class:`~strategist.model.weather.ClearSkyWeather`.
    blend_hours : float
        Width of the smooth relaxation to the fallback beyond the horizon and in gaps.
    max_distance_km, distance_blend_km : float
        The forecast holds fully within ``max_distance_km`` of its nearest site and fades
        to the fallback over the next ``distance_blend_km``; None: everywhere.
    scenario : {'p50', 'p10', 'p90'}
        Which GHI to plan on: the median or Solcast's 10th/90th percentile (``ghi10``/
        ``ghi90``; ``dni10``/``dni90`` if given, else DNI scaled like GHI).
    decomposition : {'erbs', 'dirint', 'dirindex'}
        How a site with GHI alone (no DNI, no DHI) is split into direct and diffuse
        (:func:`site_indices`).
    name : str, optional
    """

    def __init__(self, data: ForecastData, fallback: Weather | None = None, *, blend_hours: float = 2.0,
                 max_distance_km: float | None = 250.0, distance_blend_km: float = 100.0, scenario: str = "p50",
                 decomposition: str = "erbs", name: str | None = None):
        if not isinstance(data, ForecastData):
            raise TypeError("ForecastWeather needs ForecastData (use read_forecast for files and JSON objects)")
        if scenario not in ("p50", "p10", "p90"):
            raise InputError(f"unknown scenario {scenario!r}; expected 'p50', 'p10' or 'p90'", field="scenario")
        if blend_hours <= 0:
            raise InputError("blend_hours must be positive", field="blend_hours")
        if decomposition not in DECOMPOSITIONS:
            raise InputError(f"unknown decomposition {decomposition!r}; expected one of {', '.join(DECOMPOSITIONS)}",
                             field="decomposition")
        self.data = data
        self.fallback = fallback if fallback is not None else ClearSkyWeather()
        self.blend_s = float(blend_hours) * 3600.0
        self.max_distance_km = None if max_distance_km is None else float(max_distance_km)
        self.distance_blend_km = max(float(distance_blend_km), 1e-3)
        self.scenario = scenario
        self.decomposition = decomposition
        self._twins: dict[str, ForecastWeather] = {}  # with_scenario's, made on demand
        skies = [self._period_sky(s) for s in data.sites]
        self._sites = [self._prepare(s, sky) for s, sky in zip(data.sites, skies)]
        self._members = [self._member_series(i, sky) for i, sky in enumerate(skies)] if data.members else []
        self._member_weathers: dict[int, ForecastWeather] = {}
        self._lat = np.array([s.lat for s in self._sites])
        self._lon = np.array([s.lon for s in self._sites])
        self.has_wind = data.has_wind
        self.has_temperature = data.has_temperature
        fb = getattr(self.fallback, "name", type(self.fallback).__name__)
        what = f"the mean of {self.n_members} members, " if self.n_members else ""
        sites = f"{len(data.sites)} site{'s' if len(data.sites) > 1 else ''}"
        self.name = name or (f"{data.provider} forecast ({what}{sites}, "
                             f"{_fmt_time(data.start)} to {_fmt_time(data.end)}; {fb} beyond)")

    def with_scenario(self, scenario: str) -> "ForecastWeather":
        """The same forecast planned on another scenario ('p50', 'p10', 'p90'), made once
        and kept (each re-plan's risk reads the P10 twin of its forecast)."""
        if scenario == self.scenario:
            return self
        twins = self._twins
        if scenario not in twins:
            twins[scenario] = ForecastWeather(self.data, self.fallback, blend_hours=self.blend_s / 3600.0,
                                              max_distance_km=self.max_distance_km,
                                              distance_blend_km=self.distance_blend_km, scenario=scenario,
                                              decomposition=self.decomposition)
        return twins[scenario]

    @property
    def start(self) -> pd.Timestamp:
        return self.data.start

    @property
    def end(self) -> pd.Timestamp:
        return self.data.end

    # ------------------------------------------------------------ preparation
    def _scenario_series(self, s: ForecastSite):
        ghi, dni, dhi = s.ghi, s.dni, s.dhi
        if self.scenario == "p50":
            return ghi, dni, dhi
        alt = s.ghi10 if self.scenario == "p10" else s.ghi90
        if alt is None:
            raise InputError(f"{s.label}: scenario {self.scenario} needs "
                             f"{'ghi10' if self.scenario == 'p10' else 'ghi90'}",
                             source=self.data.source, field="ghi10" if self.scenario == "p10" else "ghi90")
        ratio = np.where(ghi > 0, alt / np.where(ghi > 0, ghi, 1.0), 1.0)
        alt_dni = s.dni10 if self.scenario == "p10" else s.dni90
        if dni is not None:
            dni = alt_dni if alt_dni is not None else dni * ratio
        if dhi is not None:
            dhi = dhi * ratio
        return alt, dni, dhi

    def _period_sky(self, s: ForecastSite) -> PeriodSky:
        """The site's periods against the fallback's clear sky (see :class:`PeriodSky`)."""
        t0, t1 = _epoch_s(s.period_start), _epoch_s(s.period_end)
        length = t1 - t0
        n_sub = np.maximum(6, np.ceil(length / SUBSTEP_S)).astype(int)
        rep = np.repeat(np.arange(len(t0)), n_sub)
        first = np.concatenate([[0], np.cumsum(n_sub)[:-1]])
        j = np.arange(rep.size) - first[rep]
        ts = t0[rep] + (j + 0.5) / n_sub[rep] * length[rep]
        times = pd.to_datetime(ts, unit="s", utc=True)
        lat = np.full(ts.size, s.latitude)
        lon = np.full(ts.size, s.longitude)
        pos = spa_position(lat, lon, times)
        cs = self.fallback.irradiance(lat, lon, times, pos)
        cosz = np.clip(np.cos(np.radians(pos["apparent_zenith"].to_numpy())), 0.0, None)
        ghi_c = np.nan_to_num(np.asarray(cs["ghi"], dtype=float))
        dni_c = np.nan_to_num(np.asarray(cs["dni"], dtype=float))
        sky = PeriodSky(t0, t1, first, n_sub, times, pos["zenith"].to_numpy(), ghi_c, dni_c, *([np.zeros(0)] * 3))
        return replace(sky, c_ghi=sky.mean(ghi_c), c_dni=sky.mean(dni_c), c_beam=sky.mean(dni_c * cosz))

    def _prepare(self, s: ForecastSite, sky: PeriodSky) -> _SiteSeries:
        t0, t1 = sky.t0, sky.t1
        ghi, dni, dhi = self._scenario_series(s)
        total = float(np.sum(ghi * (t1 - t0)))
        night = float(np.sum((ghi * (t1 - t0))[sky.c_ghi < 1.0]))
        if total > 0 and night > NIGHT_ENERGY_MAX_FRACTION * total:
            raise InputError(f"{s.label}: {100 * night / total:.0f} % of the forecast's irradiance falls while the sun "
                             "is down; the times are probably not what they claim (local time marked as UTC, or "
                             "period start taken for period end)", source=self.data.source, field="period_end")
        k_t, k, kb_t, kb = site_indices(sky, ghi, dni, dhi, self.decomposition)
        lo, hi = _merge_intervals(t0, t1)
        met_t = _epoch_s(s.met_time)
        u = v = temp = prof = None
        if s.has_wind:
            u, v = wind_components(s.wind_speed, s.wind_direction)
        if s.temp_air is not None:  # (has_temperature)
            temp = s.temp_air
            prof = _diurnal_profile(met_t, temp)
        return _SiteSeries(s.latitude, s.longitude, k_t, k, kb_t, kb, lo, hi, met_t, u, v, temp, prof)

    # ------------------------------------------------------------ evaluation helpers
    def _space(self, lat, lon):
        """Unique places, the inverse map, site weights and the forecast's spatial weight.

        Memoised on the places asked for: the planner asks for the same route points
        again and again (every table row, every forward simulation of a speed search),
        and their geodesics to every site were most of a plan's weather time."""
        key = points_key(np.asarray(lat, dtype=float), np.asarray(lon, dtype=float))
        return _SITE_WEIGHTS.get(key, len(lat), lambda: self._space_of(lat, lon), owner=self)

    def _space_of(self, lat, lon):
        pts = np.stack([lat, lon], axis=1)
        uniq, inv = np.unique(pts, axis=0, return_inverse=True)
        inv = inv.ravel()
        # Only the three nearest sites weigh (_site_weights): geodesics to those only (the
        # others infinitely far), which also leaves the nearest for the distance blend.
        d = geodesic_distance_nearest_m(uniq[:, 0], uniq[:, 1], self._lat, self._lon, 3) / 1000.0
        lam = _site_weights(d)
        if self.max_distance_km is None:
            ws = np.ones(len(uniq))
        else:
            ws = _smoothstep(1.0 - (d.min(axis=1) - self.max_distance_km) / self.distance_blend_km)
        return inv, lam, ws

    def _time_weight(self, site: _SiteSeries, t: np.ndarray) -> np.ndarray:
        return _smoothstep(1.0 - _distance_to_intervals(t, site.cov_lo, site.cov_hi) / self.blend_s)

    def _mix(self, lat, lon, times, per_site, outside):
        """``ws * sum_i lam_i (w_i f_i + (1 - w_i) outside_i) + (1 - ws) outside`` pointwise,
        with ``per_site(site, t) -> f`` and ``outside`` an array or ``outside(i, t) -> array``."""
        lat = np.broadcast_to(np.asarray(lat, dtype=float), (len(times),))
        lon = np.broadcast_to(np.asarray(lon, dtype=float), (len(times),))
        t = _epoch_s(times)
        inv, lam_u, ws_u = self._space(lat, lon)
        lam, ws = lam_u[inv], ws_u[inv]
        base = outside if not callable(outside) else None
        acc = np.zeros(len(t))
        far = np.zeros(len(t)) if base is None else None
        for i, site in enumerate(self._sites):
            sel = np.nonzero(lam[:, i] > 0)[0]
            if sel.size == 0:
                continue
            tt = t[sel]
            w = self._time_weight(site, tt)
            o = base[sel] if base is not None else outside(i, tt)
            acc[sel] += lam[sel, i] * (w * per_site(site, tt) + (1.0 - w) * o)
            if far is not None:
                far[sel] += lam[sel, i] * o
        fb = base if base is not None else far
        return ws * acc + (1.0 - ws) * fb

    # ------------------------------------------------------------ the Weather protocol
    def breakpoints(self) -> pd.DatetimeIndex:
        """The instants where the forecast's values change slope: the indices' period
        midpoints and the wind and temperature instants, all sites (the tables sample
        the weather there too, so their integrals of power do not cut these corners)."""
        t = np.unique(np.concatenate([np.concatenate([s.k_t, s.kb_t, s.met_t]) for s in self._sites]))
        return pd.to_datetime(t, unit="s", utc=True)

    def clear_sky_index(self, latitude, longitude, times) -> tuple[np.ndarray, np.ndarray]:
        """The global and beam clear-sky indices (K, K_b) the forecast gives, pointwise."""
        n = len(times)
        one = np.ones(n)
        k = self._mix(latitude, longitude, times, lambda s, t: np.interp(t, s.k_t, s.k), one)
        kb = self._mix(latitude, longitude, times, lambda s, t: np.interp(t, s.kb_t, s.kb), one)
        return k, kb

    # ------------------------------------------------------------ an ensemble's members
    @property
    def n_members(self) -> int:
        """The ensemble's members (0: a single forecast)."""
        return len(self.data.members)

    @property
    def member_names(self) -> tuple[str, ...]:
        return self.data.member_names

    def _member_series(self, i: int, sky: PeriodSky) -> _MemberSeries:
        sites = [m.sites[i] for m in self.data.members]

        def stack(attr):
            vals = [getattr(s, attr) for s in sites]
            return None if any(v is None for v in vals) else np.stack(vals)

        return _MemberSeries(*site_indices(sky, stack("ghi"), stack("dni"), stack("dhi"), self.decomposition))

    def member_irradiance(self, latitude, longitude, times, solar_position, rows=None) -> dict[str, np.ndarray]:
        """Each member's GHI, DNI, DHI (W/m2, shape (members, n)) at the places and times,
        as each member's own weather (:meth:`member`) gives them, all at once: the members
        share the sites' weights and the clear sky, only their indices differ. ``rows``:
        those members only (default all)."""
        if not self.n_members:
            raise ValueError("not an ensemble: the forecast has no members")
        n = len(times)
        lat = np.broadcast_to(np.asarray(latitude, dtype=float), (n,))
        lon = np.broadcast_to(np.asarray(longitude, dtype=float), (n,))
        pick = np.arange(self.n_members) if rows is None else np.asarray(rows, dtype=int)
        t = _epoch_s(times)
        inv, lam_u, ws_u = self._space(lat, lon)
        lam, ws = lam_u[inv], ws_u[inv]
        k = np.zeros((len(pick), n))
        kb = np.zeros((len(pick), n))
        for i, (site, ms) in enumerate(zip(self._sites, self._members)):
            sel = np.nonzero(lam[:, i] > 0)[0]
            if sel.size == 0:
                continue
            tt = t[sel]
            w = self._time_weight(site, tt)
            inside, outside = lam[sel, i] * w, lam[sel, i] * (1.0 - w)  # the relaxation to the clear sky (K = 1)
            k[:, sel] += inside * _interp_rows(tt, ms.k_t, ms.k[pick]) + outside
            kb[:, sel] += inside * _interp_rows(tt, ms.kb_t, ms.kb[pick]) + outside
        k, kb = ws * k + (1.0 - ws), ws * kb + (1.0 - ws)
        return _sky_of(k, kb, self.fallback.irradiance(lat, lon, times, solar_position), solar_position)

    def member(self, i: int) -> "ForecastWeather":
        """Member ``i`` as a weather of its own (made once and kept)."""
        if i not in self._member_weathers:
            self._member_weathers[i] = ForecastWeather(
                self.data.members[i], self.fallback, blend_hours=self.blend_s / 3600.0,
                max_distance_km=self.max_distance_km, distance_blend_km=self.distance_blend_km,
                decomposition=self.decomposition, name=f"{self.member_names[i]} of {self.data.provider}")
        return self._member_weathers[i]

    def irradiance(self, latitude, longitude, times, solar_position):
        n = len(times)
        lat = np.broadcast_to(np.asarray(latitude, dtype=float), (n,))
        lon = np.broadcast_to(np.asarray(longitude, dtype=float), (n,))
        clear = self.fallback.irradiance(lat, lon, times, solar_position)
        return _sky_of(*self.clear_sky_index(lat, lon, times), clear, solar_position)

    def wind(self, latitude, longitude, times):
        if not self.has_wind:
            return self.fallback.wind(latitude, longitude, times)
        n = len(times)
        fw = self.fallback.wind(latitude, longitude, times)
        if fw is None:
            fu = fv = np.zeros(n)
        else:
            fu, fv = wind_components(*fw)
        u = self._mix(latitude, longitude, times, lambda s, t: np.interp(t, s.met_t, s.u), fu)
        v = self._mix(latitude, longitude, times, lambda s, t: np.interp(t, s.met_t, s.v), fv)
        return wind_from_components(u, v)

    def air_temperature(self, latitude, longitude, times):
        if not self.has_temperature:
            return self.fallback.air_temperature(latitude, longitude, times)
        ft = self.fallback.air_temperature(latitude, longitude, times)
        if ft is not None:
            outside: Any = np.asarray(ft, dtype=float)
        else:
            def profile(i, t):
                return _profile_at(self._sites[i].temp_profile, t)
            outside = profile
        return self._mix(latitude, longitude, times, lambda s, t: np.interp(t, s.met_t, s.temp), outside)

    def __repr__(self) -> str:
        return f"ForecastWeather({self.name!r})"


def read_forecast(source, *, latitude: float | None = None, longitude: float | None = None,
                  fallback: Weather | None = None, source_name: str | None = None, **options) -> ForecastWeather:
    """A forecast file or object as weather: :func:`load_forecast_data` then
    :class:`ForecastWeather` (``options``: its keyword arguments)."""
    if isinstance(source, ForecastWeather):
        return source
    data = load_forecast_data(source, latitude=latitude, longitude=longitude, source_name=source_name)
    return ForecastWeather(data, fallback=fallback, **options)
