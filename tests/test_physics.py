"""Physics pieces against closed forms: drag with wind, the battery root, SoC and clock
integration, and the overnight charge the NLP's smoothed impulse delivers."""

from __future__ import annotations

import numpy as np
import pandas as pd
import pytest

from forecast_fixtures import DarkWeather
from strategist.config import PlannerSettings, load_event, load_vehicle
from strategist.model.racetime import RaceCalendar
from strategist.model.route import build_grid, route_from_points
from strategist.model.tables import build_tables
from strategist.model.vehicle import air_density, battery_internal_power, drag_force, grade_and_rolling_accel
from strategist.nlp.ocp import InitialState, RaceOCP
from strategist.simulator.forward import simulate_profile


@pytest.fixture(scope="module")
def car():
    return load_vehicle()




# ---------------------------------------------------------------------------- drag
def test_drag_closed_form_with_tail_and_head_wind(car):
    c = 0.5 * 1.225 * 0.198 * 0.96  # Table 1: 0.5 rho c_D A_f
    v = 20.0
    # eq. 5: v_rel = v - alpha_w w_eff, alpha_w = 0.75; positive w_eff is a tailwind.
    assert drag_force(v, 0.0, car) == pytest.approx(c * 20.0**2, rel=1e-12)
    assert drag_force(v, 4.0, car) == pytest.approx(c * 17.0**2, rel=1e-12)
    assert drag_force(v, -4.0, car) == pytest.approx(c * 23.0**2, rel=1e-12)
    # A tailwind faster than v / alpha_w pushes the car (eq. 4 keeps the sign).
    assert drag_force(v, 40.0, car) == pytest.approx(-c * 10.0**2, rel=1e-12)


def test_air_density_standard_atmosphere():
    assert air_density(15.0, 0.0) == pytest.approx(1.225, rel=2e-3)
    # ~11 % thinner at 1000 m (ISA: 1.112 kg/m3)
    assert air_density(8.5, 1000.0) == pytest.approx(1.112, rel=3e-3)


def test_grade_and_rolling(car):
    g, cr = car.body.gravity_m_s2, car.body.rolling_resistance
    theta = np.arctan(0.05)
    assert grade_and_rolling_accel(0.05, car) == pytest.approx(g * np.sin(theta) + cr * g * np.cos(theta), rel=1e-12)


# ------------------------------------------------------------------------- battery
@pytest.mark.parametrize("p_net", [-3000.0, -500.0, -1.0, 0.0, 1.0, 800.0, 2500.0, 6000.0])
def test_battery_root_solves_the_power_balance(car, p_net):
    bat = car.battery
    r = bat.resistance_discharge_ohm if p_net > 0 else bat.resistance_charge_ohm
    v2 = bat.open_circuit_voltage_v**2
    p_b = float(battery_internal_power(p_net, car))
    # eq. 6: P_b = P_net + R (P_b / V_oc)^2 ...
    assert p_b == pytest.approx(p_net + r * (p_b**2) / v2, abs=1e-9)
    # ... on the branch through the origin: the smaller root of R/V^2 x^2 - x + P = 0.
    roots = np.roots([r / v2, -1.0, p_net]) if p_net != 0 else np.array([0.0])
    assert p_b == pytest.approx(roots[np.argmin(np.abs(roots))].real, abs=1e-6)
    # Losses always cost energy: more drawn than delivered, less stored than supplied.
    assert p_b >= p_net


def test_battery_resistance_switch(car):
    # Same |power|, charging loses more (R_chg = 7.36 ohm > R_dis = 3.04 ohm).
    loss_dis = battery_internal_power(1000.0, car) - 1000.0
    loss_chg = battery_internal_power(-1000.0, car) + 1000.0
    # Closed form of the quadratic's small root: P_b = (1 - sqrt(1 - 4 R P / V^2)) V^2 / (2 R).
    small_root = lambda r, p: (1 - np.sqrt(1 - 4 * r * p / 400.0**2)) * 400.0**2 / (2 * r)  # noqa: E731
    assert loss_dis == pytest.approx(small_root(3.04, 1000.0) - 1000.0, rel=1e-9)
    assert loss_chg == pytest.approx(small_root(7.36, -1000.0) + 1000.0, rel=1e-9)
    assert 19.0 < loss_dis < 20.0 and loss_chg > 2 * loss_dis
    # Beyond V^2 / (4 R_dis) there is no root: the discriminant is clipped, never NaN
    # (the forward simulation limits the car before it gets there).
    p_max = 400.0**2 / (4 * 3.04)
    assert battery_internal_power(p_max, car) == pytest.approx(2 * p_max, rel=1e-12)
    assert battery_internal_power(4e5**2 / 1e5, car) == pytest.approx(2 * 4e5**2 / 1e5, rel=1e-12)


# ------------------------------------------------------------- SoC and clock
@pytest.fixture(scope="module")
def flat_case(car):
    """A straight, level 600 km road in the dark, driven at 20 m/s."""
    lat = np.linspace(-20.0, -25.4, 400)
    route = route_from_points(lat, np.full_like(lat, 133.5), np.full_like(lat, 300.0), name="flat")
    event = load_event().model_copy(update={"control_stops": [], "finish_km": None})
    cal = RaceCalendar.from_event(event)
    grid = build_grid(route, step_m=3000.0, car_max_speed_ms=car.max_speed_ms)
    return route, cal, grid


def test_clock_and_soc_integrate_to_closed_form(car, flat_case):
    route, cal, grid = flat_case
    v = 20.0
    L = route.length_m
    sim = simulate_profile(route, grid, cal, DarkWeather(), car, np.full(len(grid.node_m), v), start_soc=0.95,
                           from_rest=False, step_m=100.0)
    m, g = car.body.mass_kg, car.body.gravity_m_s2
    p = (0.5 * 1.225 * 0.198 * 0.96 * v**2 + m * g * car.body.rolling_resistance) * v
    p_b = float(battery_internal_power(p, car))
    t_drive = L / v
    assert sim.driving_time_s == pytest.approx(t_drive, rel=1e-9)
    # No sun by day or night: the pack pays for every metre (camps add nothing).
    assert sim.soc[-1] == pytest.approx(0.95 - p_b * t_drive / car.battery.energy_j, abs=1e-6)
    assert all(c.energy_j == 0.0 for c in sim.camps)
    # The NLP's own discretisation is exact at constant speed, too.
    tables = build_tables(grid, cal, DarkWeather(), car, PlannerSettings())
    ocp = RaceOCP(grid, tables, car, PlannerSettings(), end_clock_s=cal.total_s)
    roll = ocp.rollout_speeds(np.full(len(grid.node_m), v), InitialState(0.0, 0.95, from_rest=False))
    assert roll.clock_s[-1] == pytest.approx(t_drive, rel=1e-9)
    assert roll.soc[-1] == pytest.approx(sim.soc[-1], abs=1e-6)


def test_standing_start_draws_kinetic_energy(car, flat_case):
    route, cal, grid = flat_case
    v = np.full(len(grid.node_m), 20.0)
    rolling = simulate_profile(route, grid, cal, DarkWeather(), car, v, start_soc=0.95, from_rest=False)
    standing = simulate_profile(route, grid, cal, DarkWeather(), car, v, start_soc=0.95, from_rest=True)
    kinetic = 0.5 * car.body.mass_kg * 20.0**2 / car.motor.efficiency
    assert rolling.soc[-1] - standing.soc[-1] == pytest.approx(kinetic / car.battery.energy_j, rel=1e-6)


# ---------------------------------------------------------------- overnight charge
def test_overnight_impulse_delivers_the_night_energy(default_plan, defaults):
    """The NLP spreads each night's charge over a smoothed impulse (eq. 29-30); summed
    over the segments it must deliver the energy the sun-facing array stores at the camp,
    computed independently at the camp's exact place minute by minute (within 1 %)."""
    from strategist.model.solar import parked_stored_energy
    from strategist.model.weather import ClearSkyWeather

    event, vehicle, route = defaults
    cal = RaceCalendar.from_event(event)
    assert len(default_plan.camps) == 5
    for camp in default_plan.camps:
        night = cal.nights()[camp.day - 1]
        exact = parked_stored_energy(ClearSkyWeather(), vehicle, camp.lat, camp.lon, night.start, night.end,
                                     step_s=60.0)[0]
        assert camp.energy_kwh * 3.6e6 == pytest.approx(exact, rel=0.01)
        # And the SoC the plan reports at the next morning is the evening one plus it.
        assert camp.soc_morning - camp.soc == pytest.approx(exact / vehicle.battery.energy_j, rel=0.01)


def test_night_ramp_telescopes_to_the_full_energy(defaults):
    event, vehicle, route = defaults
    from strategist.model.problem import prepare

    problem = prepare(event, vehicle, route)
    tables = build_tables(problem.grid, problem.calendar, problem.weather, vehicle, problem.settings)
    k = tables.output_index("night")
    for j, T in enumerate(tables.night_clock_s):
        rows = np.arange(0, tables.n_rows, 37)
        before = tables.evaluate(rows, np.full(len(rows), T - 1.0))[:, k]
        after = tables.evaluate(rows, np.full(len(rows), T + tables.night_ramp_s + 700.0))[:, k]
        assert np.allclose(after - before, tables.night_energy_j[rows, j], rtol=1e-3)


def test_calendar_maps_race_clock_to_driving_windows(defaults):
    event, _, _ = defaults
    cal = RaceCalendar.from_event(event)
    assert cal.start == pd.Timestamp("2025-08-24 08:30", tz="Australia/Darwin")
    assert cal.day_lengths_s[0] == 8.5 * 3600 and set(cal.day_lengths_s[1:]) == {9 * 3600}
    t = np.array([0.0, 8.5 * 3600 - 1, 8.5 * 3600, 17.5 * 3600 + 60])
    wall = cal.wall_time(t)
    assert [w.strftime("%d %H:%M:%S") for w in wall] == ["24 08:30:00", "24 16:59:59", "25 08:00:00", "26 08:01:00"]
    assert cal.wall_time(8.5 * 3600, arrival=True)[0].strftime("%d %H:%M") == "24 17:00"
    assert cal.clock_at(pd.Timestamp("2025-08-24 20:00", tz="Australia/Darwin")) == 8.5 * 3600


@pytest.mark.parametrize("unit", ["ns", "us", "s"])
def test_the_sun_is_where_pvlibs_spa_puts_it(unit):
    """strategist.model.solarposition evaluates SPA's time-only series hourly and
    interpolates them: against pvlib's SPA point by point, on random places and times of a
    race (pandas keeps times in any unit: a microsecond index once gave the sun of 1970)."""
    import pvlib

    from strategist.model.solarposition import spa_position

    rng = np.random.default_rng(3)
    n = 4000
    lat, lon = rng.uniform(-35.0, -11.0, n), rng.uniform(129.0, 139.0, n)
    offsets = pd.to_timedelta(np.round(rng.uniform(0, 9 * 86400, n)), unit="s")
    times = pd.DatetimeIndex(pd.Timestamp("2025-10-19", tz="Australia/Darwin") + offsets).as_unit(unit)
    ours, theirs = spa_position(lat, lon, times), pvlib.solarposition.spa_python(times, lat, lon)
    np.testing.assert_allclose(ours["apparent_zenith"], theirs["apparent_zenith"], atol=1e-3)
    np.testing.assert_allclose(ours["zenith"], theirs["zenith"], atol=1e-3)
    up = theirs["zenith"].to_numpy() < 89.0
    daz = np.abs(ours["azimuth"].to_numpy() - theirs["azimuth"].to_numpy())
    assert np.max(np.minimum(daz, 360.0 - daz)[up]) < 0.01


def test_pvlibs_maps_read_in_blocks_give_pvlibs_own_values():
    """strategist.iotools.pvlib_maps reads the altitude and turbidity maps a block at a
    time: the same values as pvlib's point-by-point lookups, at random places on every
    continent and at the map's edges (the poles, the antimeridian)."""
    import pvlib

    from strategist.iotools.pvlib_maps import altitude_m, linke_turbidity_days

    rng = np.random.default_rng(11)
    lat = np.concatenate([rng.uniform(-90.0, 90.0, 60), [90.0, -90.0, 0.0, -12.46, 0.04]])
    lon = np.concatenate([rng.uniform(-180.0, 180.0, 60), [180.0, -180.0, 179.99, 130.84, -179.96]])
    expected = [pvlib.location.lookup_altitude(la, lo) for la, lo in zip(lat, lon)]
    np.testing.assert_array_equal(altitude_m(lat, lon), expected)
    days = pd.date_range("2001-01-01", periods=366, freq="1D", tz="UTC")
    ours = linke_turbidity_days(lat[:25], lon[:25])
    for k in range(25):
        theirs = pvlib.clearsky.lookup_linke_turbidity(days, lat[k], lon[k]).to_numpy()
        np.testing.assert_allclose(ours[k], theirs, rtol=0, atol=1e-12)
    with pytest.raises(ValueError, match="latitude"):
        altitude_m([91.0], [0.0])


def test_a_forward_run_stores_at_its_stops_and_camps_what_each_span_alone_would():
    """The forward run evaluates every camp's and control stop's parked charge in one
    sky (solar.parked_stored_energy_spans): each span's energy is the one-span
    function's, for places and intervals of all kinds (a night, a stop into the
    evening, a span with no sun at all)."""
    from strategist.model.solar import parked_stored_energy, parked_stored_energy_spans
    from strategist.model.weather import ClearSkyWeather

    vehicle = load_vehicle()
    tz = "Australia/Darwin"
    spans = [(-12.5, 130.9, pd.Timestamp("2025-08-24 17:00", tz=tz), pd.Timestamp("2025-08-25 08:00", tz=tz)),
             (-23.7, 133.9, pd.Timestamp("2025-08-26 16:40", tz=tz), pd.Timestamp("2025-08-26 17:10", tz=tz)),
             (-30.0, 135.0, pd.Timestamp("2025-08-27 23:00", tz=tz), pd.Timestamp("2025-08-28 02:00", tz=tz)),
             (-34.9, 138.6, pd.Timestamp("2025-10-20 11:00", tz="UTC"), pd.Timestamp("2025-10-20 11:30", tz="UTC"))]
    weather = ClearSkyWeather()
    together = parked_stored_energy_spans(weather, vehicle, [s[0] for s in spans], [s[1] for s in spans],
                                          [s[2] for s in spans], [s[3] for s in spans], step_s=60.0)
    alone = [float(parked_stored_energy(weather, vehicle, la, lo, t0, t1, step_s=60.0)[0]) for la, lo, t0, t1 in spans]
    np.testing.assert_allclose(together, alone, rtol=1e-9, atol=1e-6)
    assert together[0] > 1e6 and together[1] > 0 and together[2] == 0.0
