"""The plan's risk: how near the SoC floor the plan runs if the sun is worse than
forecast, and the back-off of the floor that keeps it above with a chosen confidence.

The downside of the sun is its 10th percentile (P10): the forecast's own where it has
one (Solcast's ``ghi10``), else an error model whose relative error grows with the lead
time (a forecast without quantiles, clear sky included, is only a median). Each of the
plan's segments brings energy in (the array while driving, a control stop's charge, the
night's); under the P10 sun it brings ``1 - P10/P50`` of it less, which is Z10 = 1.28
sigma of a Gaussian error. Summed along the plan, less what a full pack would have
spilled anyway, with the errors of two segments correlated ``exp(-|dt| / tau)`` in wall
time (``sun_error_correlation_h``), that is the SoC error the sun can make by node k. The
wind the forecast gets wrong (``wind_error_ms``) changes the drag by ``2 F / v_air`` per
m/s: summed fully correlated (a wind the forecast lacks blows for days), and independent
of the sun's, the two give sigma_k:

- the margin: the lowest of ``soc_k - Z10 * sigma_k`` (the plan's SoC under the P10 sun)
  less the floor;
- the probability of going below the floor if the plan is followed blind: the largest,
  over the nodes, of ``Phi(-(soc_k - floor) / sigma_k)``;
- the back-off (constraint tightening, as in tube and chance-constrained MPC): the floor
  raised at node k by ``z(confidence) * sigma_k(H)``, where sigma_k(H) sums only the
  last ``risk_horizon_h`` before node k. A closed loop re-plans from the measured SoC:
  what the sun took before its last re-plan the plan has already made up, so the floor
  needs guarding only against the error since. The back-off is zero at the start, grows
  over the horizon and shrinks with it: each re-plan starts again from the measurement.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pandas as pd

from strategist.config import PlannerSettings
from strategist.model.weather import Weather

__all__ = ["PlanRisk", "sun_ratio_p10", "assess", "backoff", "held_with", "Z10", "normal_quantile"]

Z10 = 1.2815515655446004
"""The standard normal's 90th percentile: a P10 lies Z10 sigma below the median."""


def normal_quantile(p: float) -> float:
    """The standard normal's p-quantile."""
    from scipy.special import ndtri

    if not 0.0 < p < 1.0:
        raise ValueError("p must be in (0, 1)")
    return float(ndtri(p))


def _phi(x: np.ndarray) -> np.ndarray:
    """The standard normal CDF."""
    from scipy.special import ndtr

    return ndtr(x)


def sun_ratio_p10(weather: Weather, latitude, longitude, times: pd.DatetimeIndex, issued: pd.Timestamp,
                  settings: PlannerSettings, max_lead_h: float = np.inf) -> tuple[np.ndarray, str]:
    """P10 / P50 of the sun's energy at each place and time (1: no error), and where it
    came from: the forecast's own quantiles ('forecast P10') or the error model, whose
    relative 1-sigma error is ``sun_error_rel + sun_error_rel_per_day * lead_days`` (the
    lead at most ``max_lead_h``)."""
    from strategist.model.solar import sky_at

    if _has_quantiles(weather) and getattr(weather, "scenario", "p50") == "p50":
        from strategist.model.forecast import ForecastWeather

        w = weather
        low = ForecastWeather(w.data, w.fallback, blend_hours=w.blend_s / 3600.0, max_distance_km=w.max_distance_km,
                              distance_blend_km=w.distance_blend_km, scenario="p10")
        mid, p10 = sky_at(w, latitude, longitude, times).ghi, sky_at(low, latitude, longitude, times).ghi
        return np.where(mid > 1.0, np.clip(p10 / np.maximum(mid, 1.0), 0.0, 1.0), 1.0), "forecast P10"
    lead_days = np.clip((times - issued).total_seconds().to_numpy() / 86400.0, 0.0, max_lead_h / 24.0)
    sigma = np.minimum(0.5, settings.sun_error_rel + settings.sun_error_rel_per_day * lead_days)
    return np.clip(1.0 - Z10 * sigma, 0.0, 1.0), "error model"


def _has_quantiles(weather: Weather) -> bool:
    data = getattr(weather, "data", None)
    sites = getattr(data, "sites", None)
    return bool(sites) and all(getattr(s, "ghi10", None) is not None for s in sites)


@dataclass
class PlanRisk:
    """How near the floor a plan runs if the sun is worse than forecast."""

    method: str
    """Where the P10 sun came from: 'forecast P10' or 'error model'."""
    p10_min_soc: float
    """The lowest SoC of the plan under the P10 sun."""
    p10_margin_soc: float
    """... less the SoC floor (negative: below it)."""
    p10_margin_km: float
    """Where that lowest SoC is."""
    probability_below_floor: float
    """Of going below the floor somewhere, the tightest node's (see the module)."""
    sigma_soc: np.ndarray
    """Per node of the plan: the 1-sigma SoC error the sun and wind can make by then."""
    node0: int = 0
    """The grid node the arrays start at (the plan's start)."""
    clock_s: np.ndarray | None = None
    """Race clock at each node of the plan, s."""
    recent_sun_cov: np.ndarray | None = None
    """The sun's SoC error covariance summed over the plan's first i and j segments
    (shape (M+1, M+1)), with the error of a forecast at most ``risk_horizon_h`` old."""
    recent_wind_soc: np.ndarray | None = None
    """The wind's 1-sigma SoC error summed from the start (fully correlated). With the
    sun's, what the back-offs are cut from."""


def assess(problem, rollout, initial, issued: pd.Timestamp) -> PlanRisk:
    """The risk of a solution's plan (a :class:`strategist.nlp.ocp.Rollout` from
    ``initial``), its sun's P10 taken at ``issued`` (the plan's time)."""
    g, cal, bat, s = problem.grid, problem.calendar, problem.vehicle.battery, problem.settings
    r, k0 = rollout, initial.node
    seg = np.arange(k0, g.n_segments)
    # Energy in per segment: the array while driving, the night's ramp, a stop's charge at its start node.
    vbar = 0.5 * (r.speed_ms[:-1] + r.speed_ms[1:])
    e_in = r.solar_power_w * np.diff(g.node_m) / np.maximum(vbar, 1e-9) + r.night_energy_j
    for j, node in enumerate(g.stop_nodes):
        if node < g.n_segments:
            e_in[node] += r.stop_energy_j[j]
    mid_clock = 0.5 * (r.clock_s[:-1] + r.clock_s[1:])
    times = pd.DatetimeIndex(cal.wall_time(mid_clock[seg]))
    lat, lon = g.seg_mid_lat[seg], g.seg_mid_lon[seg]

    # The drag's 1-sigma error per segment from the wind's (dF/dw = 2 F / v_air), SoC.
    wind_sigma = s.wind_error_forecast_ms if getattr(problem.weather, "has_wind", False) else s.wind_error_ms
    v_air = np.maximum(vbar - r.wind_along_ms, 1.0)
    drag = 2.0 * np.maximum(r.drag_n, 0.0) / v_air * wind_sigma * np.diff(g.node_m) / problem.vehicle.motor.efficiency
    drag = np.concatenate([[0.0], np.cumsum(drag[seg] / bat.energy_j)])

    # The sun's errors of hours apart partly cancel: correlation exp(-|dt| / tau) in wall time.
    wall_s = (times - times[0]).total_seconds().to_numpy() if len(times) else np.zeros(0)
    tau = s.sun_error_correlation_h * 3600.0

    def sun_cov(ratio):
        """The sun's SoC error covariance summed over the first i and j segments (a full
        pack spills the shortfall first), shape (M+1, M+1)."""
        x = np.maximum((1.0 - ratio) * np.maximum(e_in[seg], 0.0) / bat.energy_j / Z10 - r.spill[seg] / Z10, 0.0)
        c = np.outer(x, x) * np.exp(-np.abs(wall_s[:, None] - wall_s[None, :]) / tau)
        out = np.zeros((len(x) + 1, len(x) + 1))
        out[1:, 1:] = c.cumsum(axis=0).cumsum(axis=1)
        return out

    ratio, method = sun_ratio_p10(problem.weather, lat, lon, times, issued, s)
    cov = sun_cov(ratio)
    cum = np.hypot(np.sqrt(np.maximum(np.diag(cov), 0.0)), drag)  # per node k0 .. N; the two independent
    soc = np.asarray(r.soc[k0:], dtype=float)
    low = soc - Z10 * cum
    i = int(np.argmin(low))
    with np.errstate(divide="ignore", invalid="ignore"):
        z = np.where(cum > 1e-12, (soc - bat.soc_min) / cum, np.where(soc >= bat.soc_min - 1e-9, np.inf, -np.inf))
    # The error of a forecast at most risk_horizon_h old: the one the re-plan then will
    # have (the forecast's own quantiles are what they are).
    if method == "error model":
        cov = sun_cov(sun_ratio_p10(problem.weather, lat, lon, times, issued, s, max_lead_h=s.risk_horizon_h)[0])
    return PlanRisk(method=method, p10_min_soc=float(low[i]), p10_margin_soc=float(low[i] - bat.soc_min),
                    p10_margin_km=float(g.node_m[k0 + i] / 1000.0), probability_below_floor=float(np.max(_phi(-z))),
                    sigma_soc=cum, node0=k0, clock_s=np.asarray(r.clock_s[k0:], dtype=float), recent_sun_cov=cov,
                    recent_wind_soc=drag)


def held_with(scale: float, confidence: float) -> float:
    """The confidence a back-off of ``scale`` times the one for ``confidence`` holds with."""
    return float(_phi(scale * normal_quantile(confidence)))


def backoff(risk: PlanRisk, n_nodes: int, settings: PlannerSettings, start_node: int | None = None) -> np.ndarray:
    """The floor's back-off per grid node (SoC, shape (n_nodes,)) that holds it with
    ``settings.risk_confidence`` under the error of the last ``risk_horizon_h`` before
    each node, counted from ``start_node`` (default: the risk's plan's start; a later
    node: a re-plan from there, cut from the same plan's errors): ``z * sigma_k(H)``, at
    most ``risk_max_backoff_soc``; zero behind the start and at it (it is measured)."""
    k0 = risk.node0 if start_node is None else start_node
    i0 = k0 - risk.node0
    if i0 < 0 or i0 >= len(risk.clock_s):
        raise ValueError(f"node {k0} is not on the plan the risk was found for (from node {risk.node0})")
    clock = risk.clock_s[i0:]
    first = i0 + np.searchsorted(clock, clock - settings.risk_horizon_h * 3600.0, side="left")
    cov, wind = risk.recent_sun_cov, risk.recent_wind_soc
    k = np.arange(i0, len(clock) + i0)
    sun_var = cov[k, k] - cov[first, k] - cov[k, first] + cov[first, first]
    sigma = np.hypot(np.sqrt(np.maximum(sun_var, 0.0)), wind[i0:] - wind[first])
    out = np.zeros(n_nodes)
    out[k0:k0 + len(sigma)] = np.minimum(normal_quantile(settings.risk_confidence) * sigma, settings.risk_max_backoff_soc)
    return out
