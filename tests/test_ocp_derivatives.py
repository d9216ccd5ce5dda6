"""The NLP's hand-assembled derivatives (per-segment blocks, tables by value, slope and
curvature) against CasADi's AD of the constraints themselves, and the compiled segment
functions against CasADi's virtual machine."""

from __future__ import annotations

import shutil

import casadi as ca
import numpy as np
import pytest

from strategist.config import PlannerSettings, load_event, load_vehicle
from strategist.model.problem import prepare
from strategist.model.route import load_route
from strategist.model.tables import build_tables
from strategist.nlp.ocp import InitialState, RaceOCP


@pytest.fixture(scope="module")
def problem():
    return prepare(load_event(), load_vehicle(), load_route(), settings=PlannerSettings(step_km=20.0))


@pytest.fixture(scope="module")
def tables(problem):
    return build_tables(problem.grid, problem.calendar, problem.weather, problem.vehicle, problem.settings)


def _ocp(problem, tables):
    """The NLP built now (its CasADi side is otherwise built on the first solve), so the
    compiler setting of the moment is the one it is built with."""
    ocp = RaceOCP(problem.grid, tables, problem.vehicle, problem.settings, end_clock_s=problem.calendar.total_s,
                  stop_close_clock_s=problem.stop_close_clock_s)
    ocp.build_nlp()
    return ocp


def _point(ocp, problem, initial):
    """A plan-like point: a wavy speed profile's rollout, slacks and controls nudged."""
    rng = np.random.default_rng(1)
    v = np.minimum(problem.grid.node_limit_ms, 17.0 + 3.0 * np.sin(np.arange(ocp.n + 1) / 5.0))
    x = ocp.pack(ocp.rollout_speeds(v, initial))
    return x + 1e-3 * rng.standard_normal(ocp.n_x), rng.standard_normal(ocp.n_g)


@pytest.mark.parametrize("initial", [InitialState(0.0, 0.95), InitialState(60000.0, 0.6, node=40, from_rest=False)])
def test_derivatives_match_automatic_differentiation(problem, tables, initial, monkeypatch):
    monkeypatch.setenv("CC", "no-such-compiler")  # SX functions, which CasADi can differentiate
    ocp = _ocp(problem, tables)
    x, lam = _point(ocp, problem, initial)
    p = ocp.parameters(ocp.setup(initial, camp_step=1.0))
    nlp = ocp._nlp
    g_ad = ca.Function("g", [nlp["x"], nlp["p"]], [nlp["g"], ca.jacobian(nlp["g"], nlp["x"])])
    h_ad = ca.Function("h", [nlp["x"], nlp["p"]], [ca.triu(ca.hessian(ca.dot(lam, nlp["g"]), nlp["x"])[0])])
    g_ref, j_ref = (ca.densify(a).full() for a in g_ad(x, p))
    g_new, j_new = (ca.densify(a).full() for a in ocp._opts_cold["jac_g"](x, p))
    h_ref = ca.densify(h_ad(x, p)).full()
    h_new = ca.densify(ocp._opts_cold["hess_lag"](x, p, 1.0, lam)).full()
    assert np.array_equal(g_new, g_ref)
    assert np.abs(j_new - j_ref).max() <= 1e-10 * np.abs(j_ref).max()
    assert np.abs(h_new - h_ref).max() <= 1e-10 * np.abs(h_ref).max()


@pytest.mark.skipif(shutil.which("cc") is None, reason="no C compiler")
def test_compiled_segments_match_the_virtual_machine(problem, tables, monkeypatch, tmp_path):
    initial = InitialState(0.0, 0.95)
    monkeypatch.setenv("STRATEGIST_CACHE", str(tmp_path))
    fast = _ocp(problem, tables)
    assert any(tmp_path.glob("race_segment_*.so"))
    monkeypatch.setenv("CC", "no-such-compiler")
    slow = _ocp(problem, tables)
    x, lam = _point(fast, problem, initial)
    p = fast.parameters(fast.setup(initial))
    for name, args in (("jac_g", (x, p)), ("hess_lag", (x, p, 1.0, lam))):
        a, b = fast._opts_cold[name](*args), slow._opts_cold[name](*args)
        for u, w in zip(a if isinstance(a, (list, tuple)) else [a], b if isinstance(b, (list, tuple)) else [b]):
            u, w = ca.densify(u).full(), ca.densify(w).full()
            assert np.abs(u - w).max() <= 1e-12 * max(np.abs(w).max(), 1.0)
