"""The loop learns its error at the scale it guards against (issue 23): the clouds'
correlation time from their variance over hours, and the back-off's calibration from every
plan the car followed, each checked against series whose answer is known in closed form."""

from __future__ import annotations

import numpy as np
import pandas as pd
import pytest

from strategist.controller.risk import ErrorCalibration, PlanRisk, window_sigma
from strategist.estimator._spread import BlockSpread, mean_variance_factor

BIN_S = 600.0


def _ar1(n: int, correlation_s: float, rng) -> np.ndarray:
    """A unit-variance series at BIN_S with correlation exp(-dt / correlation_s)."""
    rho = np.exp(-BIN_S / correlation_s)
    x = np.empty(n)
    x[0] = rng.normal()
    for i in range(1, n):
        x[i] = rho * x[i - 1] + np.sqrt(1 - rho * rho) * rng.normal()
    return x


def _days(series: np.ndarray, rows_per_day: int = 54) -> list[tuple[float, float]]:
    """(epoch s, value) of the series driven 9 h a day (54 ten-minute rows), nights between."""
    out = []
    for i, v in enumerate(series):
        day, row = divmod(i, rows_per_day)
        out.append((day * 86400.0 + row * BIN_S, float(v)))
    return out


def test_the_variance_factor_is_the_closed_form():
    """n rows of one error: 1; independent rows: 1/n; the exponential's double sum."""
    t = np.arange(18) * BIN_S
    assert mean_variance_factor(t, 1e15) == pytest.approx(1.0, rel=1e-9)
    assert mean_variance_factor(t, 1e-3) == pytest.approx(1.0 / 18, rel=1e-9)
    rho = np.exp(-BIN_S / 3600.0)
    n = 18
    closed = (n + 2 * sum((n - k) * rho**k for k in range(1, n))) / n**2
    assert mean_variance_factor(t, 3600.0) == pytest.approx(closed, rel=1e-12)


@pytest.mark.parametrize("true_s", [1800.0, 3600.0])
@pytest.mark.parametrize("seed", [1, 2])
def test_an_exponential_error_gives_back_its_own_correlation_time(true_s, seed):
    """Six weeks of an exponentially correlated error: the blocks' correlation time is
    the true one (within its sampling error: 126 blocks), whatever prior it started from."""
    spread = BlockSpread(bin_s=BIN_S)
    for t, v in _days(_ar1(54 * 42, true_s, np.random.default_rng(seed))):
        spread.add(t, v)
    for prior in (900.0, 6 * 3600.0):
        assert spread.correlation_s(1.0, prior) == pytest.approx(true_s, rel=0.4)


@pytest.mark.parametrize("seed", [7, 8])
def test_clouds_an_hour_late_cancel_over_hours(seed):
    """A timing error (the same clouds an hour late: the departure is the difference of
    a smooth field and itself shifted) is as large row to row as the field, correlated at
    lag one, and cancels over hours: its blocks' correlation time is far below the lag-one
    one: the exponential then gives a day's sum a spread well below the lag-one one's,
    and still not below the series' own."""
    rng = np.random.default_rng(seed)
    field = _ar1(54 * 30 + 6, 2 * 3600.0, rng)
    dep = field[6:] - field[:-6]  # an hour late: 6 rows
    lag1 = np.corrcoef(dep[1:], dep[:-1])[0, 1]
    lag1_s = -BIN_S / np.log(lag1)
    spread = BlockSpread(bin_s=BIN_S)
    for t, v in _days(dep):
        spread.add(t, v)
    sigma = float(np.std(dep))
    tau = spread.correlation_s(sigma, lag1_s)
    assert tau < 0.6 * lag1_s
    # A day's sum: the exponential of tau against the series' own day sums, and the lag-one one's.
    days = dep[: 54 * 30].reshape(30, 54)
    true_var = float(np.mean(days.mean(axis=1) ** 2))
    t = np.arange(54) * BIN_S
    assert sigma**2 * mean_variance_factor(t, tau) < 0.6 * sigma**2 * mean_variance_factor(t, lag1_s)
    assert sigma**2 * mean_variance_factor(t, tau) > true_var


def test_no_block_is_the_prior_and_state_round_trips():
    spread = BlockSpread(bin_s=BIN_S)
    assert spread.correlation_s(0.2, 3000.0) == 3000.0
    for i in range(11):  # short of min_rows
        spread.add(i * BIN_S, 0.1)
    assert spread.correlation_s(0.2, 3000.0) == 3000.0
    for t, v in _days(_ar1(200, 3600.0, np.random.default_rng(1))):
        spread.add(t + 10 * 86400.0, v)
    again = BlockSpread(bin_s=BIN_S)
    again.load(spread.state())
    assert again.correlation_s(1.0, 3000.0) == spread.correlation_s(1.0, 3000.0)


def _risk(n: int = 40, step_sigma: float = 0.03) -> PlanRisk:
    """A plan's errors: the sun independent per segment (step_sigma each), no wind or car."""
    var = np.concatenate([[0.0], np.cumsum(np.full(n, step_sigma**2))])
    cov = np.minimum.outer(var, var)  # a random walk: cov(i, j) = var(min(i, j))
    return PlanRisk(method="forecast P10", p10_min_soc=0.2, p10_margin_soc=0.05, p10_margin_km=0.0,
                    probability_below_floor=0.1, sigma_soc=np.sqrt(var), node0=100,
                    clock_s=np.arange(n + 1) * 1800.0, recent_sun_cov=cov, recent_wind_soc=np.zeros(n + 1),
                    recent_car_soc=None)


def test_window_sigma_is_the_random_walks():
    risk = _risk()
    assert float(window_sigma(risk, 0, 16)) == pytest.approx(0.03 * 4, rel=1e-12)
    assert float(window_sigma(risk, 7, 16)) == pytest.approx(0.03 * 3, rel=1e-12)


@pytest.mark.parametrize("true_scale", [0.4, 1.0, 1.8])
def test_the_calibration_learns_the_scale_of_the_plans_followed(true_scale):
    """Each plan followed: its SoC errors at its checkpoints, a random walk of true_scale
    times the stated steps; one innovation per plan (their root mean square), weighted by
    sqrt(checkpoints). Thirty plans find the scale; the prior's pull is sqrt(n)-weighted."""
    risk = _risk()
    rng = np.random.default_rng(11)
    cal = ErrorCalibration(prior_n=3.0)
    for _ in range(30):
        walk = np.cumsum(true_scale * 0.03 * rng.normal(size=40))
        points = [(100.0 + k + 1, float(walk[k])) for k in range(3, 40, 4)]
        assert cal.observe_plan(risk, points) is not None
    assert cal.scale == pytest.approx(true_scale, rel=0.2)
    one = ErrorCalibration(prior_n=3.0)
    z = one.observe_plan(risk, [(104.0, 0.0), (116.0, 0.0), (136.0, 0.0), (140.0, 0.0)])
    assert z == 0.0 and one.scale == pytest.approx(np.sqrt(3.0 / (3.0 + 2.0)))
    assert one.observe_plan(risk, [(100.0, 0.3), (99.0, 0.3), (141.0, 0.3)]) is None  # start, behind, beyond


def test_the_estimator_keeps_the_soc_every_step_driven():
    """A checkpoint each risk_calibration_step_km while driving, none while parked."""
    import datetime as dt

    from strategist.config import PlannerSettings, load_event, load_vehicle
    from strategist.estimator.state import Measurement, RaceEstimator
    from strategist.model.problem import prepare
    from strategist.model.route import load_route
    from strategist.model.weather import ClearSkyWeather

    p = prepare(load_event(), load_vehicle(), load_route(), ClearSkyWeather(),
                PlannerSettings(step_km=10, risk_calibration_step_km=20.0, learn_car=False, learn_sun=False))
    est = RaceEstimator(p)
    t0 = pd.Timestamp(p.calendar.start)
    for i in range(0, 3 * 3600, 30):  # 3 h at 72 km/h: 216 km
        est.ingest(Measurement(time=(t0 + dt.timedelta(seconds=i)).to_pydatetime(), distance_km=0.02 * i,
                               speed_kmh=72.0, soc=0.9 - 1e-5 * i))
    for i in range(3 * 3600, 4 * 3600, 30):  # then parked an hour
        est.ingest(Measurement(time=(t0 + dt.timedelta(seconds=i)).to_pydatetime(), distance_km=216.0,
                               speed_kmh=0.0, soc=0.8))
    cps = est.race_state().checkpoints
    km = np.array([c[1] for c in cps]) / 1000.0
    assert len(cps) == 11 and np.allclose(np.diff(km), 20.0, atol=0.7)
    assert all(c[2] < 0.9 for c in cps[1:]) and all(c[1] <= 216e3 for c in cps)
