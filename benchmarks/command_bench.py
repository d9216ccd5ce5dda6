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
- ``small-array``: a 1 m2 array, also infeasible;
- ``plain-opti``: not the command, a plain CasADi Opti NLP of the default's size and
  kind (:func:`plain_nlp`), built and solved in a fresh process: the other cases'
  ``wall_over_plain_nlp`` is their wall over its build + solve (issue 25's measure).

The on-disk caches (compiled segment functions, the sun's positions on the route) are
those of the machine, warmed by a first run that is not counted; ``--cold-cache`` adds a
run with an empty cache folder, what a fresh install pays once.

    python benchmarks/command_bench.py [--cases plain-opti default october late small-array] [--repeats 5]
                                       [--cold-cache]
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


PLAIN = """\
import json, sys, time, warnings
warnings.filterwarnings("ignore")
t0 = time.perf_counter()
import casadi as ca
import numpy as np
from strategist.config import PlannerSettings
from strategist.model.problem import load_race, prepare
event, car, route = load_race(None, None, None)
g = prepare(event, car, route, settings=PlannerSettings()).grid
t_in = time.perf_counter()
n = g.n_segments
h, slope = g.seg_length_m.reshape(1, -1), g.seg_slope.reshape(1, -1)  # rows: CasADi's vectors are columns
vmax = np.minimum(g.node_limit_ms[1:], 130 / 3.6).reshape(1, -1)
m, cda, crr, area, eta, e_pack = 300.0, 0.19, 0.004, 6.0, 0.24, 3.0e3 * 3600
opti = ca.Opti()
X = opti.variable(5, n + 1)  # t, E = v^2 / 2, soc, eps_lo, eps_hi per node
U = opti.variable(3, n)  # traction and braking acceleration, drag force
t, E, soc, lo, hi = (X[i, :] for i in range(5))
ap, am, fd = U[0, :], U[1, :], U[2, :]
vbar = 0.5 * (ca.sqrt(2 * E[:-1]) + ca.sqrt(2 * E[1:]))
dt = t[1:] - t[:-1]
tod = ca.fmod(8.5 * 3600 + 0.5 * (t[:-1] + t[1:]), 86400.0)
sun = 1000.0 * ((1 - ca.cos(2 * np.pi * (tod - 6 * 3600) / 86400.0)) / 2) ** 2 * area * eta
opti.subject_to(E[1:] - E[:-1] == h * (ap + am - fd / m - 9.81 * (slope + crr)))  # 1
opti.subject_to(dt == h / vbar)  # 2
opti.subject_to(fd == 0.5 * 1.17 * cda * vbar ** 2)  # 3
opti.subject_to(soc[1:] - soc[:-1] == (sun - m * ap * vbar / 0.97 - m * am * vbar * 0.6 - 50.0) * dt / e_pack)  # 4
opti.subject_to(soc[1:] + lo[1:] >= 0.15)  # 5
opti.subject_to(soc[1:] - hi[1:] <= 1.0)  # 6
opti.subject_to(m * ap * vbar <= 5000.0)  # 7
opti.subject_to(vbar <= vmax)  # 8
opti.subject_to(opti.bounded(0, ap, 2.0)); opti.subject_to(opti.bounded(-2.0, am, 0))
opti.subject_to(opti.bounded(0.0, lo, 1.0)); opti.subject_to(opti.bounded(0.0, hi, 1.0))
opti.subject_to(opti.bounded(1.0, E, 0.5 * (130 / 3.6) ** 2))
opti.subject_to(t[0] == 0); opti.subject_to(E[0] == 1.0); opti.subject_to(soc[0] == 0.95)
v0 = 20.0
opti.set_initial(E, v0 ** 2 / 2); opti.set_initial(t, np.concatenate([[0], np.cumsum(h / v0)]).reshape(1, -1))
opti.set_initial(soc, 0.6); opti.set_initial(fd, 0.5 * 1.17 * cda * v0 ** 2)
opti.minimize(t[-1] + 100.0 * ca.sum2(lo + hi))
opti.solver("ipopt", {"print_time": False}, {"print_level": 0, "sb": "yes", "max_iter": 1000})
t_built = time.perf_counter()
sol = opti.solve_limited()
stats = opti.stats()
print(json.dumps({"wall_s": time.perf_counter() - t0, "build_s": t_built - t_in, "solve_s": time.perf_counter() - t_built,
                  "iterations": stats["iter_count"], "status": stats["return_status"],
                  "variables": opti.nx, "constraints": opti.ng}))
"""


def plain_nlp(repeats: int) -> dict:
    """A plain CasADi Opti NLP of the default's size and kind, in a fresh process: the
    same grid (its segments, slopes and limits), the same eight variables and eight
    constraints a segment, simpler physics (a smooth sun, no nights or stops), IPOPT's
    exact Hessian by CasADi's AD; its build and solve (what "a plain NLP solve of the
    same size" costs here)."""
    rows = []
    for _ in range(repeats):
        r = subprocess.run([sys.executable, "-c", PLAIN], capture_output=True, text=True, cwd=ROOT)
        if r.returncode:
            raise SystemExit(f"the plain NLP failed: {r.stderr[-2000:]}")
        rows.append(json.loads(r.stdout.strip().splitlines()[-1]))
    nlp = [x["build_s"] + x["solve_s"] for x in rows]
    return {"case": "plain-opti", "status": rows[0]["status"], "iterations": rows[0]["iterations"],
            "variables": rows[0]["variables"], "constraints": rows[0]["constraints"],
            "nlp_s_median": statistics.median(nlp), "nlp_s_spread": [min(nlp), max(nlp)],
            "wall_s_median": statistics.median(x["wall_s"] for x in rows)}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--cases", nargs="+", default=["plain-opti", "default", "october", "late", "small-array"])
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--cold-cache", action="store_true")
    a = ap.parse_args()
    t0, load0 = time.perf_counter(), os.getloadavg()
    cases = [plain_nlp(a.repeats) if c == "plain-opti" else bench_case(c, a.repeats, a.cold_cache) for c in a.cases]
    plain = next((c for c in cases if c["case"] == "plain-opti"), None)
    for c in cases:
        if plain is not None and c["case"] != "plain-opti" and c["status"] != "infeasible":
            c["wall_over_plain_nlp"] = c["wall_s_median"] / plain["nlp_s_median"]
    print(json.dumps({"benchmark": "command_bench", "cpus": os.cpu_count(), "python": platform.python_version(),
                      "repeats": a.repeats, "cases": cases,
                      "goals": {"default_wall_over_nlp": 1.5, "infeasible_wall_s": 5.0},
                      "wall_s": time.perf_counter() - t0, "load_average_start": load0,
                      "load_average_end": os.getloadavg()}, indent=1))


if __name__ == "__main__":
    main()
