"""Replay benchmark: prints one JSON object.

Simulates a full race in closed loop with 1 Hz telemetry (about five days of it: ~150k
records plus their GPS fixes), then replays the log with ``strategist replay``'s engine
and times it. Goal (issue 6): replay under 60 s plus the solve time of its re-plans.

    python benchmarks/replay_bench.py [--hz 1] [--step-km 3] [--repeats 3]
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
import tempfile
import time
import warnings
from pathlib import Path

warnings.filterwarnings("ignore")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--hz", type=float, default=1.0)
    ap.add_argument("--step-km", type=float, default=3.0)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--replan", default="daily")
    args = ap.parse_args(argv)

    from service.runtime import RaceInputs
    from service.simulator import simulate_race
    from strategist.config import load_event, load_vehicle
    from strategist.model.route import load_route
    from strategist.simulator.perturbed import PerturbedWeather
    from telemetry.replay import replay_logs

    tmp = Path(tempfile.mkdtemp())
    log = tmp / "race.mcap"
    t0 = time.perf_counter()
    # A truth close to the forecast, so the race runs its five days.
    truth = PerturbedWeather(seed=1, cloud_depth=0.03, wind_ms=0.3)
    sim = simulate_race(RaceInputs(load_event(), load_vehicle(), load_route()), truth,
                        replan=args.replan, log_path=log, step_km=args.step_km, telemetry_period_s=1.0 / args.hz)
    t_sim = time.perf_counter() - t0
    runs = []
    for _ in range(args.repeats):
        rep = replay_logs(log)
        runs.append({"wall_s": rep.wall_s, "solve_s": rep.solve_s, "replan_s": rep.replan_s,
                     "other_s": rep.wall_s - rep.replan_s,
                     "replans": len(rep.replans), "max_finish_diff_s": rep.max_finish_diff_s,
                     "max_speed_diff_kmh": rep.max_speed_diff_kmh})
    out = {
        "benchmark": "replay_bench", "cpus": os.cpu_count(), "telemetry_hz": args.hz,
        "log_mb": log.stat().st_size / 1e6, "messages": rep.messages, "simulate_s": t_sim,
        "simulation": {k: sim.to_json()[k] for k in ("finished", "driving_time_h", "min_soc", "replans")},
        "replay_wall_s_median": statistics.median(r["wall_s"] for r in runs),
        "replay_solve_s_median": statistics.median(r["solve_s"] for r in runs),
        "replay_replans_s_median": statistics.median(r["replan_s"] for r in runs),
        "replay_other_s_median": statistics.median(r["other_s"] for r in runs),
        "goal": "other_s (replay wall time less its re-plans) < 60", "runs": runs,
    }
    json.dump(out, sys.stdout, indent=1)
    print()
    return 0


if __name__ == "__main__":
    sys.exit(main())
