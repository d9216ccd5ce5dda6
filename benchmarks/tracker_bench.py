"""GPS tracker and fresh-process CLI benchmark: prints one JSON object.

- ``RouteTracker.track`` on the published 2017 survey (``../shared/data``; skipped when
  absent): 1 Hz fixes of a car at 60-100 km/h with 10 m of noise, fixes per second
  (median of ``--repeats``; goal > 1000/s, the service takes 1 Hz from a car);
- ``strategist evpcm time --distance-m 2000 --e0-j 1e8`` in a fresh process (imports included), wall seconds (goal < 5 s).

    python benchmarks/tracker_bench.py [--fixes 20000] [--repeats 5]
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
SHARED = Path(os.environ.get("STRATEGIST_SHARED_DATA", HERE.parents[1] / "shared" / "data"))


def bench_tracker(n: int, repeats: int) -> dict | None:
    from strategist.estimator.tracker import RouteTracker
    from strategist.model.route import load_route

    path = SHARED / "bwsc-route-2017.csv"
    if not path.is_file():
        return None
    route = load_route(path)
    rng = np.random.default_rng(1)
    speed = 60.0 / 3.6 + 40.0 / 3.6 * 0.5 * (1 + np.sin(np.arange(n) / 600.0))
    s = 10e3 + np.cumsum(speed)
    lat, lon = route.position_at(np.minimum(s, route.length_m - 1.0))
    lat = lat + rng.normal(0.0, 10.0 / 111e3, n)
    lon = lon + rng.normal(0.0, 10.0 / 100e3, n)
    times = np.arange(n, dtype=float)
    rates = []
    for _ in range(repeats):
        tracker = RouteTracker(route, noise_m=10.0)
        t0 = time.perf_counter()
        tracker.track(times, lat, lon)
        rates.append(n / (time.perf_counter() - t0))
    return {"fixes": n, "repeats": repeats, "fixes_per_s_median": statistics.median(rates),
            "fixes_per_s_min": min(rates), "goal_fixes_per_s": 1000.0}


def bench_cli(repeats: int) -> dict:
    walls = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        subprocess.run([sys.executable, "-m", "strategist.cli", "evpcm", "time", "--distance-m", "2000", "--e0-j", "1e8",
                        "--json"], check=True,
                       capture_output=True)
        walls.append(time.perf_counter() - t0)
    return {"command": "strategist evpcm time --distance-m 2000 --e0-j 1e8 --json", "repeats": repeats, "wall_s_median": statistics.median(walls),
            "wall_s_max": max(walls), "goal_s": 5.0}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--fixes", type=int, default=20000)
    ap.add_argument("--repeats", type=int, default=5)
    args = ap.parse_args(argv)
    out = {"benchmark": "tracker_bench",
           "machine": {"cpus": os.cpu_count(), "python": platform.python_version(), "platform": platform.platform()},
           "tracker": bench_tracker(args.fixes, args.repeats), "evpcm_cli": bench_cli(min(args.repeats, 3))}
    json.dump(out, sys.stdout, indent=1)
    print()
    return 0


if __name__ == "__main__":
    sys.exit(main())
