"""Service benchmarks: prints one JSON object.

1. Warm re-plan: plan the race, then re-plan from the car's state one race day later
   with the SoC 5 % below the plan (MPC warm start from the previous solution), against a
   cold solve from that same state. Goals: under 1 s median, under 40 % of the cold
   iterations.
2. Ingestion: a real uvicorn server takes telemetry from ``--posters`` clients at
   ``--rate`` records/s in all (default 4 posters at 1 Hz each, as issue 26 measured)
   for ``--seconds`` while re-plans run back to back (solved in the service's worker
   process) and a forecast comes every ``--forecast-every`` seconds (10; read in the
   reader process, each one also a new NLP to build). Goals: telemetry p99 <= 50 ms,
   every forecast answered within 500 ms, zero records lost (all in the state and in
   the flight log). ``--runs`` servers in a row: the medians of their figures, and
   their spread (the machine's noise).

    python benchmarks/service_bench.py [--repeats 5] [--seconds 60] [--runs 3]
"""

from __future__ import annotations

import argparse
import datetime as dt
import json
import os
import statistics
import subprocess
import sys
import tempfile
import threading
import time
import warnings
from pathlib import Path

import numpy as np

warnings.filterwarnings("ignore", category=RuntimeWarning)


def warm_replan(repeats: int) -> dict:
    from strategist.config import load_event, load_vehicle
    from strategist.controller.mpc import Strategist
    from strategist.estimator.state import RaceState
    from strategist.model.route import load_route

    s = Strategist(load_event(), load_vehicle(), load_route(), check=False)
    first = s.replan()
    cal = s.problem.calendar
    plan = first.plan
    clock = plan.nodes.race_clock_h * 3600
    i = int(np.searchsorted(clock, cal.day_starts_s[1] + 900))  # day 2, a quarter of an hour in
    km = plan.nodes.distance_km[i]
    state = RaceState(time=cal.wall_time(clock[i])[0], distance_m=km * 1000, soc=plan.nodes.soc[i] - 0.05,
                      speed_ms=plan.nodes.speed_kmh[i] / 3.6,
                      stops_served=sum(1 for st in plan.control_stops if st.km < km - 0.01))
    times, iters = [], []
    for _ in range(repeats):
        s.warm_from(first.solution)  # warm from the day-1 plan every time
        t0 = time.perf_counter()
        res = s.replan(state)
        wall = time.perf_counter() - t0
        assert res.warm and res.plan.status == "optimal", res.plan.message
        times.append(res.solution.solve_time_s)
        iters.append(res.solution.iterations)
    initial = s.initial_state(state)
    # The cold solve from the same state starts where the strategist's own would: the
    # best constant speed (its cold guess).
    cold = s._ocp.solve_race(initial, s._cold_guess(initial, precise=False))
    return {"state": {"time": state.time.isoformat(), "km": km, "soc": state.soc},
            "warm_solve_s_median": statistics.median(times), "warm_solve_s_max": max(times),
            "warm_replan_wall_s_last": wall, "warm_iterations_median": statistics.median(iters),
            "cold_iterations": cold.iterations, "cold_solve_s": cold.solve_time_s,
            "iteration_ratio": statistics.median(iters) / cold.iterations, "goal_s": 1.0, "goal_ratio": 0.4}


def _forecast(route, sun: float) -> list[dict]:
    """An Open-Meteo-shaped forecast at 7 places along the route (hourly, a clear sky
    dimmed to ``sun``)."""
    import math

    times = [f"2025-08-{d:02d}T{h:02d}:00" for d in range(23, 32) for h in range(24)]
    sw = [sun * max(0.0, 900 * math.sin(math.pi * (h - 6.5) / 12)) for d in range(23, 32) for h in range(24)]
    sites = []
    for km in range(0, 3001, 500):
        lat, lon = route.position_at(km * 1000.0)
        sites.append({"latitude": float(lat), "longitude": float(lon), "utc_offset_seconds": 34200,
                      "timezone": "Australia/Darwin",
                      "hourly_units": {"time": "iso8601", "shortwave_radiation": "W/m²",
                                       "direct_normal_irradiance": "W/m²", "diffuse_radiation": "W/m²",
                                       "temperature_2m": "°C", "wind_speed_10m": "km/h", "wind_direction_10m": "°"},
                      "hourly": {"time": times, "shortwave_radiation": sw, "direct_normal_irradiance": [1.1 * x for x in sw],
                                 "diffuse_radiation": [0.2 * x for x in sw], "temperature_2m": [25.0] * len(times),
                                 "wind_speed_10m": [10.0] * len(times), "wind_direction_10m": [135.0] * len(times)}})
    return sites


def ingestion(seconds: float, rate: float, solving: bool = True, forecast_every_s: float = 10.0,
              posters: int = 4) -> dict:
    import httpx

    from strategist.model.route import load_route
    from telemetry import read_log

    tmp = Path(tempfile.mkdtemp())
    port = 8797
    env = {**os.environ, "STRATEGIST_WRITE_TOKEN": "w" * 32, "STRATEGIST_READ_TOKEN": "r" * 32}
    (tmp / "svc.toml").write_text("[service]\nstep_km = 3.0\n")
    proc = subprocess.Popen([sys.executable, "-m", "strategist.cli", "serve", "--port", str(port), "--config",
                             str(tmp / "svc.toml"), "--log-dir", str(tmp / "logs"), "--log-level", "warning"],
                            env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    url = f"http://127.0.0.1:{port}"
    try:
        for _ in range(300):
            try:
                if httpx.get(url + "/healthz", timeout=1).status_code == 200:
                    break
            except httpx.HTTPError:
                time.sleep(0.2)
        # The start-up plan (tables, NLP build, first solve) is not what is measured.
        reader = {"Authorization": "Bearer " + "r" * 32}
        for _ in range(600):
            if httpx.get(url + "/v1/plan", headers=reader, timeout=5).status_code == 200:
                break
            time.sleep(0.2)
        route = load_route()
        stop = threading.Event()
        solves = []

        def keep_solving():  # a solve is always running or queued
            c = httpx.Client(base_url=url, headers={"Authorization": "Bearer " + "w" * 32}, timeout=600)
            while not stop.is_set():
                t0 = time.perf_counter()
                c.post("/v1/replan", params={"wait": "true"})
                solves.append(time.perf_counter() - t0)

        forecast_ms: list[float] = []
        forecast_codes: list[int] = []

        def post_forecasts():  # a forecast every forecast_every_s, each timed
            w = httpx.Client(base_url=url, headers={"Authorization": "Bearer " + "w" * 32}, timeout=120)
            k = 0
            while not stop.wait(forecast_every_s):
                body = _forecast(route, 0.6 + 0.1 * (k % 4))
                a = time.perf_counter()
                resp = w.post("/v1/forecast", json=body)
                forecast_ms.append((time.perf_counter() - a) * 1e3)
                forecast_codes.append(resp.status_code)
                k += 1

        if solving:
            threading.Thread(target=keep_solving, daemon=True).start()
            if forecast_every_s > 0:
                threading.Thread(target=post_forecasts, daemon=True).start()
        t_start = dt.datetime(2025, 8, 23, 23, 0, tzinfo=dt.timezone.utc)
        n = int(seconds * rate)
        lat_ms, codes = [0.0] * n, [0] * n
        clients = [httpx.Client(base_url=url, headers={"Authorization": "Bearer " + "w" * 32}, timeout=30)
                   for _ in range(posters)]
        t0 = time.perf_counter()

        def send(k: int):  # open loop: record k is due at t0 + k / rate whatever the latency
            pause = t0 + k / rate - time.perf_counter()
            if pause > 0:
                time.sleep(pause)
            s = 16.7 * k / rate * 5  # the car's time runs 5x faster than the wall
            lat, lon = route.position_at(s)
            rec = {"time": (t_start + dt.timedelta(seconds=5 * k / rate)).isoformat(), "lat": float(lat),
                   "lon": float(lon), "speed_kmh": 60.0, "soc": 0.9}
            a = time.perf_counter()
            r = clients[k % len(clients)].post("/v1/telemetry", json=rec)
            lat_ms[k] = (time.perf_counter() - a) * 1e3
            codes[k] = r.status_code

        from concurrent.futures import ThreadPoolExecutor

        with ThreadPoolExecutor(max_workers=posters) as pool:
            list(pool.map(send, range(n)))
        elapsed = time.perf_counter() - t0
        stop.set()
        state = httpx.get(url + "/v1/state", headers={"Authorization": "Bearer " + "r" * 32}).json()
    finally:
        proc.terminate()
        proc.wait(timeout=60)
    logged = sum(1 for _ in read_log(tmp / "logs", topics=["/telemetry"]))
    lat = np.array(lat_ms)
    fc = np.array(forecast_ms) if forecast_ms else None
    forecasts = {"forecast_posts": len(forecast_ms),
                 "forecast_ok": int(sum(c == 200 for c in forecast_codes)),
                 "forecast_post_ms_p50": None if fc is None else float(np.percentile(fc, 50)),
                 "forecast_post_ms_max": None if fc is None else float(fc.max()), "goal_forecast_ms": 500.0}
    return {**forecasts, "records_sent": n, "rate_per_s": n / elapsed, "ok_responses": int(sum(c == 200 for c in codes)),
            "in_state": state["telemetry_count"], "in_log": logged, "lost": n - logged,
            "latency_ms_p50": float(np.percentile(lat, 50)), "latency_ms_p99": float(np.percentile(lat, 99)),
            "latency_ms_max": float(lat.max()), "replans_during": len(solves),
            "replan_wall_s_median": statistics.median(solves) if solves else None, "goal_p99_ms": 50.0}


def repeated(runs: int, **kwargs) -> dict:
    """``runs`` ingestion runs: each one's figures, their medians and their spread."""
    each = [ingestion(**kwargs) for _ in range(runs)]
    keys = ("latency_ms_p50", "latency_ms_p99", "latency_ms_max", "forecast_post_ms_p50", "forecast_post_ms_max")
    out = {"runs": each, "lost_total": sum(r["lost"] for r in each)}
    for k in keys:
        vals = [r[k] for r in each if r[k] is not None]
        if vals:
            out[k + "_median"] = statistics.median(vals)
            out[k + "_spread"] = [min(vals), max(vals)]
    out["goal_p99_ms"], out["goal_forecast_ms"] = 50.0, 500.0
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--seconds", type=float, default=60.0)
    ap.add_argument("--rate", type=float, default=4.0, help="records/s from all posters together")
    ap.add_argument("--posters", type=int, default=4)
    ap.add_argument("--runs", type=int, default=3)
    ap.add_argument("--skip-ingestion", action="store_true")
    ap.add_argument("--skip-warm", action="store_true")
    ap.add_argument("--no-solves", action="store_true", help="ingestion alone, no re-plans running (a baseline)")
    ap.add_argument("--forecast-every", type=float, default=10.0,
                    help="post a forecast every this many seconds (0: none)")
    args = ap.parse_args(argv)
    out = {"benchmark": "service_bench", "cpus": os.cpu_count()}
    if not args.skip_warm:
        out["warm_replan"] = warm_replan(args.repeats)
    if not args.skip_ingestion:
        out["ingestion"] = repeated(args.runs, seconds=args.seconds, rate=args.rate, solving=not args.no_solves,
                                    forecast_every_s=args.forecast_every, posters=args.posters)
    json.dump(out, sys.stdout, indent=1)
    print()
    return 0


if __name__ == "__main__":
    sys.exit(main())
