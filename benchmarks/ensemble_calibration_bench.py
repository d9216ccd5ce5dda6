"""Is an ensemble's stated risk the risk? Leave-one-out over the members; prints one JSON object.

For each seed, ``--members`` weeks drawn alike (``tests/closed_loop_cases.py``
``ensemble_weeks``: shared clouds a forecast knows, clouds of their own, a day-to-day
brightness of their own) make a table of members. In turn each member is held out and
is the truth: the plan is made on the others (their mean, 10 km grid, open loop: the
back-off guards the whole race), states its probability of going below the SoC floor
(the share of those members its speeds fail in), and is then driven under the held-out
member by a full forward simulation (``simulate_profile``, not the members' fast drive).
Per plan kind, the mean stated probability against the observed frequency of breaches
(acceptance: within 10 points), and the error model's own stated probability beside.

Plan kinds (``--kinds``): ``nominal`` (the floor as it is: a plan on the mean runs down
to it), ``members`` (``risk_method = "members"``, the floor held in ``--share`` of the
members), ``error_model`` (the Gaussian back-off at ``--share``, its sun the members'
P10 period by period).

    python benchmarks/ensemble_calibration_bench.py [--seeds 2] [--members 12] [--share 0.8]
                                                     [--kinds nominal,members,error_model] [--jobs 2]
"""

from __future__ import annotations

import argparse
import copy
import json
import os
import platform
import statistics
import sys
import time
import warnings
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
FIRST_DAY = "2025-08-24"


def _setup():
    sys.path.insert(0, str(HERE.parent / "tests"))
    warnings.filterwarnings("ignore", category=RuntimeWarning)


def held_out(table: dict, i: int, kind: str, share: float) -> dict:
    """Plan on every member of ``table`` but ``i``, drive it under member ``i``."""
    _setup()
    import pandas as pd

    import strategist as ss
    from strategist.config import PlannerSettings
    from strategist.model.forecast import read_forecast
    from strategist.model.problem import prepare
    from strategist.simulator.forward import simulate_profile

    others = {"members": [m for j, m in enumerate(table["members"]) if j != i]}
    truth = read_forecast(copy.deepcopy(table)).member(i)  # the member as a weather of its own
    forecast = read_forecast(copy.deepcopy(others))
    event, vehicle, route = ss.load_event(), ss.load_vehicle(), ss.load_route()
    begin = pd.Timestamp(FIRST_DAY)
    event = event.model_copy(update={"start": begin.replace(hour=8, minute=30).to_pydatetime(),
                                     "last_day": (begin + pd.Timedelta(days=7)).date()})
    extra = {"nominal": {}, "members": {"risk_confidence": share, "risk_method": "members"},
             "error_model": {"risk_confidence": share}}[kind]
    settings = PlannerSettings(step_km=10.0, risk_horizon_h=240.0, **extra)
    t0 = time.perf_counter()
    plan = ss.plan_race(event, vehicle, route, forecast, settings, baseline=False)
    wall = time.perf_counter() - t0
    p = prepare(event, vehicle, route, forecast, settings)
    floor = vehicle.battery.soc_min
    out = {"held_out": i, "kind": kind, "status": plan.status, "plan_wall_s": wall}
    if plan.risk is None or plan.risk.members is None:
        return out
    v = np.asarray(plan.nodes.speed_kmh, dtype=float) / 3.6
    run = simulate_profile(p.route, p.grid, p.calendar, truth, p.vehicle, v, start_soc=p.start_soc)
    lowest = min([run.min_soc] + [c.soc_evening for c in run.camps])
    out.update(stated_members=plan.risk.members.probability_below_floor,
               stated_error_model=plan.risk.probability_below_floor, breached=bool(lowest < floor - 1e-9),
               truth_lowest_soc=float(lowest), driving_time_h=plan.driving_time_h,
               max_backoff_soc=plan.risk.max_backoff_soc)
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, default=2)
    ap.add_argument("--first-seed", type=int, default=0)
    ap.add_argument("--members", type=int, default=12)
    ap.add_argument("--share", type=float, default=0.8)
    ap.add_argument("--kinds", default="nominal,members,error_model")
    ap.add_argument("--jobs", type=int, default=2)
    args = ap.parse_args()
    _setup()
    from closed_loop_cases import ensemble_weeks, member_table

    t0 = time.perf_counter()
    rows = []
    for seed in range(args.first_seed, args.first_seed + args.seeds):
        table = member_table(ensemble_weeks(seed, FIRST_DAY, args.members), FIRST_DAY)
        with ProcessPoolExecutor(args.jobs) as pool:
            jobs = [(k, i) for k in args.kinds.split(",") for i in range(args.members)]
            for (k, i), r in zip(jobs, pool.map(held_out, [table] * len(jobs), [i for _, i in jobs],
                                                [k for k, _ in jobs], [args.share] * len(jobs))):
                r["seed"] = seed
                rows.append(r)
                print(f"seed {seed} {k} held out {i}: {r['status']}, stated {r.get('stated_members')}, "
                      f"breached {r.get('breached')}, lowest {r.get('truth_lowest_soc')}", file=sys.stderr, flush=True)
    summary = {}
    for kind in args.kinds.split(","):
        sel = [r for r in rows if r["kind"] == kind and "breached" in r]
        if not sel:
            continue
        stated = statistics.fmean(r["stated_members"] for r in sel)
        observed = statistics.fmean(float(r["breached"]) for r in sel)
        summary[kind] = {"plans": len(sel), "stated_probability_members": stated,
                         "stated_probability_error_model": statistics.fmean(r["stated_error_model"] for r in sel),
                         "observed_frequency": observed, "difference_points": 100.0 * (stated - observed),
                         "driving_time_h_mean": statistics.fmean(r["driving_time_h"] for r in sel),
                         "truth_lowest_soc_min": min(r["truth_lowest_soc"] for r in sel)}
    print(json.dumps({"machine": {"cpus": os.cpu_count(), "python": platform.python_version()},
                      "members": args.members, "share": args.share, "summary": summary,
                      "wall_s": time.perf_counter() - t0, "cases": rows}))


if __name__ == "__main__":
    main()
