"""Closed-loop races (issue 11): the robust MPC loop against truths it does not know.

Each case is one race of the library's loop (``MPCLoop`` + ``SimulatedCar``, no flight
log) under a seeded truth the benchmark makes itself: half-hourly clouds in latitude
bands that drift north over the days (moving in space and time), and a wind (a seeded
steady part and a slow swing) that the forecast lacks. The planner believes a Solcast
multi-site forecast of that sky made an hour late (its clouds arrive an hour after the
truth's) and 3 % optimistic, without wind, with P10 = 0.75 of its median. August (the
seed event) and October (the same event moved to 19 Oct). Every race is compared with
the plan made knowing the truth (regret). Prints one JSON object: per case, and per
schedule the mean and worst regret, the lowest SoC, how many finished.

    python benchmarks/closed_loop_bench.py [--seeds 10] [--schedules adaptive,daily] [--hz 0.1]
                                           [--risk 0.95] [--step-km 5] [--one-hz]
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
from pathlib import Path

import numpy as np
import pandas as pd

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE.parent / "tests"))
warnings.filterwarnings("ignore", category=RuntimeWarning)

MONTHS = {"aug": "2025-08-24", "oct": "2025-10-19"}


def truth_and_forecast(seed: int, first_day: str):
    """(truth, forecast weather) of one seed: see the module docstring."""
    from forecast_fixtures import SyntheticWeather, event_window, route_sites, solcast_multisite
    from strategist.model.forecast import read_forecast
    from strategist.model.route import load_route

    rng = np.random.default_rng(seed)
    t0 = pd.Timestamp(first_day, tz="Australia/Darwin").timestamp()
    period, cell, days = 1800.0, 1.0, 9
    n_t = int(days * 86400 / period) + 2
    lats = np.arange(-45.0, -5.0, cell)
    field = rng.uniform(0.55, 1.0, (len(lats), n_t))
    field[rng.uniform(size=field.shape) < 0.5] = 1.0
    drift = rng.uniform(0.5, 1.5) / 86400.0  # deg of latitude per second: clouds drift north

    def k(lat, lon, t):
        lat, t = np.broadcast_arrays(np.asarray(lat, float), np.asarray(t, float))
        i = np.clip(((lat - lats[0] - drift * (t - t0)) / cell).astype(int), 0, len(lats) - 1)
        j = np.clip(((t - t0) / period).astype(int), 0, n_t - 1)
        return field[i, j]

    u0, v0 = rng.normal(0.0, 1.5, 2)
    phase = rng.uniform(0, 2 * np.pi)

    def wind_uv(lat, lon, t):
        swing = np.sin(2 * np.pi * (t - t0) / (2.5 * 86400.0) + phase)
        return u0 + 1.0 * swing, v0 + 0.5 * swing

    truth = SyntheticWeather(k=k, wind_uv=wind_uv, name=f"moving clouds and wind (seed {seed})")
    believed = SyntheticWeather(k=lambda lat, lon, t: np.minimum(1.0, 1.03 * k(lat, lon, np.asarray(t) - 3600.0)),
                                name="forecast: an hour late, 3 % optimistic, no wind")
    start, end = event_window(first_day, str((pd.Timestamp(first_day) + pd.Timedelta(days=days - 1)).date()))
    forecast = read_forecast(solcast_multisite(believed, route_sites(load_route(), 150.0), start, end))
    return truth, forecast


def race(seed: int, month: str, schedule: str, *, hz: float, risk: float, step_km: float) -> dict:
    from strategist.config import PlannerSettings, load_event, load_vehicle
    from strategist.controller.loop import SCHEDULES, MPCLoop
    from strategist.model.route import load_route
    from strategist.simulator.car import SimulatedCar
    from strategist.simulator.closed_loop import InProcessController, clairvoyant_driving_time_h, run_closed_loop

    first = MONTHS[month]
    event = load_event()
    begin = pd.Timestamp(first)
    event = event.model_copy(update={"start": begin.replace(hour=8, minute=30).to_pydatetime(),
                                     "last_day": (begin + pd.Timedelta(days=7)).date()})
    truth, forecast = truth_and_forecast(seed, first)
    t0 = time.perf_counter()
    loop = MPCLoop.for_race(event, load_vehicle(), load_route(), forecast,
                            PlannerSettings(step_km=step_km, risk_confidence=risk), schedule=SCHEDULES[schedule])
    controller = InProcessController(loop)
    controller.start()
    car = SimulatedCar(loop.problem, truth, telemetry_period_s=1.0 / hz)
    res = run_closed_loop(controller, car, follow_replans=schedule != "never")
    wall = time.perf_counter() - t0
    t1 = time.perf_counter()
    res.add_clairvoyant(clairvoyant_driving_time_h(loop.problem, truth))
    return {"seed": seed, "month": month, "schedule": schedule, "hz": hz, "risk_confidence": risk,
            "finished": res.finished, "reason": res.reason, "driving_time_h": res.driving_time_h,
            "clairvoyant_driving_time_h": res.clairvoyant_driving_time_h, "regret_pct": res.regret_pct,
            "min_soc": res.min_soc, "min_soc_km": res.min_soc_km, "replans": res.replans, "race_wall_s": wall,
            "clairvoyant_wall_s": time.perf_counter() - t1}


def _summary(rows: list[dict], soc_min: float) -> dict:
    out = {}
    for key in sorted({(r["schedule"], r["month"], r["hz"]) for r in rows}):
        sel = [r for r in rows if (r["schedule"], r["month"], r["hz"]) == key]
        regret = [r["regret_pct"] for r in sel if r["regret_pct"] is not None]
        out["/".join(map(str, key))] = {
            "races": len(sel), "finished": sum(r["finished"] for r in sel),
            "min_soc_worst": min(r["min_soc"] for r in sel),
            "floor_held": sum(r["min_soc"] >= soc_min - 0.005 for r in sel),
            "regret_mean_pct": statistics.fmean(regret) if regret else None,
            "regret_worst_pct": max(regret) if regret else None,
            "race_wall_median_s": statistics.median(r["race_wall_s"] for r in sel),
        }
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, default=10)
    ap.add_argument("--months", default="aug,oct")
    ap.add_argument("--schedules", default="adaptive,daily")
    ap.add_argument("--hz", type=float, default=0.1, help="telemetry rate while driving")
    ap.add_argument("--risk", type=float, default=0.95, help="risk_confidence of the loop's plans")
    ap.add_argument("--step-km", type=float, default=5.0, help="the grid (default: simulate's, 5 km)")
    ap.add_argument("--one-hz", action="store_true",
                    help="also race seed 0 in August at 1 Hz (the service's rate), on the first schedule")
    args = ap.parse_args()
    from strategist.config import load_vehicle

    rows = []
    t0 = time.perf_counter()
    cases = [(s, m, sch, args.hz) for sch in args.schedules.split(",") for m in args.months.split(",")
             for s in range(args.seeds)]
    if args.one_hz:
        cases.append((0, "aug", args.schedules.split(",")[0], 1.0))
    for i, (seed, month, schedule, hz) in enumerate(cases):
        rows.append(race(seed, month, schedule, hz=hz, risk=args.risk, step_km=args.step_km))
        r = rows[-1]
        print(f"[{i + 1}/{len(cases)}] {schedule} {month} seed {seed} {hz:g} Hz: {r['reason']}, min SoC "
              f"{r['min_soc']:.3f}, regret {r['regret_pct'] if r['regret_pct'] is None else round(r['regret_pct'], 2)} %"
              f", {r['race_wall_s']:.1f} s", file=sys.stderr, flush=True)
    print(json.dumps({"machine": {"cpus": os.cpu_count(), "python": platform.python_version()},
                      "step_km": args.step_km, "risk_confidence": args.risk,
                      "summary": _summary(rows, load_vehicle().battery.soc_min), "wall_s": time.perf_counter() - t0,
                      "cases": rows}))


if __name__ == "__main__":
    main()
