"""Closed-loop races and replay: re-planning beats the open-loop plan when the sun lets
the forecast down, the logs replay to the same plans, and a torn log still reads."""

from __future__ import annotations

import json
import shutil
import subprocess
import sys

import pytest

from strategist.config import load_vehicle
from strategist.model.route import load_route
from telemetry import read_log
from telemetry.reader import LogReport

from forecast_fixtures import halved_day_truth, openmeteo_multi, route_sites, write_json

CLI = [sys.executable, "-m", "strategist.cli"]
CLOUDY_DAY = 3  # 27 Aug, the race's fourth day (0-based from 24 Aug)


def _simulate(tmp, truth, mode, *extra, log=True):
    log = tmp / f"{mode}.mcap" if log else None
    # The nominal loop (no back-off of the floor): what re-planning alone does.
    r = subprocess.run([*CLI, "simulate", "--truth", str(truth), "--replan", mode, "--step-km", "6",
                        "--telemetry-hz", "0.1", *(["--log", str(log)] if log else ["--no-log"]), "--json", "--quiet",
                        "--risk-confidence", "0", "--no-clairvoyant", *extra],
                       capture_output=True, text=True, timeout=900)
    assert r.returncode in (0, 3), r.stderr
    out = json.loads(r.stdout)
    assert (r.returncode == 0) == out["finished"]
    return out, log


@pytest.fixture(scope="module")
def races(tmp_path_factory):
    """The same race twice under a truth with a tenth less sun all day on 27 Aug than the
    (clear-sky) forecast the planner believes: open loop, and re-planned each morning.

    A tenth of a day's sun is about a fifth of this car's 3 kWh pack: the open loop runs
    flat before Adelaide. Much more than that in one day cannot be made up by a plan made
    the morning before (the slow test below needs re-plans during the day)."""
    tmp = tmp_path_factory.mktemp("loop")
    truth = tmp / "truth.json"
    write_json(truth, openmeteo_multi(halved_day_truth(day=CLOUDY_DAY, factor=0.9), route_sites(load_route()),
                                      "2025-08-23", 9))
    never, never_log = _simulate(tmp, truth, "never")
    daily, daily_log = _simulate(tmp, truth, "daily")
    return {"never": never, "daily": daily, "daily_log": daily_log, "tmp": tmp, "truth": truth}


def test_daily_replanning_beats_the_open_loop_plan(races):
    soc_min = load_vehicle().battery.soc_min
    never, daily = races["never"], races["daily"]
    # Open loop: the plan counted on sun that never came.
    assert (not never["finished"]) or never["min_soc"] < soc_min
    assert never["plans_followed"] == 1
    # Closed loop: each morning's plan starts from the measured state and gets there.
    assert daily["finished"], daily["reason"]
    assert daily["min_soc"] >= soc_min - 0.005  # the forward check's own agreement is ~0.004
    assert daily["plans_followed"] >= 5 and daily["replans"] >= 5
    cloudy = [d for d in daily["days"] if d["date"] == "2025-08-27"][0]
    assert cloudy["soc_end"] < [d for d in races["never"]["days"] if d["date"] == "2025-08-26"][0]["soc_end"]


def test_the_library_loop_is_the_services_loop(races):
    """The library's MPCLoop alone (``--no-log``) and the service's runtime around it
    (the recorded race) make the same re-plans and drive the same race."""
    alone, _ = _simulate(races["tmp"], races["truth"], "daily", log=False)
    served = races["daily"]
    assert alone["log"] is None and served["log"]
    for key in ("finished", "replans", "plans_followed", "reason"):
        assert alone[key] == served[key], key
    assert alone["driving_time_h"] == pytest.approx(served["driving_time_h"], rel=1e-9)
    assert alone["min_soc"] == pytest.approx(served["min_soc"], abs=1e-9)
    assert [d["soc_end"] for d in alone["days"]] == pytest.approx([d["soc_end"] for d in served["days"]], abs=1e-9)


def test_replay_takes_other_nowcast_settings(races):
    """``replay --nowcast-window-h 0`` re-plans the log without the nowcast (the log's
    planner had one); a bad value is exit 2 naming the flag."""
    r = subprocess.run([*CLI, "replay", str(races["daily_log"]), "--json", "--quiet", "--nowcast-window-h", "0",
                        "--nowcast-decay-h", "1.5"], capture_output=True, text=True, timeout=900)
    assert r.returncode == 0, r.stderr
    rep = json.loads(r.stdout)
    assert rep["planner"]["nowcast_window_h"] == 0 and rep["planner"]["nowcast_decay_h"] == 1.5
    session = next(m.message for m in read_log(races["daily_log"], topics=["/session"]))
    assert session.planner["nowcast_window_h"] > 0
    assert rep["replans"] == races["daily"]["replans"]
    bad = subprocess.run([*CLI, "replay", str(races["daily_log"]), "--json", "--quiet", "--nowcast-decay-h", "-1"],
                         capture_output=True, text=True, timeout=300)
    assert bad.returncode == 2 and "--nowcast-decay-h" in bad.stderr and "Traceback" not in bad.stderr


def test_replay_reproduces_the_recorded_plans(races, tmp_path):
    r = subprocess.run([*CLI, "replay", str(races["daily_log"]), "--json", "--quiet", "--out", str(tmp_path)],
                       capture_output=True, text=True, timeout=900)
    assert r.returncode == 0, r.stderr
    rep = json.loads(r.stdout)
    recorded = sum(1 for _ in read_log(races["daily_log"], topics=["/plan"]))
    assert rep["replans"] == recorded == races["daily"]["replans"]
    # Same inputs, same answers (within solver tolerance).
    assert rep["max_finish_diff_s"] < 5.0
    assert rep["max_speed_diff_kmh"] < 0.5
    assert rep["messages"]["/telemetry"] > 10000
    for name in ("report.json", "planned_vs_driven.png", "predicted_finish.png"):
        assert (tmp_path / name).stat().st_size > 1000
    # Deterministic: the same log gives the same report.
    again = subprocess.run([*CLI, "replay", str(races["daily_log"]), "--json", "--quiet"], capture_output=True,
                           text=True, timeout=900)
    rep2 = json.loads(again.stdout)
    strip = lambda d: [{k: v for k, v in x.items() if k != "solve_time_s"} for x in d["replan_details"]]  # noqa: E731
    assert strip(rep2) == strip(rep)


def test_a_log_cut_mid_write_reads_to_its_last_record(races, tmp_path):
    log = races["daily_log"]
    data = log.read_bytes()
    full = LogReport()
    n_full = sum(1 for _ in read_log(log, report=full))
    assert not full.torn
    torn = tmp_path / "torn.mcap"
    torn.write_bytes(data[: len(data) * 2 // 3 + 7])  # a crash in the middle of a record
    rep = LogReport()
    msgs = list(read_log(torn, report=rep))
    assert rep.torn and 0 < len(msgs) < n_full
    # Every message read is whole, and they are the first ones of the full log.
    first = [m.message for m in read_log(log)][: len(msgs)]
    assert [m.message for m in msgs] == first
    # Replay accepts the torn file too.
    r = subprocess.run([*CLI, "replay", str(torn), "--json", "--quiet"], capture_output=True, text=True, timeout=900)
    assert r.returncode == 0, r.stderr
    assert json.loads(r.stdout)["torn"]


def test_python_readers_and_pandas_export(races, tmp_path):
    from telemetry import to_dataframe

    df = to_dataframe(races["daily_log"], "/telemetry")
    assert len(df) > 10000 and {"time", "lat", "lon", "speed_kmh", "soc"} <= set(df.columns)
    assert df["time"].is_monotonic_increasing
    plans = to_dataframe(races["daily_log"], "/plan")
    assert set(plans["status"]) == {"optimal"}
    df.to_csv(tmp_path / "telemetry.csv", index=False)
    assert (tmp_path / "telemetry.csv").stat().st_size > 100_000


@pytest.mark.slow
def test_replanning_within_the_day_survives_a_darker_day(races, tmp_path):
    """With a quarter less sun on the cloudy day, the morning plan is too late: followed
    all day, the car goes below its floor that afternoon (the daily loop without its floor
    guard). Re-planning during the day gets it to Adelaide: at the control stops
    (``stops``: the measured array power tells the re-plan how dark the day is,
    strategist.estimator.nowcast), whenever the SoC strays from the plan (``adaptive``),
    or, in the daily loop, when the error has eaten half the plan's margin over the floor
    (the floor guard: its re-plan is in the flight log)."""
    from telemetry import to_dataframe

    truth = tmp_path / "darker.json"
    write_json(truth, openmeteo_multi(halved_day_truth(day=CLOUDY_DAY, factor=0.75), route_sites(load_route()),
                                      "2025-08-23", 9))
    # The event's own schedule set to the daily one's, with the guard off.
    import re

    from strategist.config import default_config

    text = re.sub(r"^\[replan\]\n(?:[^\[\n].*\n|\n)*", "[replan]\ndaily_times = [07:30:00]\n"
                  "on_control_stop_arrival = false\non_forecast = false\nfloor_guard = false\n\n",
                  default_config("event").read_text(), count=1, flags=re.M)
    unguarded = tmp_path / "unguarded.toml"
    unguarded.write_text(text)
    morning, _ = _simulate(tmp_path, truth, "event", "--event", str(unguarded))
    soc_min = load_vehicle().battery.soc_min
    assert not morning["finished"] or morning["min_soc"] < soc_min
    daily, log = _simulate(tmp_path, truth, "daily")
    assert daily["finished"] and daily["min_soc"] > morning["min_soc"] + 0.05
    assert any(r.startswith("floor-guard:") for r in to_dataframe(log, "/replan")["reason"])
    for mode in ("stops", "adaptive"):
        out, log = _simulate(tmp_path, truth, mode)
        assert out["finished"], (mode, out["reason"])
        assert out["min_soc"] > morning["min_soc"] + 0.05, mode
        assert out["replans"] > daily["replans"]
        if mode == "stops":
            # The truth's 0.75 is found from the array power on the dark day: the learned gain
            # (array and bias) times the nowcast's factor on it.
            solvers = [(m.message.plan or {}).get("solver", {}) for m in read_log(log, topics=["/plan"])]
            suns = [s.get("sun_gain", 1.0) * (s.get("sun_factor") or 1.0) for s in solvers]
            assert any(abs(f - 0.75) < 0.03 for f in suns)
            assert all(0.7 < f < 1.05 for f in suns)


@pytest.mark.slow
def test_the_event_schedule_survives_the_default_truth(tmp_path):
    """The default truth (seeded clouds and wind the clear-sky plan does not know). The
    nominal loop (no back-off of the floor): the event config's own re-plan schedule, as
    the service runs it, gets the car to Adelaide, while a plan made each morning alone
    runs the battery flat. The robust loop (the default: the floor held with 95 %
    confidence against the error of sun and wind) re-planned each morning alone holds the
    floor, within 3 % of the plan made knowing the truth."""
    soc_min = load_vehicle().battery.soc_min

    def race(*mode):
        r = subprocess.run([*CLI, "simulate", *mode, "--step-km", "6", "--telemetry-hz", "0.1", "--no-log", "--json",
                            "--quiet"], capture_output=True, text=True, timeout=900)
        assert r.returncode in (0, 3), r.stderr
        return json.loads(r.stdout)

    event, daily = race("--risk-confidence", "0", "--no-clairvoyant"), race("--replan", "daily", "--risk-confidence", "0",
                                                                             "--no-clairvoyant")
    assert event["finished"], event["reason"]
    assert event["min_soc"] > 0.05
    assert not daily["finished"] or daily["min_soc"] < event["min_soc"]
    robust = race("--replan", "daily")
    assert robust["finished"], robust["reason"]
    assert robust["min_soc"] >= soc_min - 0.005
    # Knowing the truth can only help (up to the grid's and the check's few seconds).
    assert -0.1 < robust["regret_pct"] <= 3.0


def test_simulate_rejects_bad_input(tmp_path):
    r = subprocess.run([*CLI, "simulate", "--truth", str(tmp_path / "missing.json"), "--quiet"], capture_output=True,
                       text=True, timeout=120)
    assert r.returncode == 2 and "missing.json" in r.stderr and "Traceback" not in r.stderr
    shutil.rmtree(tmp_path, ignore_errors=True)


def _speed_plan(km, speed_kmh, step_km):
    from strategist.plan import Plan

    return Plan.from_dict({"status": "optimal", "message": "", "event": "e", "vehicle": "v", "route": "r",
                           "weather": "w", "timezone": "Australia/Darwin", "step_km": step_km,
                           "start": {"km": float(km[0]), "race_clock_h": 0.0, "soc": 1.0},
                           "nodes": {"distance_km": list(map(float, km)), "speed_kmh": list(map(float, speed_kmh))},
                           "segments": {"start_km": list(km[:-1])}, "control_stops": [], "camps": [], "totals": {},
                           "solver": {}})


def test_a_service_plan_on_another_grid_is_followed_by_distance(defaults):
    """A running service's plan (here on a 6 km grid, from km 100) drives the car's 3 km
    grid at the speeds it plans at each km, not at the node with the same index."""
    import numpy as np

    from strategist.simulator.car import grid_speeds
    from strategist.config import PlannerSettings
    from strategist.model.problem import prepare

    car = prepare(*defaults, settings=PlannerSettings(step_km=3.0)).grid
    service = prepare(*defaults, settings=PlannerSettings(step_km=6.0)).grid
    km = service.node_m / 1000.0
    km = km[km >= 100.0]
    plan_kmh = 50.0 + 0.01 * km  # 51-80 km/h, rising with distance
    v = grid_speeds(_speed_plan(km, plan_kmh, 6.0), car, 0.0, np.random.default_rng(0))
    car_km = car.node_m / 1000.0
    ahead = car_km >= km[0]
    expected = np.minimum(np.interp(car_km[ahead], km, plan_kmh) / 3.6, car.node_limit_ms[ahead])
    assert v[ahead] == pytest.approx(expected, rel=1e-12)
    # On the car's own grid (the in-process loop) the plan's node speeds, unchanged.
    own = car_km[car_km >= 100.0]
    v = grid_speeds(_speed_plan(own, 50.0 + 0.01 * own, 3.0), car, 0.0, np.random.default_rng(0))
    assert v[car_km >= 100.0] == pytest.approx(np.minimum((50.0 + 0.01 * own) / 3.6, car.node_limit_ms[car_km >= 100.0]))


def test_simulate_against_a_service_refuses_what_it_cannot_apply(capsys):
    """--replan daily/stops/adaptive and --step-km are the service's to choose: exit 2,
    naming the option, before anything is sent."""
    from strategist.cli import main

    for extra, option in ((["--replan", "daily"], "--replan daily"), (["--step-km", "6"], "--step-km")):
        assert main(["simulate", "--url", "http://127.0.0.1:9", "--quiet", *extra]) == 2
        err = capsys.readouterr().err
        assert option in err and "--url" in err and "cannot reach" not in err


def test_no_first_plan_raises_the_failures_kind():
    """A controller with no plan to start from: the closed loop raises the error its
    failure stands for (by type, whatever the message says), SolverError if unknown."""
    from strategist.errors import InfeasibleError, SolverError
    from strategist.simulator.closed_loop import run_closed_loop

    class NoPlan:
        def __init__(self, why, kind):
            self.last_failure, self.last_failure_kind, self.closed = why, kind, False

        def current(self):
            return None

        def close(self):
            self.closed = True

    for why, kind, raised in (("infeasible: no plan keeps the SoC bounds", InfeasibleError, InfeasibleError),
                              ("iteration_limit: feasibility not reached", SolverError, SolverError),
                              (None, None, SolverError)):
        controller = NoPlan(why, kind)
        with pytest.raises(raised, match=why or "no answer from the MPC loop") as err:
            run_closed_loop(controller, None)  # type: ignore[arg-type]  # (no car: it fails first)
        assert type(err.value) is raised and controller.closed


def test_simulate_against_a_service_uploads_the_forecast(defaults, monkeypatch):
    """--forecast with --url: the service gets the forecast (and re-plans on it) before
    the car takes its first plan."""
    import service.simulator as sim
    from service.runtime import RaceInputs
    from strategist.errors import SolverError
    from strategist.model.weather import ClearSkyWeather

    calls = []

    class FakeService:
        def __init__(self, url, token, read_token):
            pass

        def upload_forecast(self, body):
            calls.append(("forecast", body))

        def current(self):
            calls.append(("plan", None))
            return "p1", _speed_plan([0.0, 3000.0], [float("nan")] * 2, 3.0)  # nothing to follow: stops here

        def close(self):
            pass

    monkeypatch.setattr(sim, "ServiceClient", FakeService)
    body = {"hourly": {}}
    with pytest.raises(SolverError, match="no usable speeds"):
        sim.simulate_race(RaceInputs(*defaults, body), ClearSkyWeather(), replan="event", url="http://service")
    assert calls[0] == ("forecast", body) and calls[1][0] == "plan"


def test_a_replan_that_fails_in_replay_says_why(defaults, tmp_path, capsys):
    """A log whose telemetry puts the car at the finish: the service's re-plan and its
    replay both fail, and the replay's JSON and text say why."""
    import datetime as dt

    from service.runtime import RaceInputs, ServiceRuntime
    from service.settings import ServiceSettings
    from strategist.cli import main
    from telemetry import TelemetryRecord

    now = dt.datetime(2025, 8, 28, 3, 0, tzinfo=dt.timezone.utc)  # mid-race
    rt = ServiceRuntime(ServiceSettings(log_dir=tmp_path, step_km=6.0, replan_on_start=False), clock=lambda: now,
                        inputs=RaceInputs(*defaults), require_tokens=False)
    try:
        rt.start()
        rt.ingest([TelemetryRecord(time=now, distance_km=defaults[2].length_m / 1000.0, speed_kmh=0.0, soc=0.5)])
        rt.request_replan("api")[1].done.wait(60)
    finally:
        rt.close()
    assert main(["replay", str(tmp_path), "--json", "--quiet"]) == 0
    detail = json.loads(capsys.readouterr().out)["replan_details"][0]
    assert detail["status_replayed"] == "error" and "finished" in detail["error"]
    assert main(["replay", str(tmp_path), "--quiet"]) == 0
    assert "the car has finished" in capsys.readouterr().out


def test_the_telemetry_of_a_night_camped_at_a_control_stop_charges_in_time_order():
    """A car that reaches a control stop minutes before the close serves the rest of the
    stop the next morning, after the night: its telemetry's SoC rises through the stop's
    evening minutes, the night and the stop's morning minutes without a jump back, and
    reaches the stop's departure SoC only at the departure (the forward simulation
    books the whole stop's charge at its point, before the night)."""
    import numpy as np
    import pandas as pd

    from strategist.config import PlannerSettings, load_event
    from strategist.model.problem import prepare
    from strategist.model.weather import ClearSkyWeather
    from strategist.simulator.car import truth_samples
    from strategist.simulator.forward import simulate_profile

    p = prepare(load_event(), load_vehicle(), load_route(), ClearSkyWeather(), PlannerSettings(step_km=10))
    g, cal = p.grid, p.calendar
    day_h = (cal.closes[0] - cal.opens[0]).total_seconds() / 3600.0
    v_kmh = g.node_m[g.stop_nodes[1]] / 1000.0 / (day_h - 0.5 - 0.1)  # the second stop 6 min before the close
    fwd = simulate_profile(p.route, g, cal, p.weather, p.vehicle, np.full(g.n_segments + 1, v_kmh / 3.6),
                           start_soc=0.95)
    camp = fwd.camps[0]
    assert camp.in_stop
    stop = next(s for s in fwd.stops if s.point == camp.point)
    samples = list(truth_samples(fwd, p.route, cal, p.weather, p.vehicle, period_s=60.0, night_period_s=300.0,
                                 start_clock_s=0.0))
    held = [s for s in samples if s.phase in ("stop", "night") and cal.closes[0] - pd.Timedelta(hours=1) <= s.wall
            <= cal.opens[1] + pd.Timedelta(hours=1)]
    soc = np.array([s.soc for s in held])
    assert {s.phase for s in held} == {"stop", "night"} and len(held) > 100
    assert np.all(np.diff(soc) >= -1e-9)
    assert soc[-1] <= camp.soc_morning + 1e-9 and soc[-1] == pytest.approx(camp.soc_morning, abs=0.03)
    last_night = max(s.soc for s in held if s.phase == "night")
    assert last_night < camp.soc_morning - 0.5 * (1.0 - (cal.clock_at(cal.closes[0]) - stop.arrival_clock_s)
                                                  / (stop.departure_clock_s - stop.arrival_clock_s)) \
        * (stop.soc_departure - stop.soc_arrival)


def test_the_plan_knowing_the_truth_can_be_driven_in_it():
    """The regret's reference: on a sharp seeded cloud field the nominal plan knowing the
    truth runs below the floor when driven under it (the NLP's tables of such a truth are
    a few hundredths of SoC off, and the optimiser finds their optimistic errors); the
    plan held to the truth, driven here by a forward simulation of its own, keeps the
    floor, and is slower for it."""
    import numpy as np
    import pandas as pd

    from closed_loop_cases import FIRST_DAYS, truth_and_forecast
    from strategist.config import PlannerSettings, load_event
    from strategist.controller.clairvoyant import HELD_TOL_SOC, plan_knowing
    from strategist.model.problem import prepare
    from strategist.simulator.forward import simulate_profile

    first = FIRST_DAYS["aug"]
    begin = pd.Timestamp(first)
    event = load_event().model_copy(update={"start": begin.replace(hour=8, minute=30).to_pydatetime(),
                                            "last_day": (begin + pd.Timedelta(days=7)).date()})
    truth, _ = truth_and_forecast(2, first, bias=0.0)
    p = prepare(event, load_vehicle(), load_route(), truth, PlannerSettings(step_km=10.0))
    floor = p.vehicle.battery.soc_min
    nominal, held = plan_knowing(p, truth, rounds=0), plan_knowing(p, truth)
    assert nominal is not None and held is not None
    assert nominal.lowest_soc < floor - 0.02  # the case exercises the hold
    assert held.rounds >= 1 and held.driving_time_h > nominal.driving_time_h
    fwd = simulate_profile(p.route, p.grid, p.calendar, truth, p.vehicle, held.speed_ms, start_soc=p.start_soc,
                           from_rest=True, step_m=50.0)  # finer than the hold's own drive
    assert min([fwd.min_soc] + [c.soc_evening for c in fwd.camps]) >= floor - HELD_TOL_SOC - 0.002
