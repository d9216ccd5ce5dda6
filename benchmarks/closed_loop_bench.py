"""Closed-loop races (issues 11, 23): the robust, learning MPC loop against truths, cars
and forecasts it does not know.

Each case is one race of the library's loop (``MPCLoop`` + ``SimulatedCar``, no flight
log) under a seeded truth the benchmark makes itself (``tests/closed_loop_cases.py``):
half-hourly clouds in latitude bands that drift north over the days, a wind the
forecast lacks. The planner believes a Solcast multi-site forecast of those clouds made
an hour late, without wind, with P10 = 0.75 of its median, and ``--biases`` too bright
(0.2: the truth 20 % darker for the whole week; negative: too dark). The car is its TOML,
or (``--car-errors``) a seeded car within +-15 % drag, rolling and array and 0-50 W of
standing load, whose telemetry (battery power, current and voltage, motor and array
power, air speed, 1 % sensor noise) the loop learns from. With ``--members N`` the forecast
is an ensemble of N members and the truth a week drawn as they are but held out of it
(``ensemble_truth_and_forecast``); ``--risk-methods error_model,members`` races each
case with the back-off's sun from the error model and from the members (issue 27). Every race is compared with the
plan made knowing the truth and the true car (regret). Prints one JSON object: per case,
and per group the mean and worst regret, the lowest SoC, how many finished and held the
floor (within 0.005), and the learned-vs-true consumption.

    python benchmarks/closed_loop_bench.py [--seeds 4] [--months aug,oct] [--schedules event,daily]
                                           [--biases 0,0.2,-0.15] [--car-errors] [--jobs 2] [--hz 0.1]
                                           [--members 15 --risk-methods error_model,members]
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
from concurrent.futures import ProcessPoolExecutor
from dataclasses import replace
from pathlib import Path

import numpy as np
import pandas as pd

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE.parent / "tests"))
warnings.filterwarnings("ignore", category=RuntimeWarning)


def race(seed: int, month: str, schedule: str, bias: float, car_errors: bool, *, hz: float, risk: float,
         step_km: float, learn: bool = True, members: int = 0, risk_method: str = "error_model") -> dict:
    sys.path.insert(0, str(HERE.parent / "tests"))
    warnings.filterwarnings("ignore", category=RuntimeWarning)
    from closed_loop_cases import FIRST_DAYS, car_with_errors, ensemble_truth_and_forecast, truth_and_forecast
    from strategist.config import PlannerSettings, load_event, load_vehicle
    from strategist.controller.loop import MPCLoop
    from strategist.controller.policy import schedule_named
    from strategist.model.route import load_route
    from strategist.model.vehicle import drive_power
    from strategist.simulator.car import SimulatedCar
    from strategist.controller.clairvoyant import clairvoyant_driving_time_h
    from strategist.controller.loop import InProcessController
    from strategist.simulator.closed_loop import run_closed_loop

    first = FIRST_DAYS[month]
    event = load_event()
    begin = pd.Timestamp(first)
    event = event.model_copy(update={"start": begin.replace(hour=8, minute=30).to_pydatetime(),
                                     "last_day": (begin + pd.Timedelta(days=7)).date()})
    if members:
        truth, forecast = ensemble_truth_and_forecast(seed, first, members=members, bias=bias)
    else:
        truth, forecast = truth_and_forecast(seed, first, bias=bias)
    toml = load_vehicle()
    true, errors = car_with_errors(toml, seed) if car_errors else (toml, {})
    settings = PlannerSettings(step_km=step_km, risk_confidence=risk, learn_car=learn, learn_sun=learn,
                               risk_method=risk_method)
    t0 = time.perf_counter()
    sched = schedule_named(schedule, event.replan)
    loop = MPCLoop.for_race(event, toml, load_route(), forecast, settings, schedule=sched)
    controller = InProcessController(loop)
    controller.start()
    car = SimulatedCar(loop.problem, truth, telemetry_period_s=1.0 / hz, vehicle=true, sensor_noise=0.01, seed=seed)
    res = run_closed_loop(controller, car, follow_replans=schedule != "never")
    wall = time.perf_counter() - t0
    t1 = time.perf_counter()
    res.add_clairvoyant(clairvoyant_driving_time_h(replace(loop.problem, vehicle=true), truth))
    model = loop.estimator.learned()
    v = np.array([60.0, 75.0, 90.0]) / 3.6
    p_true = drive_power(v, 0.0, 0.0, true)[0]
    fitted = (drive_power(v, 0.0, 0.0, toml, correction=model.correction)[0] if model is not None
              else drive_power(v, 0.0, 0.0, toml)[0])
    return {"seed": seed, "month": month, "schedule": schedule, "bias": bias, "car_errors": errors, "hz": hz,
            "members": members, "risk_method": risk_method,
            "finished": res.finished, "reason": res.reason, "driving_time_h": res.driving_time_h,
            "clairvoyant_driving_time_h": res.clairvoyant_driving_time_h, "regret_pct": res.regret_pct,
            "min_soc": res.min_soc, "min_soc_km": res.min_soc_km, "below_floor_soc": res.below_floor_soc,
            "below_floor_reason": res.below_floor_reason, "replans": res.replans, "race_wall_s": wall,
            "clairvoyant_wall_s": time.perf_counter() - t1,
            "power_error_pct": (100.0 * (fitted / p_true - 1.0)).round(2).tolist(),
            "toml_power_error_pct": (100.0 * (drive_power(v, 0.0, 0.0, toml)[0] / p_true - 1.0)).round(2).tolist(),
            "sun_gain": None if model is None else model.sun_gain}


def _summary(rows: list[dict], soc_min: float) -> dict:
    out = {}
    key = lambda r: (r["schedule"], r["month"], f"bias {r['bias']:+g}", "car errors" if r["car_errors"] else "car as TOML",  # noqa: E731
                     f"{r['members']} members, truth held out, back-off {r['risk_method']}" if r["members"] else "forecast")
    for k in sorted({key(r) for r in rows}):
        sel = [r for r in rows if key(r) == k]
        regret = [r["regret_pct"] for r in sel if r["regret_pct"] is not None]
        out["/".join(k)] = {
            "races": len(sel), "finished": sum(r["finished"] for r in sel),
            "min_soc_worst": min(r["min_soc"] for r in sel),
            "floor_held": sum(r["min_soc"] >= soc_min - 0.005 for r in sel),
            "regret_mean_pct": statistics.fmean(regret) if regret else None,
            "regret_worst_pct": max(regret) if regret else None,
            "power_error_worst_pct": max(max(abs(x) for x in r["power_error_pct"]) for r in sel),
            "race_wall_median_s": statistics.median(r["race_wall_s"] for r in sel),
        }
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, default=4)
    ap.add_argument("--first-seed", type=int, default=0)
    ap.add_argument("--months", default="aug,oct")
    ap.add_argument("--schedules", default="event,daily")
    ap.add_argument("--biases", default="0", help="forecast biases, e.g. 0,0.2,-0.15 (0.2: truth 20 %% darker)")
    ap.add_argument("--car-errors", action="store_true", help="the real car is a seeded draw off its TOML")
    ap.add_argument("--no-learning", action="store_true", help="the loop as it was: the TOML and the forecast")
    ap.add_argument("--hz", type=float, default=0.1, help="telemetry rate while driving")
    ap.add_argument("--risk", type=float, default=0.95, help="risk_confidence of the loop's plans")
    ap.add_argument("--step-km", type=float, default=5.0, help="the grid (default: simulate's, 5 km)")
    ap.add_argument("--jobs", type=int, default=2, help="races at a time (processes)")
    ap.add_argument("--members", type=int, default=0,
                    help="an ensemble forecast of this many members, the truth a week drawn as they are, held out")
    ap.add_argument("--risk-methods", default="error_model",
                    help="the back-off's sun: error_model, members (an ensemble's), or both: error_model,members")
    args = ap.parse_args()
    from strategist.config import load_vehicle

    cases = [(s, m, sch, float(b), args.car_errors, rm) for rm in args.risk_methods.split(",")
             for sch in args.schedules.split(",") for m in args.months.split(",")
             for b in args.biases.split(",") for s in range(args.first_seed, args.first_seed + args.seeds)]
    kw = dict(hz=args.hz, risk=args.risk, step_km=args.step_km, learn=not args.no_learning, members=args.members)
    rows = []
    t0 = time.perf_counter()
    with ProcessPoolExecutor(args.jobs) as pool:
        futures = [pool.submit(race, *c[:5], risk_method=c[5], **kw) for c in cases]
        for i, f in enumerate(futures):
            r = f.result()
            rows.append(r)
            print(f"[{i + 1}/{len(cases)}] {r['schedule']} {r['month']} bias {r['bias']:+g} seed {r['seed']}"
                  f"{' members ' + str(r['members']) + ' back-off ' + r['risk_method'] if r['members'] else ''}"
                  f"{' car ' + json.dumps({k: round(v, 3) for k, v in r['car_errors'].items()}) if r['car_errors'] else ''}: "
                  f"{r['reason']}, min SoC {r['min_soc']:.3f}, regret "
                  f"{r['regret_pct'] if r['regret_pct'] is None else round(r['regret_pct'], 2)} %, power error "
                  f"{r['power_error_pct']} %, {r['race_wall_s']:.1f} s", file=sys.stderr, flush=True)
    print(json.dumps({"machine": {"cpus": os.cpu_count(), "python": platform.python_version()}, "jobs": args.jobs,
                      "step_km": args.step_km, "risk_confidence": args.risk, "learning": not args.no_learning,
                      "summary": _summary(rows, load_vehicle().battery.soc_min), "wall_s": time.perf_counter() - t0,
                      "cases": rows}))


if __name__ == "__main__":
    main()
