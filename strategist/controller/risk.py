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

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np
import pandas as pd

from strategist.config import PlannerSettings
from strategist.model.vehicle import usable_energy_j
from strategist.model.weather import Weather
from strategist.plan import RiskHeadline

__all__ = ["PlanRisk", "Feedback", "ErrorCalibration", "sun_ratio_p10", "assess", "backoff", "held_with", "Z10",
           "normal_quantile"]

Z10 = 1.2815515655446004
"""The standard normal's 90th percentile: a P10 lies Z10 sigma below the median."""


def normal_quantile(p: float) -> float:
    """The standard normal's p-quantile."""
    from scipy.special import ndtri

    if not 0.0 < p < 1.0:
        raise ValueError("p must be in (0, 1)")
    return float(ndtri(p))


def _phi(x: np.ndarray | float) -> np.ndarray:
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
        w: Any = weather  # a forecast with quantiles (ForecastWeather)
        low = w.with_scenario("p10")
        mid, p10 = sky_at(w, latitude, longitude, times).ghi, sky_at(low, latitude, longitude, times).ghi
        return np.where(mid > 1.0, np.clip(p10 / np.maximum(mid, 1.0), 0.0, 1.0), 1.0), "forecast P10"
    lead_days = np.clip((times - issued).total_seconds().to_numpy() / 86400.0, 0.0, max_lead_h / 24.0)
    sigma = np.minimum(0.5, settings.sun_error_rel + settings.sun_error_rel_per_day * lead_days)
    return np.clip(1.0 - Z10 * sigma, 0.0, 1.0), "error model"


def _has_quantiles(weather: Weather) -> bool:
    data = getattr(weather, "data", None)
    sites: Any = getattr(data, "sites", None)
    return bool(sites) and all(getattr(s, "ghi10", None) is not None for s in sites)


@dataclass
class PlanRisk(RiskHeadline):
    """How near the floor a plan runs if the sun is worse than forecast (its headline, the
    model's P10 SoC unclipped), and the errors its back-offs are cut from."""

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
    recent_car_soc: np.ndarray | None = None
    """The learned car's consumption error summed from the start, (M+1, 4): a column per
    principal direction of its posterior (fully correlated along the plan; zeros without
    a learned model)."""


def assess(problem, rollout, initial, issued: pd.Timestamp, learned=None) -> PlanRisk:
    """The risk of a solution's plan (a :class:`strategist.nlp.ocp.Rollout` from
    ``initial``), its sun's P10 taken at ``issued`` (the plan's time).

    With a ``learned`` model (:class:`strategist.estimator.learning.LearnedModel`) that has
    measured the sun, the sun's error is the learned one: the clouds' spread about the
    biased forecast (correlated ``sun_error_correlation_h``, growing with the lead as the
    error model's), plus the learned array-and-bias's own uncertainty (fully correlated);
    and the car's posterior uncertainty adds its consumption's error (fully correlated)."""
    g, cal, bat, s = problem.grid, problem.calendar, problem.vehicle.battery, problem.settings
    e_pack = usable_energy_j(problem.vehicle)
    r, k0 = rollout, initial.node
    seg = np.arange(k0, g.n_segments)
    # Energy in per segment: the array while driving, the night's ramp, a stop's charge at its start node.
    vbar = 0.5 * (r.speed_ms[:-1] + r.speed_ms[1:])
    dt = np.diff(g.node_m) / np.maximum(vbar, 1e-9)
    e_in = r.solar_power_w * dt + r.night_energy_j
    for j, node in enumerate(g.stop_nodes):
        if node < g.n_segments:
            e_in[node] += r.stop_energy_j[j]
    mid_clock = 0.5 * (r.clock_s[:-1] + r.clock_s[1:])
    times = pd.DatetimeIndex(cal.wall_time(mid_clock[seg]))
    lat, lon = g.seg_mid_lat[seg], g.seg_mid_lon[seg]

    # The drag's 1-sigma error per segment from the wind's (dF/dw = 2 F / v_air), SoC.
    wind_sigma = s.wind_error_forecast_ms if getattr(problem.weather, "has_wind", False) else s.wind_error_ms
    if learned is not None and learned.wind_error_ms is not None:  # the car measured the wind: what is left of it
        wind_sigma = learned.wind_error_ms
    v_air = np.maximum(vbar - r.wind_along_ms, 1.0)
    drag = 2.0 * np.maximum(r.drag_n, 0.0) / v_air * wind_sigma * np.diff(g.node_m) / problem.vehicle.motor.efficiency
    drag = np.concatenate([[0.0], np.cumsum(drag[seg] / e_pack)])
    car = _car_soc(problem, r, seg, dt, e_pack, learned)

    # The sun's errors of hours apart partly cancel: correlation exp(-|dt| / tau) in wall time.
    wall_s = (times - times[0]).total_seconds().to_numpy() if len(times) else np.zeros(0)
    use_learned = learned is not None and learned.rows.get("array", 0) > 0
    tau = learned.sun_error_correlation_s if use_learned else s.sun_error_correlation_h * 3600.0

    def sun_cov(sigma_rel, sigma_common=0.0):
        """The sun's SoC error covariance summed over the first i and j segments (a full
        pack spills the shortfall first), shape (M+1, M+1): each segment's relative
        1-sigma ``sigma_rel`` correlated in time, plus ``sigma_common`` on all at once."""
        e = np.maximum(e_in[seg], 0.0) / e_pack
        x = np.maximum(sigma_rel * e - r.spill[seg] / Z10, 0.0)
        xc = np.maximum(sigma_common * e - r.spill[seg] / Z10, 0.0)
        c = np.outer(x, x) * np.exp(-np.abs(wall_s[:, None] - wall_s[None, :]) / tau) + np.outer(xc, xc)
        out = np.zeros((len(x) + 1, len(x) + 1))
        out[1:, 1:] = c.cumsum(axis=0).cumsum(axis=1)
        return out

    if use_learned:
        method = "learned"
        lead_days = np.clip((times - issued).total_seconds().to_numpy() / 86400.0, 0.0, None)

        def learned_sigma(max_lead_days=np.inf):
            return np.minimum(0.5, np.hypot(learned.sun_error_rel,
                                            s.sun_error_rel_per_day * np.minimum(lead_days, max_lead_days)))

        cov = sun_cov(learned_sigma(), learned.sun_gain_log_std)
    else:
        ratio, method = sun_ratio_p10(problem.weather, lat, lon, times, issued, s)
        cov = sun_cov((1.0 - ratio) / Z10)
    drive = np.sqrt(drag**2 + np.sum(car**2, axis=1))
    cum = np.hypot(np.sqrt(np.maximum(np.diag(cov), 0.0)), drive)  # per node k0 .. N; the sun independent of the rest
    soc = np.asarray(r.soc[k0:], dtype=float)
    low = soc - Z10 * cum
    i = int(np.argmin(low))
    with np.errstate(divide="ignore", invalid="ignore"):
        z = np.where(cum > 1e-12, (soc - bat.soc_min) / cum, np.where(soc >= bat.soc_min - 1e-9, np.inf, -np.inf))
    # The error of a forecast at most risk_horizon_h old: the one the re-plan then will
    # have (the forecast's own quantiles are what they are).
    if method == "error model":
        cov = sun_cov((1.0 - sun_ratio_p10(problem.weather, lat, lon, times, issued, s, max_lead_h=s.risk_horizon_h)[0])
                      / Z10)
    elif use_learned:
        cov = sun_cov(learned_sigma(s.risk_horizon_h / 24.0), learned.sun_gain_log_std)
    return PlanRisk(method=method, p10_min_soc=float(low[i]), p10_margin_soc=float(low[i] - bat.soc_min),
                    p10_margin_km=float(g.node_m[k0 + i] / 1000.0), probability_below_floor=float(np.max(_phi(-z))),
                    sigma_soc=cum, node0=k0, clock_s=np.asarray(r.clock_s[k0:], dtype=float), recent_sun_cov=cov,
                    recent_wind_soc=drag, recent_car_soc=car)


def _car_soc(problem, r, seg: np.ndarray, dt: np.ndarray, e_pack: float, learned) -> np.ndarray:
    """The car's consumption error the learned model leaves, SoC, summed from the plan's
    start: shape (M+1, 4), one column per principal direction of the car's posterior (the
    variance by node k is the sum of squares of row k; fully correlated along the plan).
    Zeros without a learned model."""
    out = np.zeros((len(seg) + 1, 4))
    if learned is None or not np.any(learned.car_cov):
        return out
    from strategist.estimator.learning import AUX_UNIT_W, C1_UNIT
    from strategist.model.vehicle import rolling_coefficient

    veh, grid = problem.vehicle, problem.grid
    h = np.diff(grid.node_m)[seg]
    vbar = 0.5 * (r.speed_ms[:-1] + r.speed_ms[1:])[seg]
    eta = veh.motor.efficiency
    mg = veh.body.mass_kg * veh.body.gravity_m_s2 / np.sqrt(1.0 + grid.seg_slope[seg] ** 2)
    # Energy per unit of each car state (filter units), J: drag, C_r, its speed term, standing load.
    sens = np.stack([np.maximum(r.drag_n[seg], 0.0) * h / eta, rolling_coefficient(veh, vbar) * mg * h / eta,
                     C1_UNIT * 3.6 * vbar * mg * h / eta, AUX_UNIT_W * dt[seg]], axis=1) / e_pack
    w, v = np.linalg.eigh(0.5 * (learned.car_cov + learned.car_cov.T))
    out[1:] = np.cumsum(sens @ (v * np.sqrt(np.maximum(w, 0.0))), axis=0)
    return out


def held_with(scale: float, confidence: float) -> float:
    """The confidence a back-off of ``scale`` times the one for ``confidence`` holds with."""
    return float(_phi(scale * normal_quantile(confidence)))


@dataclass(frozen=True)
class Feedback:
    """What the closed loop does about an error before it reaches the floor: the tube
    the back-off has to cover is the error between two of its re-plans, not the race's.

    A re-plan starts again from the measured SoC, so the error made before it is made up
    by the plan after it (it drives slower where the sun was short); the floor needs
    guarding at a node only against what the sun and wind can take between the last
    re-plan before that node and the node."""

    replan_nodes: np.ndarray
    """Grid nodes where the loop re-plans as it reaches them whatever happens (each
    control-stop arrival; the first node of each driving day after a morning re-plan),
    sorted."""
    deviation_soc: float | None = None
    """The loop also re-plans when the SoC strays this far from the plan (None: not)."""
    deviation_interval_h: float = 0.0
    """... at most this often: the error of that long comes on top of the deviation."""


def window_sigma(risk: PlanRisk, first, k) -> np.ndarray:
    """1-sigma of the SoC error the sun, the wind and the car make between nodes ``first``
    and ``k`` (indices on the risk's arrays, from its plan's start; arrays alike), as a
    forecast at most ``risk_horizon_h`` old has it: what the back-off guards against."""
    cov = risk.recent_sun_cov
    if cov is None:
        raise ValueError("the risk has no error arrays (see assess)")
    first, k = np.asarray(first), np.asarray(k)
    sun_var = cov[k, k] - cov[first, k] - cov[k, first] + cov[first, first]
    return np.sqrt(np.maximum(sun_var, 0.0) + window_drive_sigma(risk, first, k) ** 2)


def window_drive_sigma(risk: PlanRisk, first, k) -> np.ndarray:
    """... of the wind and the car alone (what an ensemble of the sun does not vary)."""
    wind, car = risk.recent_wind_soc, risk.recent_car_soc
    if wind is None:
        raise ValueError("the risk has no error arrays (see assess)")
    first, k = np.asarray(first), np.asarray(k)
    drive_var = (wind[k] - wind[first]) ** 2
    if car is not None:
        drive_var = drive_var + np.sum((car[k] - car[first]) ** 2, axis=-1)
    return np.sqrt(drive_var)


def backoff(risk: PlanRisk, n_nodes: int, settings: PlannerSettings, start_node: int | None = None,
            feedback: Feedback | None = None, error_scale: float = 1.0,
            sun_shortfall: Callable[[np.ndarray, np.ndarray], np.ndarray] | None = None) -> np.ndarray:
    """The floor's back-off per grid node (SoC, shape (n_nodes,)) that holds it with
    ``settings.risk_confidence`` under the error of the last ``risk_horizon_h`` before
    each node, counted from ``start_node`` (default: the risk's plan's start; a later
    node: a re-plan from there, cut from the same plan's errors): ``z * sigma_k(H)``, at
    most ``risk_max_backoff_soc``; zero behind the start and at it (it is measured).

    With the loop's ``feedback``, the window before node k starts no earlier than its
    last re-plan node before k; with deviation re-plans, the back-off is at most the
    deviation plus ``z`` sigma of the error one re-plan interval can make (the tube of
    a loop that corrects its plan whenever the SoC leaves it). ``error_scale``: the
    measured error's size against the stated one (:class:`ErrorCalibration`), on sigma.

    ``sun_shortfall(first, k)``: the sun's part from elsewhere, the SoC it takes between
    the nodes at the chosen confidence (an ensemble's members,
    :meth:`strategist.controller.ensemble_risk.MemberSpread.shortfall`); the wind's and the
    car's ``z`` sigma are added to it in quadrature (independent errors)."""
    k0 = risk.node0 if start_node is None else start_node
    i0 = k0 - risk.node0
    recent_cov, recent_wind = risk.recent_sun_cov, risk.recent_wind_soc
    if risk.clock_s is None or recent_cov is None or recent_wind is None:
        raise ValueError("the risk has no error arrays to cut back-offs from (see assess)")
    if i0 < 0 or i0 >= len(risk.clock_s):
        raise ValueError(f"node {k0} is not on the plan the risk was found for (from node {risk.node0})")
    clock = risk.clock_s[i0:]
    k = np.arange(i0, len(clock) + i0)
    lo = np.full(len(k), i0)
    if feedback is not None and len(feedback.replan_nodes):
        pts = np.asarray(feedback.replan_nodes, dtype=int) - risk.node0  # on the risk's arrays
        j = np.searchsorted(pts, k, side="left") - 1  # the last re-plan node before k
        lo = np.maximum(lo, np.where(j >= 0, pts[np.clip(j, 0, None)], i0))
    z = normal_quantile(settings.risk_confidence) * error_scale

    def guard(window_h: float) -> np.ndarray:
        """What the floor must be raised by against the error over ``window_h`` before each node."""
        first = np.maximum(lo, i0 + np.searchsorted(clock, clock - window_h * 3600.0, side="left"))
        if sun_shortfall is None:
            return z * window_sigma(risk, first, k)
        return np.hypot(sun_shortfall(first, k), z * window_drive_sigma(risk, first, k))

    b = guard(settings.risk_horizon_h)
    if feedback is not None and feedback.deviation_soc is not None:
        b = np.minimum(b, feedback.deviation_soc + guard(feedback.deviation_interval_h))
    out = np.zeros(n_nodes)
    out[k0:k0 + len(b)] = np.minimum(b, settings.risk_max_backoff_soc)
    out[k0] = 0.0
    return out


class ErrorCalibration:
    """How large the forecast's error has turned out against the size it stated: the
    scale on the back-off's sigma that the race's own measurements support.

    At each re-plan the measured SoC is compared with what the last plan predicted at
    the same place; divided by that plan's own sigma there (:attr:`PlanRisk.sigma_soc`,
    from its start), each innovation would be a standard normal draw if the stated
    spread were right. The scale is the root mean square of the innovations, shrunk to
    1 by ``prior_n`` pseudo-observations (covariance matching, as in adaptive Kalman
    filters), within ``limits``. A forecast that states too wide a P10 (a cautious
    provider) gives a scale below 1, and the loop stops carrying reserve it never uses; a
    forecast more wrong than it says gives one above 1.
    """

    def __init__(self, prior_n: float = 3.0, limits: tuple[float, float] = (0.3, 2.0), min_sigma_soc: float = 0.01):
        self.prior_n, self.limits, self.min_sigma_soc = float(prior_n), limits, float(min_sigma_soc)
        self.innovations: list[float] = []
        """The normalised innovations taken so far..."""
        self.weights: list[float] = []
        """... and how many observations each counts as."""

    def observe(self, risk: PlanRisk, position_node: float, predicted_soc: float, measured_soc: float) -> float | None:
        """Take one innovation: the car at (fractional) grid node ``position_node`` of the
        plan ``risk`` is of, its SoC measured and predicted there. Returns it (None: the
        plan had too little uncertainty there to learn from, or the place is not on it)."""
        x = position_node - risk.node0
        if not 0.0 < x <= len(risk.sigma_soc) - 1 or not np.isfinite(predicted_soc) or not np.isfinite(measured_soc):
            return None
        sigma = float(np.interp(x, np.arange(len(risk.sigma_soc)), risk.sigma_soc))
        if sigma < self.min_sigma_soc:
            return None
        z = (measured_soc - predicted_soc) / sigma
        self.innovations.append(float(z))
        self.weights.append(1.0)
        return float(z)

    def observe_plan(self, risk: PlanRisk, points: list[tuple[float, float]]) -> float | None:
        """Take one innovation for a plan followed: its SoC error (measured less planned)
        at the ``points`` (fractional grid node, error) the car passed on it, each divided
        by the 1-sigma the back-off gives the error from the plan's start to there
        (:func:`window_sigma`), and their root mean square taken. The points of one plan
        share much of their error: n of them count as sqrt(n) observations. Returns it
        (None: no point on the plan with uncertainty enough to learn from)."""
        if risk.recent_sun_cov is None:
            return None
        n = len(risk.recent_sun_cov)
        z = []
        for node, error in points:
            k = int(round(node - risk.node0))
            if not 0 < k < n or not np.isfinite(error):
                continue
            sigma = float(window_sigma(risk, 0, k))
            if sigma >= self.min_sigma_soc:
                z.append(error / sigma)
        if not z:
            return None
        rms = float(np.sqrt(np.mean(np.square(z))))
        self.innovations.append(rms)
        self.weights.append(float(np.sqrt(len(z))))
        return rms

    @property
    def scale(self) -> float:
        """The factor on the stated sigma (1 before any innovation)."""
        n, ss = float(np.sum(self.weights)), float(np.dot(self.weights, np.square(self.innovations)))
        return float(np.clip(np.sqrt((self.prior_n + ss) / (self.prior_n + n)), *self.limits))
