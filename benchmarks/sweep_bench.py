"""Benchmark of ``strategist sweep`` on Dask: prints one JSON object.

A plan study (``--cases``: 6, three pack sizes x two start dates on the default event;
or more, pack sizes x up to 10 car masses, e.g. 200; ``--step-km`` grid) is run:

- in one process, the cases one after another (``run_case``, inputs built once), in a
  fresh Python process so that its wall time includes the imports a worker also pays;
- by ``run_study`` on a LocalCluster of 1 worker and of 2 workers (cluster start-up,
  workers' imports and all included: what a user waits for).

Reports each wall time, the ratio 2 workers / 1 worker (goal <= 0.6 on 2 cores), the
Dask overhead per case against the one-process run ((1-worker wall - one-process wall) /
cases), the LocalCluster's start-up alone, and whether the three runs agree (statuses,
driving times within 1e-6 relative). ``other_processes_cores``: the CPU the rest of the
machine took during each run (cores of 2): a shared machine's figures are only fair where
it is near 0.

    python benchmarks/sweep_bench.py [--step-km 6] [--repeats 1] [--cases 200] [--skip-one-process]
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import subprocess
import sys
import tempfile
import time
import warnings
from pathlib import Path

import numpy as np

warnings.filterwarnings("ignore", category=RuntimeWarning)

STUDY = """\
mode = "plan"
[base]
step_km = {step_km}
[vary]
"vehicle.battery.energy_j" = [{packs}]
"{second}" = [{values}]
"""


def _study(step_km: float, cases: int) -> str:
    """A plan study of ``cases`` cases: 6, the three pack sizes x two start dates the
    benchmark always had; more: pack sizes 9-14.4 MJ x car masses 260-350 kg (the same
    race calendar in every case, so every case costs about the same)."""
    if cases == 6:
        return STUDY.format(step_km=step_km, packs="9.0e6, 1.08e7, 1.44e7", second="event.start",
                            values="2025-08-24T08:30:00, 2025-08-26T08:30:00")
    n_mass = max(1, min(10, cases // 2))
    if cases % n_mass:
        raise SystemExit(f"--cases {cases}: not a multiple of {n_mass} masses")
    packs, masses = np.linspace(9.0e6, 1.44e7, cases // n_mass), np.linspace(260.0, 350.0, n_mass)
    return STUDY.format(step_km=step_km, packs=", ".join(f"{x:.6g}" for x in packs), second="vehicle.body.mass_kg",
                        values=", ".join(f"{x:.1f}" for x in masses))


SERIAL = """\
import json, sys, time, warnings
t0 = time.perf_counter()
warnings.filterwarnings("ignore", category=RuntimeWarning)
from strategist.studies import load_study
from strategist.studies.cases import run_case
study = load_study(sys.argv[1])
rows = [run_case(c) for c in study.cases]
print(json.dumps({"wall_s": time.perf_counter() - t0,
                  "rows": [[c.case_id, r["status"], r["driving_time_h"]] for c, r in zip(study.cases, rows)]}))
"""


class _OtherLoad:
    """The CPU the rest of the machine used while a phase ran, in cores (Linux): the busy
    time in /proc/stat less this process's and its children's (the workers')."""

    def __enter__(self):
        self.t0, self.busy0, self.own0 = time.perf_counter(), self._busy_s(), self._own_s()
        return self

    def __exit__(self, *exc):
        wall = time.perf_counter() - self.t0
        self.cores = max(0.0, (self._busy_s() - self.busy0) - (self._own_s() - self.own0)) / wall if wall else 0.0

    @staticmethod
    def _busy_s() -> float:
        try:
            with open("/proc/stat") as f:
                v = [float(x) for x in f.readline().split()[1:]]
        except OSError:
            return 0.0
        return (sum(v[:8]) - v[3] - v[4]) / os.sysconf("SC_CLK_TCK")

    @staticmethod
    def _own_s() -> float:
        t = os.times()
        return t.user + t.system + t.children_user + t.children_system


def _serial(study_path: Path) -> dict:
    out = subprocess.run([sys.executable, "-c", SERIAL, str(study_path)], capture_output=True, text=True, check=True)
    return json.loads(out.stdout)


def _dask(study_path: Path, workers: int) -> dict:
    from strategist.studies import load_study, run_study

    with tempfile.TemporaryDirectory() as d:
        t0 = time.perf_counter()
        report = run_study(load_study(study_path), Path(d) / "out", workers=workers, progress=False, plot=False)
        wall = time.perf_counter() - t0
        import pyarrow.parquet as pq

        rows = [[r["case_id"], r["status"], r["driving_time_h"]] for r in pq.read_table(report.results).to_pylist()]
    return {"wall_s": wall, "rows": rows, "failed": report.failed}


def _cluster_start_s(workers: int) -> float:
    import logging

    from distributed import Client, LocalCluster

    t0 = time.perf_counter()
    with LocalCluster(n_workers=workers, threads_per_worker=1, processes=True, dashboard_address=None,
                      silence_logs=logging.ERROR) as cluster, Client(cluster) as client:
        client.wait_for_workers(workers)
        return time.perf_counter() - t0


def _agree(a: list, b: list) -> bool:
    return len(a) == len(b) and all(x[0] == y[0] and x[1] == y[1] and (
        x[2] is None and y[2] is None or abs(x[2] - y[2]) <= 1e-6 * abs(x[2])) for x, y in zip(a, b))


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--step-km", type=float, default=6.0)
    ap.add_argument("--repeats", type=int, default=1)
    ap.add_argument("--cases", type=int, default=6, help="plan cases (6, or a multiple of 10 from 20)")
    ap.add_argument("--skip-one-process", action="store_true", help="no one-process run (no overhead figure)")
    args = ap.parse_args(argv)
    with tempfile.TemporaryDirectory() as d:
        study = Path(d) / "study.toml"
        study.write_text(_study(args.step_km, args.cases))
        serial: list[dict] = []
        one: list[dict] = []
        two: list[dict] = []
        others: dict[str, list[float]] = {"one_process": [], "one_worker": [], "two_workers": []}
        phases = [("one_worker", one, lambda: _dask(study, 1)), ("two_workers", two, lambda: _dask(study, 2))]
        if not args.skip_one_process:
            phases.insert(0, ("one_process", serial, lambda: _serial(study)))
        for _ in range(args.repeats):
            for name, runs, fn in phases:
                with _OtherLoad() as load:
                    runs.append(fn())
                others[name].append(load.cores)
        start = _cluster_start_s(2)
    cases = len(one[0]["rows"])
    w1, w2 = (statistics.median(r["wall_s"] for r in runs) for runs in (one, two))
    s = statistics.median(r["wall_s"] for r in serial) if serial else None
    out = {
        "benchmark": "sweep_bench",
        "machine": {"cpus": os.cpu_count(), "python": platform.python_version(), "platform": platform.platform(),
                    "load_average_1min_at_end": os.getloadavg()[0]},
        "step_km": args.step_km,
        "cases": cases,
        "repeats": args.repeats,
        "one_process_wall_s": s,
        "one_worker_wall_s": w1,
        "two_workers_wall_s": w2,
        "two_over_one": w2 / w1,
        "goal_two_over_one": 0.6,
        "overhead_per_case_s": None if s is None else (w1 - s) / cases,
        "local_cluster_start_s": start,
        "per_case_s_one_process": None if s is None else s / cases,
        "per_case_s_one_worker": w1 / cases,
        "per_case_s_two_workers": w2 / cases,
        "other_processes_cores": {k: round(statistics.median(v), 2) for k, v in others.items() if v},
        "failed": sum(r["failed"] for r in one + two),
        "statuses": {st: sum(r[1] == st for r in one[0]["rows"]) for st in sorted({r[1] for r in one[0]["rows"]})},
        "results_agree": all(_agree((serial or one)[0]["rows"], r["rows"]) for r in one + two),
        "driving_time_h": [r[2] for r in (serial or one)[0]["rows"]] if cases <= 20 else None,
    }
    json.dump(out, sys.stdout, indent=1)
    print()
    return 0


if __name__ == "__main__":
    sys.exit(main())
