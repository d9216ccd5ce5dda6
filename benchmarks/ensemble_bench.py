"""Ensemble risk benchmark: a plan's speeds under hundreds of members, prints one JSON object.

An Open-Meteo Ensemble response of ``--members`` members (shortwave only, so each is
split by Erbs) at sites every 300 km along the embedded route, the race week; a speed
profile (the best constant speed's neighbourhood, 66 km/h) on the default 3 km grid,
driven forward once in 100 m steps (the plan's check) and then under every member by
:func:`strategist.simulator.ensemble.simulate_members`. Medians of ``--repeats`` of:

- reading the ensemble (``read_forecast``: parsing, the mean, each member's indices);
- the members' drive (what a plan's risk adds to its check; goal: hundreds of members
  in seconds);
- one full :func:`simulate_profile` under one member's own weather (what each member
  would cost done one by one), for comparison.

    python benchmarks/ensemble_bench.py [--members 300] [--repeats 3]
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import sys
import time
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE.parent / "tests"))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--members", type=int, default=300)
    ap.add_argument("--repeats", type=int, default=3)
    args = ap.parse_args()

    from ensemble_fixtures import daily_factors, openmeteo_ensemble
    from forecast_fixtures import SyntheticWeather, openmeteo_multi, route_sites
    import strategist as ss
    from strategist.config import PlannerSettings
    from strategist.model.problem import prepare
    from strategist.model.forecast import read_forecast
    from strategist.simulator.ensemble import simulate_members
    from strategist.simulator.forward import simulate_profile

    route = ss.load_route()
    sites = route_sites(route, 300.0)
    base = openmeteo_multi(SyntheticWeather(), sites, "2025-08-23", 9)
    body = openmeteo_ensemble(None, sites, "2025-08-23", 9, daily_factors(args.members, 9, seed=1, bias=0.95),
                              base=base)
    reads, drives, fulls = [], [], []
    for _ in range(args.repeats):
        t0 = time.perf_counter()
        weather = read_forecast(body)
        reads.append(time.perf_counter() - t0)
    p = prepare(ss.load_event(), ss.load_vehicle(), route, weather, PlannerSettings())
    v = np.minimum(p.grid.node_limit_ms, 66.0 / 3.6)
    fwd = simulate_profile(p.route, p.grid, p.calendar, weather, p.vehicle, v, start_soc=p.start_soc)
    for _ in range(args.repeats):
        t0 = time.perf_counter()
        runs = simulate_members(p.route, p.grid, p.calendar, weather, p.vehicle, fwd, start_soc=p.start_soc)
        drives.append(time.perf_counter() - t0)
    member = weather.member(args.members // 2)
    for _ in range(args.repeats):
        t0 = time.perf_counter()
        simulate_profile(p.route, p.grid, p.calendar, member, p.vehicle, v, start_soc=p.start_soc)
        fulls.append(time.perf_counter() - t0)
    floor = p.vehicle.battery.soc_min
    print(json.dumps({
        "members": args.members, "sites": len(sites), "grid_segments": p.grid.n_segments,
        "fine_steps": len(fwd.distance_m) - 1, "repeats": args.repeats,
        "read_s_median": statistics.median(reads), "read_s_all": reads,
        "members_drive_s_median": statistics.median(drives), "members_drive_s_all": drives,
        "one_full_simulation_s_median": statistics.median(fulls),
        "members_one_by_one_s_estimate": statistics.median(fulls) * args.members,
        "members_below_floor": int((runs.min_soc < floor).sum()),
        "python": platform.python_version(), "cpus": os.cpu_count(),
    }))


if __name__ == "__main__":
    main()
