"""Season sweep (issue 9): one full-race plan per start date, route and weather.

Start dates every ``--every-days`` from early August to late October; routes: the
embedded Stuart Highway (the seed event's stops) and, where ``../shared/data`` has it,
the published 2017 survey with its control stops (placed by coordinates; its last place
is the timed finish); weathers: clear sky and a seeded half-hourly cloud field (clearness
0.3-1 by latitude band and half hour, measured as a Solcast multi-site forecast; the
generator of ``tests/forecast_fixtures.py``). Each plan is checked by the forward
simulation as in ``strategist plan``. Prints one JSON object (``--markdown`` also prints
the table of docs/PERFORMANCE.md to stderr).

    python benchmarks/season_bench.py [--every-days 7] [--workers 2] [--step-km 3]
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import sys
import tempfile
import time
import warnings
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

import pandas as pd

HERE = Path(__file__).resolve().parent
SHARED = Path(os.environ.get("STRATEGIST_SHARED_DATA", HERE.parents[1] / "shared" / "data"))
warnings.filterwarnings("ignore", category=RuntimeWarning)


def _case(args: tuple) -> dict:
    start, route_name, weather, step_km, seed = args
    sys.path.insert(0, str(HERE.parent / "tests"))
    warnings.filterwarnings("ignore", category=RuntimeWarning)
    from forecast_fixtures import cloud_field_truth, event_window, route_sites, solcast_multisite, write_json
    from strategist.config import PlannerSettings, load_event, load_vehicle
    from strategist.controller.mpc import plan_race
    from strategist.model.forecast import read_forecast
    from strategist.model.route import load_route

    event, vehicle = load_event(), load_vehicle()
    if route_name == "embedded":
        route = load_route()
    else:
        from strategist.iotools.places import read_places
        from strategist.model.matching import event_with_places

        route = load_route(SHARED / "bwsc-route-2017.csv")
        event = event_with_places(event, route, read_places(SHARED / "bwsc-control-stops-2017.csv"))
    begin = pd.Timestamp(start)
    last = begin + pd.Timedelta(days=7)
    event = event.model_copy(update={"start": begin.replace(hour=8, minute=30).to_pydatetime(), "last_day": last.date()})
    w = None
    if weather == "cloud":
        first, final = str(begin.date()), str(last.date())
        truth = cloud_field_truth(seed, first, 8)
        s, e = event_window(first, final)
        with tempfile.TemporaryDirectory() as d:
            w = read_forecast(write_json(Path(d) / "clouds.json", solcast_multisite(truth, route_sites(route, 150.0), s, e)))
    t0 = time.perf_counter()
    plan = plan_race(event, vehicle, route, w, PlannerSettings(step_km=step_km))
    fc = plan.forward_check
    return {"start": str(begin.date()), "route": route_name, "weather": weather, "status": plan.status,
            "message": plan.message[:160], "iterations": plan.solver.iterations,
            "solve_time_s": plan.solver.solve_time_s, "wall_s": time.perf_counter() - t0,
            "driving_time_h": plan.driving_time_h, "baseline_h": plan.baseline and plan.baseline.driving_time_h,
            "max_soc_error": (fc and fc.max_soc_error), "fwd_min_soc": (fc and fc.min_soc),
            "curtailed_plan_j": plan.totals and plan.totals.energy_curtailed_j, "curtailed_fwd_j": (fc and fc.curtailed_j),
            "check_passed": (fc and fc.passed)}


def _markdown(rows: list[dict]) -> str:
    out = ["| start | route | weather | status | iterations | solve s | driving h | baseline h | max SoC err | fwd min SoC | spilled MJ (plan/sim) |",
           "|---|---|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        f = lambda v, p: "-" if v is None else f"{v:.{p}f}"  # noqa: E731
        out.append(f"| {r['start']} | {r['route']} | {r['weather']} | {r['status']} | {r['iterations']} | "
                   f"{f(r['solve_time_s'], 1)} | {f(r['driving_time_h'], 2)} | {f(r['baseline_h'], 2)} | "
                   f"{f(r['max_soc_error'], 3)} | {f(r['fwd_min_soc'], 3)} | "
                   f"{f((r['curtailed_plan_j'] or 0) / 1e6, 2)}/{f((r['curtailed_fwd_j'] or 0) / 1e6, 2)} |")
    return "\n".join(out)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--first", default="2025-08-03")
    ap.add_argument("--last", default="2025-10-26")
    ap.add_argument("--every-days", type=int, default=7)
    ap.add_argument("--step-km", type=float, default=3.0)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--routes", nargs="+", default=["embedded", "bwsc-2017"])
    ap.add_argument("--weathers", nargs="+", default=["clear", "cloud"])
    ap.add_argument("--markdown", action="store_true")
    args = ap.parse_args(argv)
    routes = [r for r in args.routes if r == "embedded" or (SHARED / "bwsc-route-2017.csv").is_file()]
    starts = pd.date_range(args.first, args.last, freq=f"{args.every_days}D")
    cases = [(str(s.date()), r, w, args.step_km, i + 1) for i, s in enumerate(starts) for r in routes
             for w in args.weathers]
    t0 = time.perf_counter()
    with ProcessPoolExecutor(max_workers=args.workers) as pool:
        rows = list(pool.map(_case, cases))
    ok = [r for r in rows if r["status"] == "optimal" and r["check_passed"]]
    by = {}
    for w in args.weathers:
        sel = [r for r in rows if r["weather"] == w and r["iterations"] is not None]
        by[w] = {"iterations_median": statistics.median(r["iterations"] for r in sel) if sel else None,
                 "solve_time_s_median": statistics.median(r["solve_time_s"] for r in sel) if sel else None}
    out = {"benchmark": "season_bench",
           "machine": {"cpus": os.cpu_count(), "python": platform.python_version(), "platform": platform.platform(),
                       "workers": args.workers},
           "cases": len(rows), "optimal_and_checked": len(ok), "wall_s": time.perf_counter() - t0,
           "by_weather": by, "results": rows}
    json.dump(out, sys.stdout, indent=1)
    print()
    if args.markdown:
        print(_markdown(rows), file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
