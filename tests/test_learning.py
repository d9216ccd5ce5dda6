"""The loop that learns (issue 23): the car and the forecast's bias from the car's own
telemetry, checked against cars and skies the tests make (strategist.estimator.learning).

A test drive is the physics of the forward simulation (the NLP's check) driven by a car
that is not its TOML, under a truth weather, its telemetry as the simulated car sends it
(strategist.simulator.car.truth_samples): what the learner is shown is a car's readings,
never the answer.
"""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest

from closed_loop_cases import car_with_errors
from strategist.config import PlannerSettings, load_event, load_vehicle
from strategist.model.problem import prepare
from strategist.estimator.learning import ModelLearner
from strategist.estimator.state import RaceEstimator
from strategist.model.route import load_route
from strategist.model.vehicle import drive_power
from strategist.model.weather import ClearSkyWeather, ScaledWeather
from strategist.simulator.car import truth_samples
from strategist.simulator.forward import simulate_profile
from strategist.simulator.perturbed import PerturbedWeather

SPEEDS_KMH = (60.0, 75.0, 90.0)


@pytest.fixture(scope="module")
def problem():
    return prepare(load_event(), load_vehicle(), load_route(), ClearSkyWeather(), PlannerSettings(step_km=10))


def drive_records(problem, true_vehicle, truth, *, hours: float = 8.0, period_s: float = 10.0, noise: float = 0.01,
               seed: int = 0):
    """The telemetry of ``true_vehicle`` under ``truth`` driving a speed profile that
    swings between 50 and 100 km/h over 150 km, for the first ``hours`` of race clock."""
    g = problem.grid
    speeds = (75.0 + 25.0 * np.sin(2 * np.pi * g.node_m / 150e3)) / 3.6
    fwd = simulate_profile(problem.route, g, problem.calendar, truth, true_vehicle, np.minimum(speeds, g.node_limit_ms),
                           start_soc=0.95)
    out = []
    for smp in truth_samples(fwd, problem.route, problem.calendar, truth, true_vehicle, period_s=period_s,
                             night_period_s=300.0, start_clock_s=0.0, rng=np.random.default_rng(seed),
                             sensor_noise=noise):
        if (smp.wall - problem.calendar.start.to_pydatetime()).total_seconds() > hours * 3600.0:
            break
        out.append(smp.measurement())
    return out


def learn(problem, records, weather=None, **settings) -> RaceEstimator:
    p = prepare(problem.event, problem.vehicle, problem.route, weather or problem.weather,
                problem.settings.model_copy(update=settings))
    est = RaceEstimator(p)
    for rec in records:
        est.ingest(rec)
    est.learner.update(final=True)
    return est


def flat_power_w(vehicle, correction=None) -> np.ndarray:
    v = np.array(SPEEDS_KMH) / 3.6
    return drive_power(v, 0.0, 0.0, vehicle, correction=correction)[0]


@pytest.mark.parametrize("seed", [1, 2, 3])
def test_a_car_unlike_its_toml_is_learned_from_its_power_readings(problem, seed):
    """Seeded cars off their TOML by up to 15 % (drag, rolling, array) and 0-50 W of
    standing load, under a sky with seeded clouds: after a day's drive the learned car's
    power at 60, 75 and 90 km/h on the flat is within 3 % of the true car's, much nearer
    than the TOML's, and the learned sigma of that power covers the error."""
    toml = problem.vehicle
    true, err = car_with_errors(toml, seed)
    truth = PerturbedWeather(ClearSkyWeather(), seed=seed)
    est = learn(problem, drive_records(problem, true, truth, seed=seed))
    model = est.learned()
    p_true, p_toml = flat_power_w(true), flat_power_w(toml)
    p_fit = flat_power_w(toml, model.correction)
    assert np.all(np.abs(p_fit / p_true - 1) < 0.03), (err, p_fit / p_true)
    assert np.max(np.abs(p_fit / p_true - 1)) < 0.5 * np.max(np.abs(p_toml / p_true - 1)) + 0.005
    assert model.rows["drive_power"] > 100 and model.rows["outliers"] < 0.02 * model.rows["drive_power"]
    # The power's sigma from the car's posterior (finite differences of the four states).
    learner = est.learner
    jac = np.stack([flat_power_w(toml, learner._correction(np.eye(4)[j], toml.correction)) - flat_power_w(toml)
                    for j in range(4)], axis=1)
    sigma = np.sqrt(np.einsum("ij,jk,ik->i", jac, model.car_cov, jac))
    assert np.all(np.abs(p_fit - p_true) < 3.0 * sigma + 0.005 * p_true)


def test_outliers_gaps_and_missing_fields_do_not_mislead_it(problem):
    """The same drive with one record in fifty's power readings wrong by a factor of five,
    a third of them without the motor's power and a gap of an hour: the learned car is
    within 3 % again, and the wrong readings are counted as outliers."""
    from dataclasses import replace

    true, _ = car_with_errors(problem.vehicle, 4)
    recs = drive_records(problem, true, ClearSkyWeather(), seed=4)
    rng = np.random.default_rng(4)
    bad = []
    for i, r in enumerate(recs):
        if 3000 < i < 3360:  # an hour with no telemetry
            continue
        if rng.uniform() < 0.02 and r.battery_power_w is not None:
            r = replace(r, battery_power_w=5.0 * r.battery_power_w, battery_current_a=5.0 * r.battery_current_a)
        if i % 3 == 0:
            r = replace(r, motor_power_w=None)
        bad.append(r)
    model = learn(problem, bad).learned()
    p_fit = flat_power_w(problem.vehicle, model.correction)
    assert np.all(np.abs(p_fit / flat_power_w(true) - 1) < 0.03)
    assert model.rows["outliers"] > 0


def test_what_the_data_do_not_identify_stays_at_its_prior(problem):
    """A drive at one steady speed: the drag area, C_r and its speed term cannot be told
    apart (only their sum at that speed), and the pack's resistance needs a swing of the
    current: they say so, and the resistance is its prior exactly."""
    g = problem.grid
    fwd = simulate_profile(problem.route, g, problem.calendar, ClearSkyWeather(), problem.vehicle,
                           np.minimum(g.node_limit_ms, 70 / 3.6), start_soc=0.95)
    recs = [smp.measurement() for smp, _ in zip(truth_samples(fwd, problem.route, problem.calendar, ClearSkyWeather(),
                                                               problem.vehicle, period_s=10.0, night_period_s=300.0,
                                                               start_clock_s=0.0), range(2000))]
    model = learn(problem, recs).learned()
    par = model.parameters
    assert not par["rolling_resistance_per_kmh"].identified
    assert not par["battery_resistance_ohm"].identified
    assert par["battery_resistance_ohm"].value == par["battery_resistance_ohm"].prior
    assert par["rolling_resistance_per_kmh"].std > 0.5 * par["rolling_resistance_per_kmh"].prior_std


def test_a_forecast_biased_for_days_is_learned_and_a_new_one_keeps_part_of_it(problem):
    """Under a sky 20 % darker than the forecast, the learned sun (array times bias) is
    0.8 of the forecast's within 3 %; a new forecast keeps the array and half the bias
    (log), and starts its clouds of now from zero."""
    truth = ScaledWeather(ClearSkyWeather(), 0.8)
    est = learn(problem, drive_records(problem, problem.vehicle, truth, hours=16.0))
    model = est.learned()
    assert model.correction.array_scale * model.sun_bias == pytest.approx(0.8, rel=0.03)
    assert model.sun_bias < 0.95  # most of it is the forecast's (the array's prior is the tighter)
    learner = est.learner
    before = learner.x.copy()
    est.new_forecast(ClearSkyWeather())
    after = est.learned()
    assert after.correction.array_scale == pytest.approx(model.correction.array_scale, rel=1e-9)
    assert np.log(after.sun_bias) == pytest.approx(problem.settings.learn_sun_bias_carryover * np.log(model.sun_bias))
    assert learner.x[6] == 0.0 and before[6] != 0.0


def test_soc_alone_teaches_the_consumption(problem):
    """Telemetry with no power readings at all (SoC, speed and position): the SoC's fall
    is all there is, and a car that uses more than its TOML is learned from it: the
    learned cruise power is at least halfway from the TOML's to the truth's."""
    from dataclasses import replace

    true = problem.vehicle.model_copy(update={"body": problem.vehicle.body.model_copy(update={
        "drag_coefficient": problem.vehicle.body.drag_coefficient * 1.15,
        "rolling_resistance": problem.vehicle.body.rolling_resistance * 1.15})})
    recs = [replace(r, battery_power_w=None, battery_current_a=None, battery_voltage_v=None, motor_power_w=None,
                    array_power_w=None, air_speed_kmh=None) for r in drive_records(problem, true, ClearSkyWeather())]
    model = learn(problem, recs).learned()
    assert model.rows["soc"] > 5 and model.rows["drive_power"] == 0
    p_true, p_toml = flat_power_w(true), flat_power_w(problem.vehicle)
    p_fit = flat_power_w(problem.vehicle, model.correction)
    assert np.all(np.abs(p_fit - p_true) < 0.5 * np.abs(p_toml - p_true))


def test_the_learner_is_the_same_whenever_it_runs_and_restores_from_its_state(problem):
    """Processed after every record or once at the end, the same records give the same
    estimate (the service rebuilds it from its log); and a learner restored from the
    JSON of another's state at half time, fed the second half, ends where it does."""
    true, _ = car_with_errors(problem.vehicle, 5)
    recs = drive_records(problem, true, PerturbedWeather(ClearSkyWeather(), seed=5), hours=5.0)
    once = learn(problem, recs).learner
    settings = problem.settings
    eager = ModelLearner(problem.route, problem.vehicle, problem.weather, settings)
    est = RaceEstimator(problem)
    half = len(recs) // 2
    state = None
    for i, rec in enumerate(recs):
        est.ingest(rec)
        eager.add(rec.time.timestamp(), est.distance_m, rec, moving=not (est.parked or est.parked_for_night))
        eager.update()
        if i == half:
            state = json.loads(json.dumps(eager.state_dict()))
    eager.update(final=True)
    assert np.allclose(eager.x, once.x, rtol=1e-9, atol=1e-12) and np.allclose(eager.P, once.P, rtol=1e-9, atol=1e-14)
    restored = ModelLearner(problem.route, problem.vehicle, problem.weather, settings)
    restored.load_state(state)
    est2 = RaceEstimator(problem)
    for i, rec in enumerate(recs):
        est2.ingest(rec)
        if i > half:
            restored.add(rec.time.timestamp(), est2.distance_m, rec, moving=not (est2.parked or est2.parked_for_night))
    restored.update(final=True)
    assert np.allclose(restored.x, once.x, rtol=1e-9, atol=1e-12)


def _records_at(problem, km: float, soc: float, start: "pd.Timestamp", n: int, every_s: float = 30.0,
                speed_kmh: float = 70.0):
    """``n`` records of the car driving at ``speed_kmh`` from ``km``, every ``every_s``,
    the SoC steady at ``soc``."""
    import datetime as dt

    from strategist.estimator.state import Measurement

    out = []
    for i in range(n):
        s = km * 1000.0 + speed_kmh / 3.6 * every_s * i
        lat, lon = problem.route.position_at(s)
        out.append(Measurement(time=(start + dt.timedelta(seconds=every_s * i)).to_pydatetime(), lat=float(lat),
                               lon=float(lon), speed_kmh=speed_kmh, soc=soc))
    return out


@pytest.mark.slow
def test_a_replan_that_cannot_keep_the_floor_is_a_recovery_and_is_followed(problem):
    """Ten minutes before the first day's close with the pack at 0.12 (below the 0.15
    floor): no plan keeps the floor at tonight's camp. Borne out by readings over two
    minutes, the re-plan is the recovery (the least shortfall) and the loop follows it;
    the same SoC in one reading (a glitch) does not replace the good plan."""
    import pandas as pd

    from strategist.controller.loop import MPCLoop

    settings = problem.settings.model_copy(update={"risk_confidence": 0.0})
    loop = MPCLoop.for_race(problem.event, problem.vehicle, problem.route, None, settings)
    good = loop.replan(None).plan
    assert good.status == "optimal"
    at = pd.Timestamp(problem.calendar.closes[0]) - pd.Timedelta(minutes=10)
    km = float(np.interp(problem.calendar.day_lengths_s[0] / 3600.0 - 0.2, good.nodes.race_clock_h,
                         good.nodes.distance_km))
    glitch = MPCLoop.for_race(problem.event, problem.vehicle, problem.route, None, settings)
    glitch.plan = good
    glitch.observe(_records_at(problem, km, 0.12, at, 1))
    refused = glitch.replan()
    assert refused.result.plan.status == "recovery" and not refused.accepted and glitch.plan is good
    loop.observe(_records_at(problem, km, 0.12, at - pd.Timedelta(minutes=2), 5))
    out = loop.replan()
    plan = out.result.plan
    assert plan.status == "recovery" and out.accepted and loop.plan is plan
    assert "shortfall" in plan.message and plan.has_speeds
    assert plan.totals.min_soc < problem.vehicle.battery.soc_min


def test_readings_no_car_could_give_are_held_at_a_plausible_bound(problem):
    """An hour at 60 km/h whose readings disagree (900 W out of the pack while the SoC
    falls as 216 W would: a wrong sign, sensor or pack size): the estimate says what the
    readings say, the plans' correction stays within PLAUSIBLE_CHANGE of the TOML and
    names what it held."""
    import dataclasses
    import datetime as dt

    from strategist.estimator.learning import PLAUSIBLE_CHANGE

    start = problem.calendar.start + dt.timedelta(hours=1)
    recs = [dataclasses.replace(r, soc=0.95 - 2e-5 * 5 * i, battery_power_w=900.0, array_power_w=700.0)
            for i, r in enumerate(_records_at(problem, 60.0, 0.95, start, 720, every_s=5.0, speed_kmh=60.0))]
    model = learn(problem, recs).learned()
    energy = model.parameters["battery_energy_j"]
    assert energy.value > 2.0 * energy.prior  # the readings' pack: far beyond the TOML's
    assert "energy_scale" in model.held
    for name, change in PLAUSIBLE_CHANGE.items():
        value, ref = getattr(model.correction, name), getattr(problem.vehicle.correction, name)
        bound = change if name.endswith("_w") else change * ref
        assert abs(value - ref) <= bound + 1e-9, name


@pytest.mark.parametrize("north_ms", [-2.5, 2.0])
def test_a_wind_the_forecast_lacks_is_learned_from_the_air_speed(problem, north_ms):
    """A steady wind from the north (blowing south: a tailwind on the road south) or
    from the south (a headwind), which the forecast (a clear sky, calm) lacks: the car's
    air speed teaches it. The wind along the road is learned within 0.3 m/s, the wind
    the plans may still be wrong by is below the prior, and the drag the plans take
    is the closed form's for that wind at the car's speed."""
    from forecast_fixtures import SyntheticWeather

    truth = SyntheticWeather(wind_uv=lambda lat, lon, t: (0.0, north_ms))
    recs = drive_records(problem, problem.vehicle, truth, hours=6.0)
    assert any(r.air_speed_kmh is not None for r in recs)
    learner = learn(problem, recs).learner
    assert learner.wind.rows > 20
    heading = problem.route.heading_between(np.array([100e3]), np.array([300e3]))
    from strategist.estimator._wind import along_unit

    learned_along = float(along_unit(heading)[0] @ learner.wind.x)
    true_along = float(along_unit(heading)[0] @ np.array([0.0, north_ms]))
    assert learned_along == pytest.approx(true_along, abs=0.3)
    model = learner.estimate()
    assert model.wind_error_ms is not None and model.wind_error_ms < problem.settings.wind_error_ms
    # Headwind: more drag; tailwind: less (the plans' drag area times the factor).
    assert (model.wind_drag_factor > 1.0) == (true_along < 0.0)
    alpha, v = problem.vehicle.body.wind_altitude_coefficient, learner.wind.speed_ms
    lead = 0.5 * problem.settings.risk_horizon_h * 3600.0
    decayed = np.exp(-lead / learner.wind.correlation_s) * true_along
    assert model.wind_drag_factor == pytest.approx(((v - alpha * decayed) / v) ** 2, abs=0.03)
    # The correction the plans take holds it; the car's correction and drag area are the car's own.
    no_wind = learn(problem, [dataclasses.replace(r, air_speed_kmh=None) for r in recs]).learner.estimate()
    assert no_wind.wind_error_ms is None and no_wind.wind_drag_factor == 1.0
    assert model.correction.drag_scale == pytest.approx(
        model.parameters["drag_area_m2"].value / (problem.vehicle.body.drag_coefficient
                                                  * problem.vehicle.body.frontal_area_m2), rel=1e-9)
    assert model.plan_correction.drag_scale == pytest.approx(model.correction.drag_scale * model.wind_drag_factor,
                                                             rel=1e-12)


def test_a_new_forecast_keeps_the_learned_wind_as_far_as_it_keeps_the_sun_s_bias(problem):
    """The wind error learned against one forecast stays measured when a new forecast
    comes: its bias kept by learn_sun_bias_carryover, its uncertainty grown back towards
    the prior (not dropped from the plans until the next bin)."""
    from forecast_fixtures import SyntheticWeather

    recs = drive_records(problem, problem.vehicle, SyntheticWeather(wind_uv=lambda lat, lon, t: (0.0, 2.5)), hours=4.0)
    learner = learn(problem, recs).learner
    before = learner.estimate()
    keep = problem.settings.learn_sun_bias_carryover
    learner.new_forecast(problem.weather)
    after = learner.estimate()
    assert after.wind_bias_ms == pytest.approx(tuple(keep * np.array(before.wind_bias_ms)), abs=1e-12)
    assert before.wind_error_ms < after.wind_error_ms <= problem.settings.wind_error_ms + 1e-12
    assert after.wind_drag_factor > 1.0  # a headwind on the road south still (the wind blows north), kept in part
    assert abs(np.log(after.wind_drag_factor)) < abs(np.log(before.wind_drag_factor))
