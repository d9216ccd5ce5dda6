"""``strategist sweep``: a design study or Monte-Carlo race from a study file, on Dask."""

from __future__ import annotations

import json
import sys
from pathlib import Path


def add_parser(sub) -> None:
    p = sub.add_parser("sweep", help="run a study (every combination of [vary]: plans or closed-loop races) "
                                     "on Dask",
                       description="Expand STUDY.toml into cases (every combination of its [vary] values), run "
                                   "them on a Dask cluster and write DIR/results.parquet (one row per case) and "
                                   "DIR/summary.png. Rerunning with the same --out skips the cases already there.")
    p.add_argument("study", type=Path, metavar="STUDY.toml",
                   help="the study file (see docs/STUDIES.md: mode, [base], [vary])")
    p.add_argument("--out", type=Path, required=True, metavar="DIR",
                   help="directory of results.parquet and summary.png")
    where = p.add_mutually_exclusive_group()
    where.add_argument("--workers", type=int, metavar="N",
                       help="a LocalCluster of N single-threaded worker processes (default: one per core)")
    where.add_argument("--scheduler", metavar="ADDRESS",
                       help="an existing Dask cluster instead, e.g. tcp://10.0.0.5:8786 (`dask scheduler`, "
                            "`dask worker ADDRESS` on each machine, with the strategist installed)")
    p.add_argument("--retry-failed", action="store_true", help="also rerun the cases recorded as failed")
    p.add_argument("--json", action="store_true", help="print one JSON object: cases, ok, failed, wall_s, ...")
    p.add_argument("--quiet", action="store_true", help="no progress bar on stderr")
    p.set_defaults(run=run)


def run(args) -> int:
    """Exit 0 when every case has a result (whatever its plan status), 1 when some failed
    (no result: an error or a dead worker; the results say why), 2 bad input."""
    from strategist.errors import InputError
    from strategist.studies import load_study, run_study

    study = load_study(args.study)
    try:
        report = run_study(study, args.out, workers=args.workers, scheduler=args.scheduler,
                           retry_failed=args.retry_failed, progress=not args.quiet, race_fn=_run_race_case)
    except OSError as exc:  # an output directory or file that cannot be written
        raise InputError(exc.strerror or str(exc), source=exc.filename) from exc
    if args.json:
        print(json.dumps(report.to_json()))
    else:
        line = ", ".join(f"{n} {s}" for s, n in sorted(report.statuses.items()))
        print(f"{report.cases} cases ({report.skipped} already done, {report.ran} run) in {report.wall_s:.1f} s on "
              f"{report.workers} workers: {line}")
        print(f"results: {report.results}" + (f"; plot: {report.summary}" if report.summary else ""))
    if report.failed:
        print(f"strategist sweep: {report.failed} cases failed (status 'failed' in {report.results}; "
              "--retry-failed reruns them)", file=sys.stderr)
    return 1 if report.failed else 0


def _run_race_case(event, vehicle, route, forecast_body, truth, **options):
    """The one place a study calls the closed loop: ``service.simulator.simulate_race``
    today (imported here, lazily: the planning library does not import the service)."""
    from service.runtime import RaceInputs
    from service.simulator import simulate_race

    return simulate_race(RaceInputs(event, vehicle, route, forecast_body), truth, **options)
