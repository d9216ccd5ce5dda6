"""A new forecast without a new NLP: the tables are data its lookups hold.

The same NLP given another forecast's tables (``RaceOCP.set_tables``) must solve exactly
as an NLP built on that forecast from scratch, with no IPOPT instance rebuilt; tables
of another shape (a forecast with wind adds outputs) are refused and the strategist
builds a new NLP for them. The lookups themselves read what the tables' own spline
gives (:meth:`EnvironmentTables.evaluate`)."""

from __future__ import annotations

import numpy as np
import pandas as pd
import pytest
from scipy.interpolate import BSpline

from strategist.config import PlannerSettings, load_event, load_vehicle
from strategist.controller.mpc import Strategist
from strategist.model.problem import prepare
from strategist.model.route import load_route
from strategist.model.tables import build_tables
from strategist.model.weather import ClearSkyWeather, ScaledWeather
from strategist.nlp.ocp import InitialState, RaceOCP


class _Breezy(ClearSkyWeather):
    """Clear sky with a steady 4 m/s southerly: tables with wind columns."""

    name = "clear sky, 4 m/s from the south"

    def wind(self, latitude, longitude, times: pd.DatetimeIndex):
        n = len(times)
        return np.full(n, 4.0), np.full(n, 180.0)


SETTINGS = PlannerSettings(step_km=20.0, risk_confidence=0.0)


@pytest.fixture(scope="module")
def problem():
    return prepare(load_event(), load_vehicle(), load_route(), settings=SETTINGS)


def _ocp(p, tables):
    return RaceOCP(p.grid, tables, p.vehicle, p.settings, end_clock_s=p.calendar.total_s,
                   stop_close_clock_s=p.stop_close_clock_s)


def test_new_tables_on_the_same_nlp_solve_as_a_new_nlp(problem):
    p = problem
    clear = build_tables(p.grid, p.calendar, p.weather, p.vehicle, p.settings)
    dim = build_tables(p.grid, p.calendar, ScaledWeather(p.weather, 0.8), p.vehicle, p.settings)
    start = InitialState(0.0, p.event.start_soc)
    ocp = _ocp(p, clear)
    first = ocp.solve_race(start)
    solver = ocp._solver
    assert ocp.set_tables(dim)
    again = ocp.solve_race(start)
    assert ocp._solver is solver  # nothing rebuilt
    fresh = _ocp(p, dim).solve_race(start)
    assert again.status == fresh.status == first.status == "optimal"
    assert again.iterations == fresh.iterations
    np.testing.assert_allclose(again.x, fresh.x, rtol=0, atol=1e-9)
    # And it is another plan: 20 % less sun is slower.
    assert again.rollout.clock_s[-1] > first.rollout.clock_s[-1] + 3600.0


def test_lookups_read_the_tables_own_spline(problem):
    p = problem
    tables = build_tables(p.grid, p.calendar, ScaledWeather(p.weather, 0.9), p.vehicle, p.settings)
    ocp = _ocp(p, tables)
    ocp.build_nlp()
    rng = np.random.default_rng(3)
    rows = ocp._lookups[0]._rows
    clocks = rng.uniform(tables.clock_knots_s[0], tables.clock_knots_s[-1], len(rows))
    clocks[:3], clocks[3:6] = tables.clock_knots_s[0], tables.clock_knots_s[-1]  # the span's ends
    clocks[6:9] = tables.clock_knots_s[[10, 200, 400]]  # on knots
    u = rows * tables.span_s + clocks
    for order in range(3):
        got = np.asarray(ocp._lookups[order](clocks[None, :])).T
        # SciPy's own evaluation of the same spline (and its derivative): another algorithm.
        want = BSpline(tables.spline_knots, tables.spline_coeffs, 3, extrapolate=False).derivative(order)(u) \
            if order else BSpline(tables.spline_knots, tables.spline_coeffs, 3, extrapolate=False)(u)
        np.testing.assert_allclose(got, want, rtol=1e-12, atol=1e-12 * np.abs(want).max())
    # The first derivative against a central difference of the values.
    h = 0.01  # s: the night columns ramp over two minutes
    slope = np.asarray(ocp._lookups[1](clocks[None, :])).T
    inner = slice(9, None)
    diff = (tables.evaluate(rows, clocks + h) - tables.evaluate(rows, clocks - h)) / (2 * h)
    np.testing.assert_allclose(slope[inner], diff[inner], rtol=1e-5, atol=1e-6 * np.abs(diff).max())


def test_tables_of_another_shape_are_refused_and_the_strategist_builds_anew(problem):
    p = problem
    clear = build_tables(p.grid, p.calendar, p.weather, p.vehicle, p.settings)
    breezy = build_tables(p.grid, p.calendar, _Breezy(), p.vehicle, p.settings)
    assert "wind" in breezy.outputs and "wind" not in clear.outputs
    ocp = _ocp(p, clear)
    assert not ocp.set_tables(breezy)
    assert ocp.tables is clear  # untouched

    st = Strategist(load_event(), load_vehicle(), load_route(), settings=SETTINGS)
    st.replan()
    same_shape = st.nlp
    st.set_weather(ScaledWeather(p.weather, 0.9))
    res = st.replan()
    assert st.nlp is same_shape and res.rebuilt  # new tables, same NLP
    st.set_weather(_Breezy())
    res = st.replan()
    assert st.nlp is not same_shape and "wind" in st.nlp.tables.outputs
    assert res.plan.status == "optimal"
