"""``strategist replay``: re-run the MPC of a recorded race log and compare."""

from __future__ import annotations

import json
import sys
from pathlib import Path

from ._inputs import add_nowcast_arguments


def add_parser(sub) -> None:
    p = sub.add_parser("replay", help="replay recorded race logs: re-plan as the service did and compare",
                       description="Re-run the MPC at every re-plan recorded in the MCAP logs (rotated files in "
                                   "order; a file cut short by a crash is read to its last complete record).")
    p.add_argument("logs", nargs="+", type=Path, help="MCAP files or directories of them")
    p.add_argument("--out", type=Path, help="write report.json and PNG plots here")
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    add_nowcast_arguments(p)  # default: the logged planner's
    p.set_defaults(run=run)


def run(args) -> int:
    from tqdm import tqdm

    from telemetry.replay import plot_replay, recorded_plans, replay_logs

    bar = tqdm(desc="telemetry", unit="rec", file=sys.stderr, disable=args.quiet, mininterval=0.5)

    def total(n: int) -> None:
        bar.total = n
        bar.refresh()

    report = replay_logs(args.logs, progress=bar.update, total=total, nowcast_window_h=args.nowcast_window_h,
                         nowcast_decay_h=args.nowcast_decay_h, learn=False if args.no_learning else None)
    bar.close()
    out = report.to_json()
    if args.out:
        args.out.mkdir(parents=True, exist_ok=True)
        (args.out / "report.json").write_text(json.dumps(out, indent=1))
        out["plots"] = [str(p) for p in plot_replay(report, recorded_plans(args.logs), args.out)]
    if args.json:
        print(json.dumps(out))
    else:
        print(f"{len(report.replans)} re-plans replayed from {len(report.files)} file(s); "
              f"messages {report.messages}")
        for r in report.replans:
            fd = "-" if r.finish_diff_s is None else f"{r.finish_diff_s:.1f} s"
            vd = "-" if r.max_speed_diff_kmh is None else f"{r.max_speed_diff_kmh:.2f} km/h"
            print(f"  {r.created_at}  km {r.start_km if r.start_km is not None else 0:7.1f}  {r.status_recorded:>10} "
                  f"-> {r.status_replayed:<10} finish diff {fd:>9}, max speed diff {vd}"
                  + (f" ({r.error})" if r.error else ""))
        print(f"max finish diff {report.max_finish_diff_s} s, max speed diff {report.max_speed_diff_kmh} km/h; "
              f"{report.wall_s:.1f} s ({report.solve_s:.1f} s solving)")
        for t in report.torn:
            print(f"  torn: {t}")
    return 0
