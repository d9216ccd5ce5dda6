"""A car's measured tables (issue 13): the readers, the smooth fits, and the tables in the
NLP, the forward simulation and the CLI.

Checked against independent references: the scalar model (every table flat), the closed
form a synthetic table was made from, finite differences of the NumPy physics (the
CasADi derivatives the NLP uses), a forward simulation of the plan, and the best
constant speed.
"""

from __future__ import annotations

import shutil
import subprocess
import sys
from pathlib import Path

import casadi as ca
import numpy as np
import pandas as pd
import pytest

from forecast_fixtures import SyntheticWeather
from strategist.config import PlannerSettings, VehicleConfig, default_config, load_event, load_vehicle
from strategist.model.problem import prepare
from strategist.errors import InputError
from strategist.model import vehicle as phys
from strategist.model import vehicle_tables as vt
from strategist.model.route import load_route
from strategist.model.solar import array_power_driving, array_power_sun_facing, sky_at
from strategist.model.tables import build_tables
from strategist.model.weather import ClearSkyWeather
from strategist.nlp.ocp import InitialState, RaceOCP

VEHICLES = Path(default_config("vehicle")).parent
TABLES_CAR = VEHICLES / "challenger-4m2-tables.toml"
STRATEGIST = [sys.executable, "-m", "strategist.cli"]

SCALAR_TOML = """
name = "scalar test car"
[body]
mass_kg = 300.0
drag_coefficient = 0.2
frontal_area_m2 = 0.9
rolling_resistance = 0.005
[array]
area_m2 = 6.0
efficiency = 0.25
{array}
[battery]
energy_j = 1.08e7
open_circuit_voltage_v = 400.0
resistance_discharge_ohm = 3.0
resistance_charge_ohm = 7.0
{battery}
[motor]
efficiency = 0.9
regen_efficiency = 0.8
auxiliary_power_w = 20.0
{motor}
"""


def _car(tmp_path: Path, name: str = "car", body: str = "", array: str = "", battery: str = "", motor: str = "",
         files: dict[str, str] | None = None):
    for fname, text in (files or {}).items():
        (tmp_path / fname).write_text(text)
    toml = SCALAR_TOML.format(array=array, battery=battery, motor=motor).replace(
        "rolling_resistance = 0.005", "rolling_resistance = 0.005\n" + body)
    path = tmp_path / f"{name}.toml"
    path.write_text(toml)
    return load_vehicle(path)


FLAT = dict(
    body='rolling_table = "roll.csv"\nyaw_table = "yaw.csv"\nyaw_reference = "along"',
    array='table = "array.csv"',
    battery='table = "bat.csv"',
    motor='map = "motor.csv"\nregen_table = "regen.csv"',
    files={
        "roll.csv": "speed_kmh,crr\n0,0.005\n50,0.005\n100,0.005\n130,0.005\n",
        "yaw.csv": "yaw_deg,cda_m2\n0,0.18\n10,0.18\n20,0.18\n30,0.18\n",
        "array.csv": "elevation_deg,rel_azimuth_deg,factor\n" + "".join(
            f"{e},{a},1.0\n" for e in (0, 30, 60, 90) for a in (0, 90, 180)),
        "bat.csv": "soc (%),ocv (V),resistance_discharge (ohm),resistance_charge (ohm)\n"
                   "0,400,3,7\n50,400,3,7\n100,400,3,7\n",
        "motor.csv": "speed_kmh,force_n,efficiency_pct\n" + "".join(
            f"{v},{f},90\n" for v in (20, 60, 100) for f in (20, 100, 300)),
        "regen.csv": "speed (m/s),efficiency\n1,0.8\n10,0.8\n30,0.8\n",
    },
)


@pytest.fixture(scope="module")
def scalar_and_flat(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("flat")
    return _car(tmp, "scalar"), _car(tmp, "flat", **FLAT)


def test_flat_tables_reduce_to_the_scalar_model(scalar_and_flat, tmp_path):
    """Every table, flat at the scalar's value, gives the scalar model's numbers: in the
    physics and in the sun on the array (the NLP's equations: the next test)."""
    scalar, flat = scalar_and_flat
    tyres = _car(tmp_path, "tyres", body='tyre_table = "t.csv"\ntyre_pressure_bar = 4.6\nyaw_table = "y.csv"',
                 files={"t.csv": "pressure (kPa),c0,c1 (s/m)\n400,0.005,0\n600,0.005,0\n",
                        "y.csv": "yaw_deg,cda_m2\n0,0.18\n30,0.18\n"})
    rng = np.random.default_rng(3)
    v = rng.uniform(3.0, 35.0, 50)
    slope = rng.uniform(-0.06, 0.06, 50)
    wind, cross = rng.uniform(-6, 6, 50), rng.uniform(-6, 6, 50)
    ap, am = rng.uniform(0, 0.6, 50), -rng.uniform(0, 0.6, 50)
    soc = rng.uniform(0.1, 1.0, 50)
    p_net = rng.uniform(-3000, 3000, 50)
    close = dict(rtol=1e-12, atol=1e-9)
    np.testing.assert_allclose(phys.grade_and_rolling_accel(slope, flat, v), phys.grade_and_rolling_accel(slope, scalar),
                               **close)
    # "along": the drag area times the head-on pressure, so a crosswind changes nothing.
    np.testing.assert_allclose(phys.drag_force(v, wind, flat, 1.1, cross), phys.drag_force(v, wind, scalar, 1.1),
                               **close)
    # The tyre table's pick, flat in pressure and speed; "apparent" without a crosswind.
    np.testing.assert_allclose(phys.grade_and_rolling_accel(slope, tyres, v), phys.grade_and_rolling_accel(slope, scalar),
                               **close)
    np.testing.assert_allclose(phys.drag_force(v, wind, tyres, 1.1), phys.drag_force(v, wind, scalar, 1.1), **close)
    np.testing.assert_allclose(phys.propulsion_power(v, ap, am, flat), phys.propulsion_power(v, ap, am, scalar),
                               **close)
    np.testing.assert_allclose(phys.battery_internal_power(p_net, flat, soc=soc),
                               phys.battery_internal_power(p_net, scalar), **close)
    assert phys.max_battery_output_w(flat) == pytest.approx(phys.max_battery_output_w(scalar), rel=1e-12)
    times = pd.date_range("2025-08-24 08:00", "2025-08-24 17:00", freq="30min", tz="Australia/Darwin")
    sky = sky_at(ClearSkyWeather(), np.full(len(times), -20.0), np.full(len(times), 134.0), times)
    heading = np.linspace(0, 350, len(times))
    np.testing.assert_allclose(array_power_driving(sky, flat, heading), array_power_driving(sky, scalar, heading),
                               rtol=1e-10, atol=1e-9)
    np.testing.assert_allclose(array_power_sun_facing(sky, flat), array_power_sun_facing(sky, scalar), rtol=1e-12)


def test_flat_tables_leave_the_nlp_unchanged(scalar_and_flat):
    """The NLP's residuals at one point are the scalar car's (a coarse grid)."""
    scalar, flat = scalar_and_flat
    res = []
    for car in (scalar, flat):
        p = prepare(load_event(), car, load_route(), settings=PlannerSettings(step_km=20.0))
        tab = build_tables(p.grid, p.calendar, p.weather, car, p.settings)
        ocp = RaceOCP(p.grid, tab, car, p.settings, end_clock_s=p.calendar.total_s,
                      stop_close_clock_s=p.stop_close_clock_s)
        init = InitialState(0.0, 0.9)
        v = np.minimum(p.grid.node_limit_ms, 18.0 + 2.0 * np.sin(np.arange(ocp.n + 1) / 4.0))
        x = ocp.pack(ocp.rollout_speeds(v, init))
        res.append(ocp.evaluate(x, ocp.setup(init))[0])
    np.testing.assert_allclose(res[1], res[0], rtol=1e-9, atol=1e-9)


def test_fits_recover_the_closed_forms_the_tables_were_made_from():
    car = load_vehicle(TABLES_CAR)
    # The motor map was sampled from 12 + 0.4 v + 0.015 v^2 + 0.012 F v + 0.0012 F^2 (4 digits).
    fit = vt.motor_loss_fit(car)
    np.testing.assert_allclose(fit.coeffs, [12.0, 0.4, 0.015, 0.012, 0.0012], rtol=0.03)
    # Tyres picked at 5 bar: c0 + c1 v exactly (0.0027 + 3.2e-5 per km/h).
    v = np.array([5.0, 20.0, 30.0])
    np.testing.assert_allclose(phys.rolling_coefficient(car, v), 0.0027 + 3.2e-5 * 3.6 * v, rtol=1e-12)
    # Halfway between two pressures: the mean of the two rows.
    mid = car.model_copy(update={"body": car.body.model_copy(update={"tyre_pressure_bar": 4.5})})
    assert vt.tyre_coefficients(mid)[0] == pytest.approx(0.5 * (0.0031 + 0.0027))
    # The array table is bilinear: a cell's centre is the mean of its four corners.
    f = vt.array_factor(car)
    corners = f(np.array([20, 20, 30, 30]), np.array([60, 90, 60, 90]))
    assert f(25.0, 75.0) == pytest.approx(corners.mean(), rel=1e-12)
    assert f(25.0, -75.0) == pytest.approx(f(25.0, 75.0))  # a symmetric car, the sun on its left
    # Drag area by yaw: 0.16 (1 + 0.9 sin^2 yaw), even.
    yaw = np.radians([0.0, 12.0, -12.0, 25.0])
    np.testing.assert_allclose(phys.drag_area_m2(car, yaw), 0.16 * (1 + 0.9 * np.sin(yaw) ** 2), rtol=3e-3)
    # The tables are data in the config: dumped and validated again (a study, the flight
    # log's session) it is the same car.
    again = VehicleConfig.model_validate(car.model_dump(mode="json"))
    v, ap, am = np.array([8.0, 20.0]), np.array([0.3, 0.0]), np.array([0.0, -0.5])
    np.testing.assert_array_equal(phys.propulsion_power(v, ap, am, again), phys.propulsion_power(v, ap, am, car))


def _fd_check(fun_np, fun_sx_inputs, x0, rel=1e-6):
    """CasADi's Jacobian of ``fun`` (the SX build of the same NumPy-or-CasADi function)
    against central differences of its NumPy evaluation, at ``x0``."""
    x = ca.SX.sym("x", len(x0))
    f = ca.Function("f", [x], [ca.jacobian(fun_sx_inputs(x), x)])
    jac = np.asarray(f(x0)).ravel()
    h = 1e-6 * np.maximum(np.abs(x0), 1.0)
    fd = np.array([(fun_np(x0 + h * e) - fun_np(x0 - h * e)) / (2 * h[i]) for i, e in enumerate(np.eye(len(x0)))])
    np.testing.assert_allclose(jac, fd, rtol=rel, atol=rel * np.abs(fd).max())


@pytest.mark.parametrize("point", [(12.0, 0.3, -0.0, 3.0, 2.5, 0.6, 800.0), (25.0, 0.0, -0.4, -4.0, -3.0, 0.25, -900.0),
                                   (31.0, 0.1, -0.2, 1.0, 6.0, 0.9, 2500.0)])
def test_tabled_functions_derivatives_match_finite_differences(point):
    """The NLP differentiates the tabled functions (SX); their derivatives are those of
    the NumPy functions the forward simulation runs (one physics)."""
    car = load_vehicle(TABLES_CAR)
    x0 = np.array(point, dtype=float)
    a = car.body.wind_altitude_coefficient

    def power(v, ap, am):
        return phys.propulsion_power(v, ap, am, car, phys.REGEN_CAP_SMOOTHING_W)

    _fd_check(lambda x: power(x[0], x[1], x[2]), lambda x: power(x[0], x[1], x[2]), x0[:3])
    _fd_check(lambda x: phys.grade_and_rolling_accel(0.02, car, x[0]),
              lambda x: phys.grade_and_rolling_accel(0.02, car, x[0]), x0[:1])

    def drag(x, lib):  # the NLP's drag (segment mean at constant speed) with the yaw table
        yaw = phys.yaw_angle_rad(x[0], x[3], x[4], car)
        return phys.aero_drag_coefficient(car, 1.2, yaw) * ((x[0] - a * x[3]) ** 2 + (a * x[4]) ** 2)

    _fd_check(lambda x: drag(x, np), lambda x: drag(x, ca), x0)
    _fd_check(lambda x: phys.battery_internal_power(x[6], car, switch_w=50.0, soc=x[5]),
              lambda x: phys.battery_internal_power(x[6], car, switch_w=50.0, soc=x[5]), x0)


def _windy():
    # A steady south-easterly of 5 m/s: a headwind and a crosswind on the Stuart Highway.
    return SyntheticWeather(wind_uv=lambda lat, lon, t: (-3.5 + 0 * lat, 3.5 + 0 * lat), name="steady south-easterly")


@pytest.fixture(scope="module")
def tables_problem():
    car = load_vehicle(TABLES_CAR)
    return prepare(load_event(), car, load_route(), weather=_windy(), settings=PlannerSettings(step_km=20.0))


def test_nlp_derivatives_with_every_table_match_finite_differences(tables_problem, monkeypatch):
    """The NLP's own Jacobian and Hessian (per-segment blocks) of its constraints with every
    table active, wind across the road included, against central differences."""
    monkeypatch.setenv("CC", "no-such-compiler")  # the SX virtual machine: no compile in the test
    p = tables_problem
    tab = build_tables(p.grid, p.calendar, p.weather, p.vehicle, p.settings)
    assert "crosswind" in tab.outputs
    ocp = RaceOCP(p.grid, tab, p.vehicle, p.settings, end_clock_s=p.calendar.total_s,
                  stop_close_clock_s=p.stop_close_clock_s)
    init = InitialState(0.0, 0.95)
    v = np.minimum(p.grid.node_limit_ms, 18.0 + 3.0 * np.sin(np.arange(ocp.n + 1) / 3.0))
    rng = np.random.default_rng(2)
    x = ocp.pack(ocp.rollout_speeds(v, init)) + 1e-3 * rng.standard_normal(ocp.n_x)
    # Braking on some segments too, so regen (its efficiency by speed and its cap) is seen.
    x[ocp._ix["am"][::3]] = -0.3
    prm = ocp.parameters(ocp.setup(init, camp_step=1.0))
    ocp.build_nlp()
    jac = ocp._opts_cold["jac_g"]
    hess = ocp._opts_cold["hess_lag"]
    g_of = lambda z: np.asarray(jac(z, prm)[0]).ravel()  # noqa: E731
    J = ca.densify(jac(x, prm)[1]).full()
    lam = rng.standard_normal(ocp.n_g)
    H = ca.densify(hess(x, prm, 1.0, lam)).full()
    H = np.triu(H) + np.triu(H, 1).T
    # Columns of every kind of variable (clock, speed, SoC, slacks, controls), drawn at random.
    cols = rng.choice(ocp.n_x, 60, replace=False)
    for i in cols:
        h = 1e-6 * max(abs(x[i]), 1.0)
        e = np.zeros(ocp.n_x)
        e[i] = h
        fd = (g_of(x + e) - g_of(x - e)) / (2 * h)
        np.testing.assert_allclose(J[:, i], fd, atol=2e-5 * max(np.abs(fd).max(), 1.0), rtol=1e-4)
        jl = lambda z: jac(z, prm)[1].sparse().T @ lam  # noqa: E731
        fd_h = (jl(x + e) - jl(x - e)) / (2 * h)
        np.testing.assert_allclose(H[:, i], fd_h, atol=2e-4 * max(np.abs(fd_h).max(), 1.0), rtol=1e-3)


def test_plan_with_every_table_passes_its_check_and_beats_constant_speed(tables_problem, tmp_path):
    """The whole race with every table active under a steady crosswind: the plan's forward
    check (100 m steps, the tables at every step) agrees, and it is faster than the best
    constant speed. And its power balance (--export-power's table) adds up."""
    from strategist.controller.mpc import plan_race
    from strategist.simulator.car import grid_speeds
    from strategist.simulator.forward import power_frame, simulate_profile

    p = tables_problem
    plan = plan_race(p.event, p.vehicle, p.route, p.weather, p.settings)
    assert plan.status == "optimal", plan.message
    fc = plan.forward_check
    assert fc.passed, fc.failures
    assert fc.max_soc_error < 0.02 and abs(fc.clock_error_pct) < 0.5
    assert plan.totals.driving_time_h < plan.baseline.driving_time_h

    fwd = simulate_profile(p.route, p.grid, p.calendar, p.weather, p.vehicle, grid_speeds(plan, p.grid, 0.0, None),
                           start_soc=p.start_soc)
    df = power_frame(fwd, p.calendar)
    # The wheel's four terms add up to the motor's output, and the battery's energy over
    # the drive is the SoC's fall plus what the stops and nights brought in less the spill.
    assert np.allclose(df.wheel_w, df.aero_w + df.rolling_w + df.gravity_w + df.kinetic_w)
    assert np.allclose(df.battery_w, df.motor_w - df.array_w + df.battery_loss_w)
    parked = sum(s.energy_j for s in fwd.stops) + sum(c.energy_j for c in fwd.camps)
    parked -= p.vehicle.body.mass_kg * 0.5 * fwd.speed_ms[0] ** 2 / p.vehicle.motor.efficiency  # the standing start
    drawn = float(np.sum(df.battery_w * df.dt_s))
    assert (fwd.soc[0] - fwd.soc[-1]) * p.vehicle.battery.energy_j == pytest.approx(
        drawn - parked + df.curtailed_j.sum(), rel=1e-6)
    assert (df.motor_loss_w[df.wheel_w > 200] > 0).all() and (df.battery_loss_w > -1e-9).all()


BAD = [
    ("rolling", "speed_kmh,crr\n0,0.005\n60,0.004\n50,0.005\n", "speed_kmh", "increase strictly"),
    ("rolling", "speed_kmh,crr\n0,0.005\n60,nan\n", "crr", "NaN"),
    ("rolling", "speed_furlongs,crr\n0,0.005\n60,0.005\n", "speed_furlongs", "unit"),
    ("rolling", "speed,crr\n0,0.005\n60,0.005\n", "speed", "no unit"),
    ("rolling", "speed_kmh\n0\n60\n", "crr", "missing column"),
    ("regen", "speed_kmh,efficiency\n10,70\n60,80\n", "efficiency", "_pct"),
    ("array", "elevation_deg,rel_azimuth_deg,factor\n0,0,1\n0,180,1\n30,0,1\n", "rel_azimuth_deg", "holes"),
    ("array", "elevation_deg,rel_azimuth_deg,factor\n30,0,1\n30,180,1\n0,0,1\n0,180,1\n", "elevation_deg",
     "decrease"),
    ("motor", "speed_kmh,efficiency\n30,0.9\n60,0.9\n", "force/torque", "missing column"),
    ("battery", "soc,ocv_v,wobble\n0,100,1\n1,120,1\n", "wobble", "unknown column"),
    ("yaw", "yaw_deg,cda_m2\n0,0.16\n5,0.30\n10,0.12\n15,0.31\n20,0.13\n25,0.30\n", "cda_m2", "no smooth"),
]
KEYS = {"rolling": ("body", "rolling_table"), "regen": ("motor", "regen_table"), "array": ("array", "table"),
        "motor": ("motor", "map"), "battery": ("battery", "table"), "yaw": ("body", "yaw_table")}


@pytest.mark.parametrize("kind, text, column, words", BAD)
def test_bad_tables_name_the_file_and_the_column(tmp_path, kind, text, column, words):
    section, key = KEYS[kind]
    extra = {"body": "", "array": "", "battery": "", "motor": ""}
    extra[section] = f'{key} = "bad.csv"'
    with pytest.raises(InputError) as exc:
        _car(tmp_path, files={"bad.csv": text}, **extra)
    assert exc.value.source.endswith("bad.csv") and exc.value.field == column, str(exc.value)
    assert words in str(exc.value)


def test_cli_bad_table_exits_2_and_export_power(tmp_path):
    """Exit 2 and a one-line message naming file and column (no traceback); and
    --export-power writes the power balance per 100 m of the plan."""
    for f in VEHICLES.glob("challenger-4m2*"):
        shutil.copy(f, tmp_path / f.name)
    (tmp_path / "challenger-4m2-regen.csv").write_text("speed_kmh,efficiency\n10,0.7\n10,0.8\n")
    r = subprocess.run([*STRATEGIST, "plan", "--vehicle", str(tmp_path / "challenger-4m2-tables.toml")],
                       capture_output=True, text=True, timeout=300)
    assert r.returncode == 2, r.stderr
    assert "challenger-4m2-regen.csv" in r.stderr and "speed_kmh" in r.stderr and "Traceback" not in r.stderr
    out = tmp_path / "power.csv"
    r = subprocess.run([*STRATEGIST, "plan", "--vehicle", str(tmp_path / "challenger-4m2.toml"), "--step-km", "20",
                        "--quiet", "--export-power", str(out)], capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stderr
    df = pd.read_csv(out)
    assert {"from_km", "speed_kmh", "aero_w", "rolling_w", "gravity_w", "array_w", "motor_loss_w", "battery_loss_w",
            "curtailed_j"} <= set(df.columns)
    assert ((df.to_km - df.from_km) <= 0.1 + 1e-9).all() and df.to_km.iloc[-1] == pytest.approx(3000.0, abs=1.0)
    # The published car's rolling resistance and drag, closed forms (clear sky: no wind;
    # cos(slope) within 0.8 % of 1 on grades up to 12 %).
    car = load_vehicle(tmp_path / "challenger-4m2.toml")
    v = df.speed_kmh / 3.6
    np.testing.assert_allclose(df.rolling_w, 305 * 9.81 * (0.0027 + 3.2e-5 * df.speed_kmh) * v, rtol=8e-3)
    np.testing.assert_allclose(df.aero_w, 0.5 * car.body.air_density_kg_m3 * 0.16 * v**3, rtol=1e-6)
