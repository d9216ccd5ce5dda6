"""The whole ``strategist plan`` command against its NLP: prints one JSON object.

Each case runs ``strategist plan --json`` in a fresh Python process ``--repeats`` times
(imports, route, sun tables, NLP build, constant-speed guess, IPOPT, forward check, risk,
output: what a user waits for) and reads the plan's own figures: the NLP's build (the
NumPy side and the CasADi graph, IPOPT's set-up) and its IPOPT solve. Reported per case:
the median wall and its spread, the median build + solve, and the ratio wall / (build +
solve), the goal being <= 1.5 on the defaults (issue 25 item 5). Cases:

- ``default``: the embedded defaults (3 km, August, clear sky);
- ``october``: the BWSC 2023 event (October dates);
- ``late``: the default event starting 4 days later, its last day unchanged: it cannot
  finish, and the goal is ``infeasible`` within 5 s, IPOPT never run (item 6);
- ``small-array``: a 1 m2 array, also infeasible.

The on-disk caches (compiled segment functions, the sun's positions on the route) are
those of the machine, warmed by a first run that is not counted; ``--cold-cache`` adds a
run with an empty cache folder, what a fresh install pays once.

    python benchmarks/command_bench.py [--cases default october late small-array] [--repeats 5] [--cold-cache]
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
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def _case_args(case: str, tmp: Path) -> list[str]:
    from strategist.config import default_config

    event, vehicle = default_config("event").read_text(), default_config("vehicle")
    if case == "default":
        return []
    if case == "october":
        return ["--event", str(ROOT / "configs" / "events" / "bwsc-2023.toml")]
    if case == "late":
        p = tmp / "late.toml"
        p.write_text(event.replace("start = 2025-08-24T08:30:00", "start = 2025-08-28T08:30:00"))
        return ["--event", str(p)]
    if case == "small-array":
        p = tmp / "small-array.toml"
        p.write_text(vehicle.read_text().replace("area_m2 = 6.0", "area_m2 = 1.0"))
        return ["--vehicle", str(p)]
    raise SystemExit(f"unknown case {case!r}")


def _run(args: list[str], env: dict | None = None) -> dict:
    t0 = time.perf_counter()
    r = subprocess.run([sys.executable, "-m", "strategist.cli", "plan", "--json", *args], capture_output=True,
                       text=True, env=env, cwd=ROOT)
    wall = time.perf_counter() - t0
    if r.returncode not in (0, 3):
        raise SystemExit(f"strategist plan {' '.join(args)} exited {r.returncode}: {r.stderr[-2000:]}")
    d = json.loads(r.stdout)
    return {"wall_s": wall, "status": d["status"], "iterations": d.get("iterations"),
            "build_s": d.get("build_time_s"), "solve_s": d.get("solve_time_s"),
            "message": d.get("message") if d["status"] == "infeasible" else None}


def _median(rows: list[dict], key: str) -> float | None:
    vals = [r[key] for r in rows if r[key] is not None]
    return statistics.median(vals) if vals else None


def bench_case(case: str, repeats: int, cold_cache: bool) -> dict:
    with tempfile.TemporaryDirectory() as d:
        tmp = Path(d)
        args = _case_args(case, tmp)
        out: dict = {"case": case}
        if cold_cache:
            env = {**os.environ, "STRATEGIST_CACHE": str(tmp / "cache")}
            out["cold_cache_wall_s"] = _run(args, env)["wall_s"]
        _run(args)  # warms the machine's caches (and the OS's file cache): not counted
        rows = [_run(args) for _ in range(repeats)]
    walls = [r["wall_s"] for r in rows]
    nlp = [r["build_s"] + r["solve_s"] for r in rows if r["build_s"] is not None and r["solve_s"] is not None]
    out.update({
        "status": rows[0]["status"], "iterations": rows[0]["iterations"],
        "wall_s_median": statistics.median(walls), "wall_s_spread": [min(walls), max(walls)],
        "build_s_median": _median(rows, "build_s"), "solve_s_median": _median(rows, "solve_s"),
        "nlp_s_median": statistics.median(nlp) if nlp else None,
        "wall_over_nlp": statistics.median(walls) / statistics.median(nlp) if nlp else None,
    })
    if rows[0]["message"]:
        out["message"] = rows[0]["message"][:300]
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--cases", nargs="+", default=["default", "october", "late", "small-array"])
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--cold-cache", action="store_true")
    a = ap.parse_args()
    t0, load0 = time.perf_counter(), os.getloadavg()
    cases = [bench_case(c, a.repeats, a.cold_cache) for c in a.cases]
    print(json.dumps({"benchmark": "command_bench", "cpus": os.cpu_count(), "python": platform.python_version(),
                      "repeats": a.repeats, "cases": cases,
                      "goals": {"default_wall_over_nlp": 1.5, "infeasible_wall_s": 5.0},
                      "wall_s": time.perf_counter() - t0, "load_average_start": load0,
                      "load_average_end": os.getloadavg()}, indent=1))


if __name__ == "__main__":
    main()
