"""No NaN anywhere (issue 9, item 5): a power the pack cannot deliver limits the simulated
car, as its motor controller would; an empty pack stops it; the battery root stays
finite far outside its domain; and a closed-loop race that used to end in a traceback
ends in a message and an exit code."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from forecast_fixtures import DarkWeather
from strategist.config import load_event, load_vehicle
from strategist.model.racetime import RaceCalendar
from strategist.model.route import build_grid, route_from_points
from strategist.model.vehicle import battery_internal_power, max_battery_output_w
from strategist.simulator.forward import simulate_profile

CLI = [sys.executable, "-m", "strategist.cli"]
CONFIGS = Path(__file__).resolve().parents[1] / "configs"




def weak_pack(r_dis: float):
    """The default car with a pack of discharge resistance ``r_dis`` (ohm)."""
    car = load_vehicle()
    return car.model_copy(update={"battery": car.battery.model_copy(update={"resistance_discharge_ohm": r_dis})})


def road(profile_m, alt_m, name="road"):
    """A straight road due south from 20 S: altitude ``alt_m`` at distances ``profile_m``."""
    d = np.arange(0.0, profile_m[-1] + 1.0, 250.0)
    lat = -20.0 - d / 111_195.0
    return route_from_points(lat, np.full_like(lat, 133.5), np.interp(d, profile_m, alt_m), name=name, distance_m=d)


def drive(route, car, v_ms, start_soc=0.95):
    event = load_event().model_copy(update={"control_stops": [], "finish_km": None})
    cal = RaceCalendar.from_event(event)
    grid = build_grid(route, step_m=3000.0, car_max_speed_ms=car.max_speed_ms)
    return simulate_profile(route, grid, cal, DarkWeather(), car, np.full(len(grid.node_m), v_ms),
                            start_soc=start_soc, from_rest=False, step_m=100.0)


# ------------------------------------------------------------------- the battery root
@pytest.mark.parametrize("switch_w", [0.0, 50.0])
def test_battery_root_is_finite_far_beyond_its_domain(switch_w):
    car = load_vehicle()
    p_max = max_battery_output_w(car, margin=0.0)
    p = np.concatenate([np.linspace(-50 * p_max, 50 * p_max, 20001), [-1e300, -1e15, -1e9, 1e9, 1e15, 1e300],
                        [p_max * (1 - 1e-12), p_max, p_max * (1 + 1e-12)]])
    p_b = battery_internal_power(p, car, switch_w=switch_w)
    assert np.all(np.isfinite(p_b))
    # Losses still cost energy, and more demand never costs less.
    assert np.all(p_b >= p - 1e-9 * np.abs(p))
    order = np.argsort(p)
    assert np.all(np.diff(p_b[order]) >= -1e-9 * np.abs(p_b[order][1:]))
    if switch_w == 0.0:  # continuous at the top of the root: twice the terminal power
        assert battery_internal_power(p_max, car) == pytest.approx(2 * p_max, rel=1e-9)
        assert float(battery_internal_power(10 * p_max, car)) == pytest.approx(20 * p_max, rel=1e-12)
    # Scalars too.
    assert np.isfinite(battery_internal_power(1e7, car)) and np.isfinite(battery_internal_power(-1e7, car))


def test_max_battery_output():
    car = load_vehicle()
    bat = car.battery
    theory = bat.open_circuit_voltage_v**2 / (4 * bat.resistance_discharge_ohm)
    assert max_battery_output_w(car, margin=0.0) == pytest.approx(theory)
    assert max_battery_output_w(car) == pytest.approx(0.98 * theory)
    assert max_battery_output_w(weak_pack(0.0)) == np.inf


# -------------------------------------------------------------- the limited car
def test_a_weak_pack_limits_the_climb_not_the_road():
    """Flat 20 km, a 5 km climb at 6 %, flat 20 km, at 90 km/h: the flat needs ~2.2 kW,
    the climb ~6.6 kW. A pack of 8 ohm delivers 4.9 kW: the car slows on the climb only."""
    route = road([0.0, 20_000.0, 25_000.0, 45_000.0], [100.0, 100.0, 400.0, 400.0], "climb")
    v = 25.0
    strong, weak = drive(route, load_vehicle(), v), drive(route, weak_pack(8.0), v)
    assert strong.battery_limited_m == 0.0 and not strong.battery_limited.any()
    assert np.all(strong.step_speed_ms == pytest.approx(v))
    p_avail = max_battery_output_w(weak_pack(8.0))
    assert p_avail == pytest.approx(0.98 * 5000.0)

    lim = weak.battery_limited
    mid = 0.5 * (weak.distance_m[:-1] + weak.distance_m[1:])
    assert weak.battery_limited_m == pytest.approx(5000.0, abs=300.0)
    assert np.all(lim[(mid > 20_300) & (mid < 24_700)]) and not lim[(mid < 19_700) | (mid > 25_300)].any()
    # Slower where limited (the speed the pack allows, found by bisection), unchanged elsewhere.
    u = weak.step_speed_ms
    assert np.all(u[lim] < v) and np.all(u[lim] > 15.0)
    assert np.all(u[(mid > 21_000) & (mid < 24_000)] < v - 4.0)  # the climb proper (edges smoothed)
    assert np.all(u[~lim] == pytest.approx(v))
    # There the pack gives exactly its maximum: eq. 6 at p_avail, no more.
    assert weak.battery_power_w[lim] == pytest.approx(float(battery_internal_power(p_avail, weak_pack(8.0))), rel=1e-6)
    # The climb takes longer; the state stays finite everywhere.
    extra = float(np.sum(np.diff(weak.distance_m)[lim] * (1 / u[lim] - 1 / v)))
    assert extra > 30.0
    assert weak.driving_time_s == pytest.approx(strong.driving_time_s + extra, rel=1e-9)
    assert np.all(np.isfinite(weak.soc)) and np.all(np.isfinite(weak.clock_s))
    assert np.all(np.diff(weak.clock_s) > 0)
    assert weak.finished and weak.ran_flat_m is None and weak.min_soc > 0.3


def test_a_pack_that_cannot_move_the_car_at_speed_drives_it_slower():
    """A 40 ohm pack delivers 0.98 kW, less than the 2.2 kW of 90 km/h on the flat: the
    whole road at the speed where drag and rolling take exactly that."""
    car = weak_pack(40.0)
    route = road([0.0, 30_000.0], [100.0, 100.0], "flat")
    r = drive(route, car, 25.0)
    p_avail = max_battery_output_w(car)
    c_d = 0.5 * 1.225 * car.body.drag_coefficient * car.body.frontal_area_m2
    roll = car.body.mass_kg * car.body.gravity_m_s2 * car.body.rolling_resistance / np.sqrt(1.0)
    u = np.roots([c_d, 0.0, roll, -p_avail]).real.max()  # (c_d u^2 + m g C_r) u = p_avail
    assert 15.0 < u < 20.0
    assert r.battery_limited_m == pytest.approx(route.length_m, rel=1e-9)
    assert r.step_speed_ms == pytest.approx(u, rel=1e-6)
    assert r.driving_time_s == pytest.approx(route.length_m / u, rel=1e-6)
    assert np.all(np.isfinite(r.soc)) and np.all(np.isfinite(r.battery_power_w))


def test_an_empty_pack_stops_the_car():
    """600 km in the dark at 72 km/h needs ~40 MJ from a 10.8 MJ pack: it runs flat, the
    result says where and that the car did not finish; nothing is NaN or infinite."""
    lat = np.linspace(-20.0, -25.4, 400)
    route = route_from_points(lat, np.full_like(lat, 133.5), np.full_like(lat, 300.0), name="flat")
    r = drive(route, load_vehicle(), 20.0, start_soc=0.5)
    assert not r.finished
    assert r.ran_flat_m is not None and 0 < r.ran_flat_m < route.length_m
    # Where the SoC crosses 0 (linear at constant power).
    i = int(np.argmax(r.soc < 0))
    assert r.distance_m[i - 1] <= r.ran_flat_m <= r.distance_m[i]
    for a in (r.soc, r.clock_s, r.battery_power_w, r.node_soc, r.node_clock_s):
        assert np.all(np.isfinite(a))
    # A pack that lasts: no flat.
    short = drive(road([0.0, 30_000.0], [100.0, 100.0]), load_vehicle(), 20.0)
    assert short.ran_flat_m is None and short.finished


# ------------------------------------------------------------- the closed loop
SHORT_EVENT = """name = "Two October days"
timezone = "Australia/Darwin"
start = 2023-10-22T08:30:00
last_day = 2023-10-23
start_soc = 0.95
finish_km = 700.0

[driving_window]
open = 08:00:00
close = 17:00:00

[replan]
daily_times = [07:30:00]
on_control_stop_arrival = true
on_forecast = false

[[control_stops]]
name = "Katherine"
km = 319.0
duration_min = 30
"""


def _vehicle_toml(tmp_path, r_dis: float):
    """The seed car's TOML with another discharge resistance."""
    text = (CONFIGS / "vehicles" / "montalto-2026.toml").read_text()
    assert "resistance_discharge_ohm = 3.04" in text
    path = tmp_path / f"weak-{r_dis:g}.toml"
    path.write_text(text.replace("resistance_discharge_ohm = 3.04", f"resistance_discharge_ohm = {r_dis}"))
    return path


@pytest.fixture(scope="module")
def october(tmp_path_factory):
    """Two October days to km 700 and a cloud field that is the truth (clearness 0.3-1
    by the half hour and by latitude band)."""
    from forecast_fixtures import cloud_field_truth, openmeteo_multi, route_sites, write_json
    from strategist.model.route import load_route

    tmp = tmp_path_factory.mktemp("october")
    event = tmp / "event.toml"
    event.write_text(SHORT_EVENT)
    truth = tmp / "truth.json"
    write_json(truth, openmeteo_multi(cloud_field_truth(1, "2023-10-22", 3), route_sites(load_route()),
                                      "2023-10-21", 4))
    return tmp, event, truth


def _simulate(tmp, event, vehicle, truth, *extra):
    log = tmp / f"{vehicle.stem}{len(extra)}.mcap"
    return subprocess.run([*CLI, "simulate", "--event", str(event), "--vehicle", str(vehicle), "--truth", str(truth),
                           "--replan", "daily", "--step-km", "6", "--telemetry-hz", "0.1", "--log", str(log),
                           "--json", "--quiet", *extra], capture_output=True, text=True, timeout=600)


def _finite_days(out):
    vals = [out["min_soc"]] + [d[k] for d in out["days"] for k in ("soc_start", "soc_end", "soc_min")]
    assert all(np.isfinite(vals)) and all(0.0 <= x <= 1.0 for x in vals)


def test_closed_loop_with_a_weak_pack_ends_in_a_message_not_a_traceback(october):
    """An 18 ohm pack (2.2 kW at most) planned on a clear sky under an October cloud
    field. The truth car's forward simulation asked the pack for more than it has late on
    the first day, eq. 6 gave NaN there, the NaN reached the night's camp and through it
    every telemetry sample, and ``strategist simulate`` died posting
    ``TelemetryRecord(soc=nan)``. Now the car runs flat on the first afternoon, stops
    there, and the command says so (exit 3). (Followed without a re-plan: a loop's floor
    guard re-plans before the pack runs flat.)"""
    tmp, event, truth = october
    r = _simulate(tmp, event, _vehicle_toml(tmp, 18.0), truth, "--replan", "never")
    assert "Traceback" not in r.stderr, r.stderr
    assert r.returncode == 3, r.stderr
    out = json.loads(r.stdout)
    assert not out["finished"] and out["reason"].startswith("ran flat")
    assert out["ran_flat_km"] is not None and 100.0 < out["ran_flat_km"] < 700.0
    assert out["min_soc"] == 0.0 and out["min_soc_km"] == pytest.approx(out["ran_flat_km"])
    _finite_days(out)


def test_closed_loop_that_knows_the_clouds_finishes_with_a_weak_pack(october):
    """A 40 ohm pack (1 kW at most: less than cruising takes, the sun makes up the rest)
    planned on the cloud field itself: it finishes; where its pack held it back (a
    morning start, ~2 km with today's planner) the result says how far."""
    tmp, event, truth = october
    r = _simulate(tmp, event, _vehicle_toml(tmp, 40.0), truth, "--forecast", str(truth))
    assert "Traceback" not in r.stderr, r.stderr
    assert r.returncode == 0, r.stderr
    out = json.loads(r.stdout)
    assert out["finished"] and out["ran_flat_km"] is None
    assert out["battery_limited_km"] >= 0.0
    _finite_days(out)


def test_simulate_failures_are_messages(october, tmp_path):
    """Bad input and an unreachable service end in a message and an exit code."""
    tmp, event, truth = october
    r = subprocess.run([*CLI, "simulate", "--event", str(event), "--truth", str(tmp_path / "missing.json"),
                        "--log", str(tmp_path / "x.mcap"), "--quiet"], capture_output=True, text=True, timeout=300)
    assert r.returncode == 2 and "Traceback" not in r.stderr and "missing.json" in r.stderr
    r = subprocess.run([*CLI, "simulate", "--event", str(event), "--url", "http://127.0.0.1:9",
                        "--log", str(tmp_path / "y.mcap"), "--quiet"], capture_output=True, text=True, timeout=300,
                       env={**os.environ, "STRATEGIST_WRITE_TOKEN": "x"})
    assert r.returncode == 1 and "Traceback" not in r.stderr, r.stderr
    assert "cannot reach the service at http://127.0.0.1:9" in r.stderr
