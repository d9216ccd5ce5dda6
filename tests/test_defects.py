"""Regression tests for defects without a better home in the other test files."""

from __future__ import annotations

import datetime as dt
from types import SimpleNamespace

import pytest

from strategist.nlp.ocp import InitialState


def test_the_baseline_is_searched_again_for_a_new_forecast_or_start_soc(defaults, monkeypatch):
    import strategist.controller.mpc as mpc
    from strategist.model.weather import ClearSkyWeather

    searched = []

    def fake_search(route, grid, calendar, weather, vehicle, *, start_soc, final_step_m):
        searched.append((weather, start_soc))
        return object()

    monkeypatch.setattr(mpc, "constant_speed_baseline", fake_search)
    st = mpc.Strategist(*defaults)
    start = InitialState(clock_s=0.0, soc=0.95, node=0, from_rest=True)
    first = st._baseline(start)
    assert st._baseline(start) is first and len(searched) == 1  # cached
    new_sky = ClearSkyWeather()
    st.set_weather(new_sky)
    assert st._baseline(start) is not first and searched[-1] == (new_sky, 0.95)
    assert st._baseline(InitialState(clock_s=0.0, soc=0.6, node=0, from_rest=True)) is not st._baseline(start)
    assert [soc for _, soc in searched] == [0.95, 0.95, 0.6, 0.95]


class _Swapped:
    """A plan slot as the re-plan worker may leave it: another plan at every read."""

    def __init__(self, *values):
        self.values, self.reads = values, 0

    def __get__(self, obj, objtype=None):
        self.reads += 1
        return self.values[(self.reads - 1) % len(self.values)]

    def __set__(self, obj, value):  # the runtime's own writes: ignored here
        pass


def _served(plan_id: str, speed_kmh: float, soc: float):
    from strategist.plan import Plan
    from telemetry import PlanRecord

    km = [0.0, 1500.0, 3000.0]
    plan = Plan.from_dict({"status": "optimal", "message": "", "event": "e", "vehicle": "v", "route": "r",
                           "weather": "w", "timezone": "Australia/Darwin", "step_km": 3.0,
                           "start": {"km": 0.0, "race_clock_h": 0.0, "soc": soc},
                           "nodes": {"distance_km": km, "speed_kmh": [speed_kmh] * 3, "soc": [soc] * 3},
                           "segments": {"start_km": km[:-1], "mean_speed_kmh": [speed_kmh] * 2,
                                        "speed_limit_kmh": [110.0] * 2},
                           "control_stops": [], "camps": [], "totals": {}, "solver": {}})
    rec = PlanRecord(plan_id=plan_id, created_at=dt.datetime(2025, 8, 24, tzinfo=dt.timezone.utc), status="optimal",
                     plan=plan.to_dict())
    return rec, plan


def test_the_runtime_reads_the_current_plan_once(defaults, tmp_path, monkeypatch):
    """Each method that needs the current plan takes it once: advice, the SoC deviation
    check and GET /v1/plan never mix two plans (or a plan and None) the worker swapped."""
    from service.routes.plan import get_plan
    from service.runtime import RaceInputs, ServiceRuntime
    from service.settings import ServiceSettings
    from strategist.controller.loop import MPCLoop
    from strategist.controller.policy import SCHEDULES

    rt = ServiceRuntime(ServiceSettings(log_dir=tmp_path, step_km=6.0), inputs=RaceInputs(*defaults),
                        require_tokens=False)
    try:
        a, b = _served("a", 60.0, 0.9), _served("b", 80.0, 0.5)
        swapped = _Swapped(a, b)
        monkeypatch.setattr(ServiceRuntime, "_served", swapped, raising=False)
        advice = rt.advice()
        assert (advice["plan_id"], advice["target_speed_kmh"]) in (("a", 60.0), ("b", 80.0))
        assert swapped.reads == 1
        # Driving at km 100 with SoC 0.5: 0.4 below plan a, on plan b.
        plans = _Swapped(a[1], b[1])
        monkeypatch.setattr(MPCLoop, "plan", plans, raising=False)
        rt.loop.schedule = SCHEDULES["adaptive"]
        rt.loop.estimator = SimpleNamespace(distance_m=100e3, soc=0.5, parked=False, parked_for_night=False,
                                            time=dt.datetime(2025, 8, 24, 1, tzinfo=dt.timezone.utc))
        assert rt.loop.soc_deviation() == pytest.approx(-0.4) and plans.reads == 1
        swapped.values, swapped.reads = (a, None), 0
        request = SimpleNamespace(app=SimpleNamespace(state=SimpleNamespace(runtime=rt)))
        served = get_plan(request)
        assert served.plan_id == "a" and served.plan == a[0].plan and swapped.reads == 1
    finally:
        monkeypatch.undo()
        rt.close()


def test_a_night_just_past_a_served_control_stop_is_not_counted_twice(defaults):
    """A car camped 800 m past a control stop it has served (found in a closed loop: the
    camp 0.8 km past Port Augusta's node) plans from inside the stop's segment: the stop
    is behind it. Its time and charge (the night's too, had the night fallen in it) must
    not come into the plan again: the plan starts with the state's SoC (0.22 more and
    'infeasible, above the maximum' before), and the stop is not in the plan."""
    import pandas as pd

    from strategist.config import PlannerSettings
    from strategist.controller.mpc import Strategist
    from strategist.estimator.state import RaceState

    st = Strategist(*defaults, settings=PlannerSettings(step_km=6.0), check=False)
    g, cal = st.problem.grid, st.problem.calendar
    j = len(g.stop_nodes) - 1
    camp_m = g.node_m[g.stop_nodes[j]] + 800.0
    night = cal.nights()[4]
    state = RaceState(time=night.end - pd.Timedelta(minutes=25), distance_m=camp_m, soc=0.5, parked=True,
                      stops_served=j + 1)
    initial = st.initial_state(state)
    assert initial.node == g.stop_nodes[j] and initial.distance_m == camp_m and initial.stop_done
    plan = st.replan(state).plan
    assert plan.start.soc == pytest.approx(initial.soc, abs=1e-9)
    assert g.stop_names[j] not in [s.name for s in plan.control_stops]


def test_a_car_that_camps_short_of_a_control_stop_still_has_its_stop_to_serve(defaults):
    """Found in a closed loop: the close caught the car 550 m short of a control stop; at
    08:00 it moved up to the stop, and the estimator took the move for a departure (stop
    served), so the re-plan skipped the stop's 30 min. Moving up to the stop keeps it
    there; only driving off past it serves it."""
    import pandas as pd

    from strategist.model.problem import prepare
    from strategist.estimator.state import RaceEstimator
    from telemetry import TelemetryRecord

    problem = prepare(*defaults)
    g, cal = problem.grid, problem.calendar
    j = 1
    stop_km = g.node_m[g.stop_nodes[j]] / 1000.0
    est = RaceEstimator(problem)
    close, morning = cal.closes[0], cal.opens[1]

    def feed(t, km, kmh):
        est.ingest(TelemetryRecord(time=t.tz_convert("UTC").to_pydatetime(), distance_km=km, speed_kmh=kmh, soc=0.3))

    for i in range(30):  # the last half hour of the day, up to 550 m short of the stop
        feed(close - pd.Timedelta(minutes=30 - i), stop_km - 0.55 - (29 - i) * 1.0, 60.0)
    for i in range(12):
        feed(close + pd.Timedelta(minutes=5 * i), stop_km - 0.55, 0.0)
    assert est.at_stop == j and est.stops_served == j
    feed(morning + pd.Timedelta(seconds=30), stop_km - 0.3, 20.0)  # moving up to the stop
    feed(morning + pd.Timedelta(seconds=60), stop_km, 5.0)
    assert est.at_stop == j and est.stops_served == j
    state = est.race_state()
    assert state.at_stop == j
    feed(morning + pd.Timedelta(minutes=31), stop_km + 0.2, 40.0)  # off, past it
    assert est.at_stop is None and est.stops_served == j + 1


def test_a_replan_parked_at_a_control_stop_starts_from_the_last_plan_made_there(defaults):
    """The warm start moves the last plan onto the new start; a plan made parked at a
    control stop departs after the stop already. Shifted as if its stop were still ahead,
    its clocks moved 30 min early and its SoC by the stop's charge: a re-plan a minute
    later, the state unchanged, took 190 iterations (261 from its own optimum) instead
    of a handful. The plan it finds is as fast as the first to within the NLP's own
    spread of local optima: cold solves from this state land 0.02 h apart (33.568 to
    33.589 h, by IPOPT's barrier oracle), and the warm re-plan from each takes 8 to 10
    iterations (the last bits of the NLP's arithmetic decide which optimum it lands in)."""
    import pandas as pd

    from strategist.config import PlannerSettings
    from strategist.controller.mpc import Strategist
    from strategist.estimator.state import RaceState

    st = Strategist(*defaults, settings=PlannerSettings(step_km=6.0), check=False)
    g, cal = st.problem.grid, st.problem.calendar
    j = 1
    arrival = cal.opens[1] + pd.Timedelta(hours=2)
    state = RaceState(time=arrival + pd.Timedelta(minutes=2), distance_m=float(g.node_m[g.stop_nodes[j]]), soc=0.5,
                      parked=True, at_stop=j, stop_arrival=arrival, stops_served=j)
    first = st.replan(state)
    assert first.initial.stop_done and first.plan.status == "optimal"
    again = st.replan(RaceState(**{**state.__dict__, "time": state.time + pd.Timedelta(minutes=1)}))
    assert again.warm and again.plan.status == "optimal"
    assert again.solution.iterations <= 12
    assert again.plan.totals.driving_time_h == pytest.approx(first.plan.totals.driving_time_h, abs=0.03)
