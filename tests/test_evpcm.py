"""The second seed (Wang & Cassandras, EVPCM): range and travel-time problems (issue 3).

References are independent of the code under test: the paper's printed figures, its
closed forms (21), (40), (43), (47), SciPy quadrature of eq. 2, brute-force searches
written here, finer grids, and the forward simulation of every control (DOP853). Where a
verified computation disagrees with the print, the test says so and shows the evidence.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.integrate import quad
from scipy.optimize import brentq

from strategist.errors import InfeasibleError, InputError
from strategist.evpcm import (
    FORWARD_TOLERANCE,
    battery_power_w,
    closed_form_check,
    forward_simulate,
    interval_step,
    load_evpcm_vehicle,
    range_at_cruise_speed,
    solve_range,
    solve_time,
)

# Figures printed in the paper (sections III.C, III.D, IV.D; Fig. 3).
PAPER_RANGE_X_M = 387.4078
PAPER_RANGE_T_S = 406.7113
PAPER_RAMP_ACCEL = 0.0588  # "starts with a small value (0.0588 m/s2)", ends at -0.0588
PAPER_PEAK_SPEED = 1.0338
PAPER_FIG3_VCR = 1.011  # "(1.011, 387.3) is clearly the summit of the curve"
PAPER_FIG3_X = 387.3
PAPER_TIME_T_S = 72.1000  # "(42) is the optimal control in this case, under which T* = 72.1000 s"
S_M, E0_TIME, VMAX = 2000.0, 1e8, 28.0


@pytest.fixture(scope="module")
def car():
    return load_evpcm_vehicle()


def eq2(a, v, m=350.0, k=1.26, g=9.8, mu=0.006, r=0.16, ka_phi=1.05, n=1.0, radius=0.23):
    """Eq. 2 written out from Table II, independently of the package."""
    K = ka_phi * n / radius
    f = m * a + k * v**2 + m * g * mu
    return r / K**2 * f**2 + v * f


def quad_energy(accel, t0, t1, v0=0.0, speed=None):
    """int P dt for a(t) on [t0, t1] from speed v0 (or along ``speed(t)``), by SciPy
    quadrature."""
    if speed is None:
        speed = lambda t: v0 + quad(accel, t0, t)[0]  # noqa: E731
    return quad(lambda t: eq2(accel(t), speed(t)), t0, t1, epsabs=0, epsrel=1e-12, limit=200)[0]


# ------------------------------------------------------------------------------ model
def test_table_ii_is_the_default_vehicle(car):
    assert car.body.mass_kg == 350.0 and car.a_min == -15.0 and car.a_max == 20.0
    assert car.motor_constant_n_per_a == pytest.approx(1.05 / 0.23, rel=1e-15)
    assert car.loss_coefficient_w_per_n2 == pytest.approx(0.16 / (1.05 / 0.23) ** 2, rel=1e-15)
    assert car.rolling_force_n == pytest.approx(350 * 9.8 * 0.006, rel=1e-15)
    assert car.battery.initial_energy_j == 1e4


def test_power_is_eq_2(car):
    rng = np.random.default_rng(3)
    a, v = rng.uniform(-15, 20, 50), rng.uniform(0, 150, 50)
    assert np.allclose(battery_power_w(a, v, car), eq2(a, v), rtol=1e-13, atol=1e-9)


@pytest.mark.parametrize("x0, v0, a0, a1, h", [(0.0, 0.0, 0.0588, 0.0, 41.9), (12.0, 1.02, 0.0, -0.05, 41.9),
                                               (0.0, 0.0, 20.0, 20.0, 6.8), (100.0, 136.7, -15.0, -15.0, 1.95),
                                               (5.0, 3.0, -2.0, 7.0, 3.3)])
def test_interval_step_is_exact(car, x0, v0, a0, a1, h):
    """Distance, speed and energy of the exact step against SciPy quadrature of eq. 2."""
    accel = lambda t: a0 + (a1 - a0) * t / h  # noqa: E731
    x1, v1, used = interval_step(x0, v0, a0, a1, h, car)
    assert v1 == pytest.approx(v0 + quad(accel, 0, h)[0], rel=1e-13, abs=1e-12)
    speed = lambda t: v0 + quad(accel, 0, t)[0]  # noqa: E731
    assert x1 == pytest.approx(x0 + quad(speed, 0, h, epsrel=1e-13)[0], rel=1e-12)
    assert used == pytest.approx(quad_energy(accel, 0.0, h, v0), rel=1e-11)


def test_energy_bernstein_coefficients_bound_the_energy_left(car):
    """The polynomial e(s) lies in the hull of its Bernstein coefficients: the bound the
    NLPs put on e inside an interval is safe."""
    rng = np.random.default_rng(7)
    for _ in range(20):
        v0, a0, a1, h = rng.uniform(0, 60), rng.uniform(-15, 20), rng.uniform(-15, 20), rng.uniform(0.1, 5)
        _, _, used, bern = interval_step(0.0, v0, a0, a1, h, car, energy_bernstein=True)
        s = np.linspace(0, 1, 401)
        left = np.array([-interval_step(0.0, v0, a0, a0 + (a1 - a0) * q, q * h, car)[2] for q in s])
        assert bern[0] == 0.0 and bern[-1] == pytest.approx(-used, rel=1e-12)
        tol = 1e-9 * max(abs(used), 1.0)
        assert left.min() >= min(bern) - tol and left.max() <= max(bern) + tol


def test_config_errors_name_file_and_field(tmp_path):
    bad = tmp_path / "car.toml"
    bad.write_text('name = "x"\n[body]\nmass_kg = -1\nrolling_resistance = 0.006\nair_resistance_kg_m = 1.26\n'
                   '[motor]\narmature_constant_v_s = 1.05\ncoil_resistance_ohm = 0.16\ntire_radius_m = 0.23\n'
                   '[limits]\nmin_acceleration_m_s2 = -15\nmax_acceleration_m_s2 = 20\nmax_speed = 3\n')
    with pytest.raises(InputError) as err:
        load_evpcm_vehicle(bad)
    assert str(bad) in str(err.value) and "body.mass_kg" in str(err.value) and "limits.max_speed" in str(err.value)
    with pytest.raises(InputError, match="file not found"):
        load_evpcm_vehicle(tmp_path / "missing.toml")


@pytest.mark.parametrize("e0", [-1.0, 0.0, float("nan"), float("inf"), 10.0, 1e12])
def test_energy_outside_the_supported_range_is_refused(car, e0):
    with pytest.raises(InputError, match="e0_j"):
        solve_range(car, e0, "parametric")


def test_bad_time_inputs_are_refused(car):
    with pytest.raises(InputError, match="vmax_ms"):
        solve_time(car, 100.0, 1e6, -3.0, "closed-form")
    with pytest.raises(InputError, match="distance_m"):
        solve_time(car, float("nan"), 1e6, None, "closed-form")
    with pytest.raises(InputError, match="method"):
        solve_time(car, 100.0, 1e6, None, "shooting")


# ------------------------------------------------------------------------------ range
@pytest.fixture(scope="module")
def range_ocp(car):
    return solve_range(car, 1e4, "ocp")


@pytest.fixture(scope="module")
def range_par(car):
    return solve_range(car, 1e4, "parametric")


def test_range_optimum_matches_the_paper(range_ocp):
    assert range_ocp.status == "optimal"
    assert range_ocp.distance_m == pytest.approx(PAPER_RANGE_X_M, rel=5e-4)
    assert range_ocp.final_time_s == pytest.approx(PAPER_RANGE_T_S, rel=1e-3)
    assert range_ocp.final_speed_ms == pytest.approx(0.0, abs=1e-9)
    assert range_ocp.final_energy_j == pytest.approx(0.0, abs=1e-6)


def test_range_parametric_is_slightly_below(range_ocp, range_par):
    gap = (range_ocp.distance_m - range_par.distance_m) / range_ocp.distance_m
    assert 0.0 < gap < 1e-3
    d = range_par.details  # eq. 21 in closed form, from the parametric unknowns
    assert range_par.distance_m == pytest.approx(d["A_m_s2"] / 6 * (3 * d["t1_s"] * d["t2_s"] + d["t1_s"] ** 2),
                                                 rel=1e-12)
    assert range_par.final_energy_j == pytest.approx(0.0, abs=1e-6)  # eq. 22


def test_range_control_structure(car, range_ocp):
    """Small symmetric ramps (+-0.0588 m/s2, eq. 19's shape) around a long constant-speed
    arc at the speed of least energy per metre (found here by brute force)."""
    c, T = range_ocp.control, range_ocp.final_time_s
    t = np.linspace(0, T, 4001)
    a = c(t)
    assert a[0] == pytest.approx(PAPER_RAMP_ACCEL, rel=5e-3)
    assert a[-1] == pytest.approx(-PAPER_RAMP_ACCEL, rel=5e-3)
    assert np.max(np.abs(a + c(T - t))) < 0.01 * a[0]  # a(t) = -a(T - t)
    middle = (t > 0.25 * T) & (t < 0.75 * T)
    assert np.max(np.abs(a[middle])) < 0.01 * a[0]
    assert np.all(np.diff(a[t < 0.1 * T]) <= 1e-9)  # the ramp decreases to zero
    v = np.linspace(0.5, 1.5, 200001)
    v_turnpike = v[np.argmin(eq2(0.0, v) / v)]
    assert range_ocp.cruise_speed_ms == pytest.approx(v_turnpike, abs=2e-5)
    assert range_ocp.peak_speed_ms == pytest.approx(PAPER_PEAK_SPEED, rel=5e-4)


@pytest.mark.parametrize("which", ["range_ocp", "range_par"])
def test_range_solutions_survive_forward_simulation(request, which):
    sol = request.getfixturevalue(which)
    f = sol.forward
    assert abs(f.final_distance_m - sol.distance_m) < 1e-8 * sol.distance_m
    assert abs(f.final_speed_ms) < 1e-9
    assert abs(f.final_energy_j) < 1e-8 * sol.e0_j and f.min_energy_j > -1e-8 * sol.e0_j
    assert f.min_speed_ms > -1e-9


def test_range_grid_refinement(car, range_ocp):
    r = range_ocp.refinement
    assert r["refined_objective"] >= r["objective"] * (1 - 1e-9)  # nested grids: never worse
    assert abs(r["relative_change"]) < 1e-6
    from strategist.evpcm._ocp import solve_range_ocp

    other = solve_range_ocp(car, 1e4, intervals=(40, 60, 40))  # another grid, not nested with the first
    assert other.distance_m == pytest.approx(range_ocp.distance_m, rel=1e-7)
    assert other.final_time_s == pytest.approx(range_ocp.final_time_s, rel=1e-4)


@pytest.mark.parametrize("e0", [1e3, 5e3, 4e4])
def test_table_iii_parametric_close_below_optimum(car, e0):
    """Table III (its other columns are withheld): the parametric range is below the
    optimum and within 0.1 % of it; both drive their controls forward."""
    ocp, par = solve_range(car, e0, "ocp"), solve_range(car, e0, "parametric")
    assert ocp.status == par.status == "optimal"
    assert 0.0 < (ocp.distance_m - par.distance_m) / ocp.distance_m < 1e-3


def test_fig3_summit_is_not_at_1011(car, range_par):
    """The print puts the summit of Fig. 3 at v_cr = 1.011 m/s. Our parametric optimum
    cruises at 1.0209 m/s, and a brute-force scan written here (SciPy quadrature of eq. 2,
    eq. 21 for the distance, t1 on a grid) agrees: 1.011 m/s is 0.006 m short of it.
    Both give 387.3 m, the printed ordinate."""
    e0 = 1e4

    def best_range(v_cr):
        t1 = np.linspace(30.0, 55.0, 501)
        A = 2 * v_cr / t1
        # eq. 19-20: ramp up a = A (t1 - t) / t1, ramp down a = -A s / t1 (s = t - t2).
        ramp = np.array([quad_energy(lambda t, A=A_, t1=t1_: A * (t1 - t) / t1, 0, t1_,
                                     speed=lambda t, A=A_, t1=t1_: A * t - A * t * t / (2 * t1))
                         + quad_energy(lambda s, A=A_, t1=t1_: -A * s / t1, 0, t1_,
                                       speed=lambda s, A=A_, t1=t1_: v_cr - A * s * s / (2 * t1))
                         for A_, t1_ in zip(A, t1)])
        t2 = t1 + (e0 - ramp) / eq2(0.0, v_cr)
        return np.max(A / 6 * (3 * t1 * t2 + t1**2))

    assert best_range(PAPER_FIG3_VCR) == pytest.approx(range_at_cruise_speed(car, e0, PAPER_FIG3_VCR)[0], abs=1e-3)
    assert range_par.cruise_speed_ms == pytest.approx(1.0209, abs=5e-4)
    assert range_par.distance_m - best_range(PAPER_FIG3_VCR) > 4e-3
    assert best_range(range_par.cruise_speed_ms) == pytest.approx(range_par.distance_m, abs=1e-3)
    assert round(range_par.distance_m, 1) == round(best_range(PAPER_FIG3_VCR), 1) == PAPER_FIG3_X


# ------------------------------------------------------------------------------- time
@pytest.fixture(scope="module")
def time_vmax(car):
    return solve_time(car, S_M, E0_TIME, VMAX, "ocp")


@pytest.fixture(scope="module")
def time_relaxed(car):
    return solve_time(car, S_M, E0_TIME, None, "ocp")


@pytest.fixture(scope="module")
def time_relaxed_par(car):
    return solve_time(car, S_M, E0_TIME, None, "parametric")


def test_policy_42_applies_and_is_optimal(car, time_vmax):
    chk = closed_form_check(car, S_M, E0_TIME, VMAX)
    t43 = S_M / VMAX + VMAX / (2 * car.a_max)
    assert chk.policy == "42" and chk.applies
    assert chk.final_time_s == pytest.approx(t43, rel=1e-14)
    used = quad_energy(lambda t: car.a_max, 0, VMAX / car.a_max) + eq2(0.0, VMAX) * (t43 - VMAX / car.a_max)
    assert chk.final_energy_j == pytest.approx(E0_TIME - used, rel=1e-10)  # e(T) [withheld]: about 9.672e7 J
    assert time_vmax.status == "optimal"
    assert time_vmax.final_time_s == pytest.approx(t43, rel=1e-6)
    c = time_vmax.control
    assert np.allclose(c(np.linspace(0.0, 1.39, 50)), car.a_max, rtol=1e-5)
    assert np.allclose(c(np.linspace(1.41, t43 - 0.01, 500)), 0.0, atol=1e-4)
    par = solve_time(car, S_M, E0_TIME, VMAX, "parametric")
    assert par.final_time_s == pytest.approx(t43, rel=1e-12)
    assert par.details["t1_s"] == pytest.approx(1.4, rel=1e-12)


def test_paper_prints_72_1000_but_policy_42_takes_72_1286(car):
    """T* = 72.1 s as the issue says, but not the printed 72.1000: by eq. 43 (and the OCP
    above) T* = 2000/28 + 28/40 = 72.1286 s; at 72.1000 s policy (42) has covered only
    1999.2 m of the 2000 m (forward simulation and eq. 25-26 agree)."""
    t43 = S_M / VMAX + VMAX / (2 * car.a_max)
    assert round(t43, 1) == round(PAPER_TIME_T_S, 1)
    assert t43 - PAPER_TIME_T_S == pytest.approx(0.02857, abs=1e-5)
    short = closed_form_check(car, S_M, E0_TIME, VMAX).control
    from strategist.evpcm import PiecewiseLinearControl

    cut = PiecewiseLinearControl(np.array([0.0, 1.4, PAPER_TIME_T_S]), short.a_start, short.a_end)
    x_print = forward_simulate(cut, car, E0_TIME).final_distance_m
    assert x_print == pytest.approx(car.a_max * 1.4**2 / 2 + VMAX * (PAPER_TIME_T_S - 1.4), rel=1e-10)
    assert S_M - x_print == pytest.approx(0.8, abs=1e-3)


def test_relaxed_time_optimum_has_the_five_parts(car, time_relaxed):
    """Fig. 4: full a_max, a smooth descent through 0, full a_min to the end; top speed
    of several hundred km/h; the battery empty at T."""
    sol = time_relaxed
    T, c = sol.final_time_s, sol.control
    assert sol.status == "optimal"
    assert T > math.sqrt(2 * S_M / car.a_max)  # slower than (40): the energy binds
    assert abs(sol.forward.final_energy_j) < 1e-6 * E0_TIME
    t = np.linspace(0, T, 3001)
    a = c(t)
    assert np.all(a[t < 0.3 * T] == pytest.approx(car.a_max, rel=1e-6))
    assert np.all(a[t > 0.95 * T] == pytest.approx(car.a_min, rel=1e-6))
    assert np.all(np.diff(a) <= 1e-4)  # one descent from a_max to a_min (bounds held to IPOPT's 1e-7)...
    signs = np.sign(a[np.abs(a) > 1e-3])
    assert np.count_nonzero(np.diff(signs)) == 1  # ... through zero once
    assert 200.0 < 3.6 * sol.peak_speed_ms < 1000.0
    assert sol.final_speed_ms < sol.peak_speed_ms - 20.0


def test_relaxed_parametric_brakes_at_the_end(car, time_relaxed, time_relaxed_par):
    """The print says the parametric solution without v_max has T* = t2* (no a_min
    phase). Its optimum does brake: t2 is about 2 s before T, and it is 0.7 % faster than
    the best control (45) without braking, computed here by a root search on eq. 47 and
    SciPy quadrature. Both are feasible (forward simulation: x(T) = S, e(T) = 0)."""
    par = time_relaxed_par
    assert par.details["T_s"] - par.details["t2_s"] > 1.0
    a_max = car.a_max

    def used_without_braking(v_c):
        t1 = v_c / a_max
        T = S_M / v_c + t1 / 2  # eq. 47 with t2 = T
        return quad_energy(lambda t: a_max, 0, t1) + eq2(0.0, v_c) * (T - t1)

    v_c = brentq(lambda v: used_without_braking(v) - E0_TIME, 50.0, 280.0, xtol=1e-12)
    t_no_brake = S_M / v_c + v_c / (2 * a_max)
    assert par.final_time_s < t_no_brake * (1 - 5e-3)
    assert time_relaxed.final_time_s < par.final_time_s < time_relaxed.final_time_s * (1 + 1e-3)
    assert par.forward.final_distance_m == pytest.approx(S_M, rel=1e-9)
    assert abs(par.forward.final_energy_j) < 1e-6 * E0_TIME


def test_small_energy_cruises_below_vmax_but_45_is_not_optimal(car):
    """Fig. 7: with less energy (E0 = 1e6 J; the paper does not say which) the cruise of
    (45) stays below v_max. The optimal control is different: no full-power start, and
    it is much faster than (45)."""
    par = solve_time(car, S_M, 1e6, VMAX, "parametric")
    ocp = solve_time(car, S_M, 1e6, VMAX, "ocp")
    assert par.status == ocp.status == "optimal"
    assert par.cruise_speed_ms < VMAX and par.details["t2_s"] == pytest.approx(par.final_time_s, rel=1e-6)
    assert ocp.final_time_s < 0.95 * par.final_time_s
    assert ocp.control(0.0) < 0.5 * car.a_max and ocp.peak_speed_ms < VMAX
    assert ocp.forward.min_energy_j > -FORWARD_TOLERANCE * 1e6  # e >= 0 all along, regeneration included


@pytest.mark.parametrize("which", ["time_vmax", "time_relaxed", "time_relaxed_par"])
def test_time_solutions_survive_forward_simulation_and_refinement(request, which):
    sol = request.getfixturevalue(which)
    f = sol.forward
    assert f.final_distance_m == pytest.approx(S_M, rel=1e-9)
    assert f.final_energy_j == pytest.approx(sol.final_energy_j, abs=1e-9 * sol.e0_j)
    assert f.min_energy_j > -1e-9 * sol.e0_j and f.min_speed_ms > -1e-9
    if sol.vmax_ms is not None:
        assert f.max_speed_ms <= sol.vmax_ms * (1 + 1e-9)
    if sol.refinement is not None:
        r = sol.refinement
        assert r["refined_objective"] <= r["objective"] * (1 + 1e-8)  # nested grids
        assert abs(r["relative_change"]) < 1e-5


def test_closed_form_check_says_when_it_applies(car):
    short = closed_form_check(car, 10.0, 1e6, VMAX)  # a_max T* = 20 m/s < v_max: policy (38)
    assert short.policy == "38" and short.applies
    assert short.final_time_s == pytest.approx(math.sqrt(2 * 10.0 / car.a_max), rel=1e-14)
    poor = closed_form_check(car, 10.0, 1e4, VMAX)
    assert poor.policy == "38" and not poor.applies and poor.final_energy_j < 0
    with pytest.raises(InputError, match="method"):
        solve_time(car, 10.0, 1e4, VMAX, "closed-form")
    ocp = solve_time(car, 10.0, 1e6, VMAX, "ocp")
    assert ocp.final_time_s == pytest.approx(short.final_time_s, rel=1e-6)


def test_infeasible_distances(car):
    with pytest.raises(InfeasibleError, match="range"):
        solve_time(car, 400.0, 1e4, None, "ocp")  # the range on 1e4 J is 387.4 m
    with pytest.raises(InfeasibleError, match=r"\(45\)"):
        solve_time(car, 300.0, 1e4, None, "parametric")  # a_max costs too much copper
    sol = solve_time(car, 300.0, 1e4, None, "ocp")  # ... but the OCP gets there
    assert sol.status == "optimal" and sol.forward.final_distance_m == pytest.approx(300.0, rel=1e-9)
