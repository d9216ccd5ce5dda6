"""Cold-solve benchmark of the race NLP: prints one JSON object.

For each grid step (3 km and 1 km by default) on the default clear sky, and at 3 km for
each weather case (``--cases``: August 2025 and October 2023, clear sky and a seeded
half-hourly cloud field measured as a Solcast forecast): build the tables and the NLP
once, then solve it cold (from the constant-speed-baseline guess, no warm start)
``--repeats`` times. Reports the median and spread of the NLP solve alone (IPOPT, all
stages) and of the iterations, and the one-off times (tables, baseline search, NLP build).
Then warm re-plans, as the MPC loop makes them: from the plan's own state at a quarter,
half and three quarters of the race, the SoC 0.02 below the plan's (a measurement that
disagrees), warm-started from the cold solution as the MPC loop does (``RaceOCP.replan_warm``);
their median iterations and IPOPT time.

    python benchmarks/plan_bench.py [--steps 3 1] [--cases aug-clear aug-cloud oct-clear oct-cloud] [--repeats 5]
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import sys
import time
import warnings

import numpy as np

warnings.filterwarnings("ignore", category=RuntimeWarning)


def _weather(case: str, event, route):
    """The planning weather of a case: clear sky, or a seeded cloud field as a Solcast file."""
    if case.endswith("clear"):
        return None
    import tempfile
    from pathlib import Path

    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))
    from forecast_fixtures import cloud_field_truth, event_window, route_sites, solcast_multisite, write_json
    from strategist.model.forecast import read_forecast

    first, last = str(event.start.date()), str(event.last_day)
    truth = cloud_field_truth(1, first, 8)
    start, end = event_window(first, last)
    with tempfile.TemporaryDirectory() as d:
        return read_forecast(write_json(Path(d) / "clouds.json", solcast_multisite(truth, route_sites(route, 150.0),
                                                                                     start, end)))


def bench_step(step_km: float, repeats: int, case: str = "default") -> dict:
    from strategist.config import PlannerSettings, default_config, load_event, load_vehicle
    from strategist.model.problem import prepare
    from strategist.model.route import load_route
    from strategist.model.tables import build_tables
    from strategist.nlp.ocp import InitialState, RaceOCP
    from strategist.simulator.forward import constant_speed_baseline

    events = {"default": None, "aug": "bwsc-2025.toml", "oct": "bwsc-2023.toml"}
    name = events[case.split("-")[0]]
    event = load_event(None if name is None else default_config("event").parent / name)
    vehicle, route = load_vehicle(), load_route()
    weather = _weather(case, event, route) if case != "default" else None
    problem = prepare(event, vehicle, route, weather, settings=PlannerSettings(step_km=step_km))
    t0 = time.perf_counter()
    tables = build_tables(problem.grid, problem.calendar, problem.weather, vehicle, problem.settings)
    t_tables = time.perf_counter() - t0
    t0 = time.perf_counter()
    base = constant_speed_baseline(route, problem.grid, problem.calendar, problem.weather, vehicle,
                                   start_soc=problem.start_soc)
    t_base = time.perf_counter() - t0
    t0 = time.perf_counter()
    ocp = RaceOCP(problem.grid, tables, vehicle, problem.settings, end_clock_s=problem.calendar.total_s,
                  stop_close_clock_s=problem.stop_close_clock_s)
    ocp.build_nlp()  # (else the first solve builds it, outside its IPOPT time)
    t_build = time.perf_counter() - t0
    init = InitialState(0.0, problem.start_soc)
    guess = np.minimum(problem.grid.node_limit_ms, base.cruise_speed_ms)
    solve_s, iters, driving = [], [], []
    for _ in range(repeats):
        sol = ocp.solve_race(init, guess)
        assert sol.status == "optimal", (case, sol.return_status)
        solve_s.append(sol.solve_time_s)
        iters.append(sol.iterations)
        driving.append((sol.rollout.clock_s[-1] - sum(problem.grid.stop_duration_s)) / 3600.0)
    warm_s, warm_it = [], []
    for frac in (0.25, 0.5, 0.75):
        k = int(frac * problem.grid.n_segments)
        at = InitialState(clock_s=float(sol.rollout.clock_s[k]), soc=float(sol.rollout.soc[k]) - 0.02, node=k,
                          from_rest=False)
        re = ocp.replan_warm(at, sol)
        assert re.status in ("optimal", "slack"), (case, frac, re.return_status)
        warm_s.append(re.solve_time_s)
        warm_it.append(re.iterations)
    return {
        "case": case,
        "step_km": step_km,
        "segments": problem.grid.n_segments,
        "variables": ocp.n_x,
        "constraints": ocp.n_g,
        "repeats": repeats,
        "solve_time_s_median": statistics.median(solve_s),
        "solve_time_s_min": min(solve_s),
        "solve_time_s_max": max(solve_s),
        "iterations_median": statistics.median(iters),
        "driving_time_h": statistics.median(driving),
        "warm_replan_iterations_median": statistics.median(warm_it),
        "warm_replan_solve_time_s_median": statistics.median(warm_s),
        "tables_s": t_tables,
        "baseline_search_s": t_base,
        "nlp_build_s": t_build,
    }


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--steps", type=float, nargs="+", default=[3.0, 1.0])
    ap.add_argument("--cases", nargs="*", default=["aug-clear", "aug-cloud", "oct-clear", "oct-cloud"])
    ap.add_argument("--repeats", type=int, default=5)
    args = ap.parse_args(argv)
    out = {
        "benchmark": "plan_bench",
        "machine": {"cpus": os.cpu_count(), "python": platform.python_version(), "platform": platform.platform()},
        "goals_s": {"3.0": 3.0, "1.0": 15.0},
        "results": [bench_step(s, args.repeats) for s in args.steps]
        + [bench_step(3.0, args.repeats, c) for c in args.cases],
    }
    json.dump(out, sys.stdout, indent=1)
    print()
    return 0


if __name__ == "__main__":
    sys.exit(main())
