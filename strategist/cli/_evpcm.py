"""``strategist evpcm``: the second seed's range and travel-time problems (issue 3).

``strategist evpcm range --e0-j E [--method ocp|parametric] [--json]`` and
``strategist evpcm time --distance-m S --e0-j E [--vmax-ms V] [--method ocp|parametric|closed-form] [--json]``,
both with ``--vehicle F`` (default: Table II, the Toyota COMS). Exit codes: 0 optimal
and confirmed by the forward simulation, 2 bad input, 3 infeasible, 4 the solver or the
forward check failed.
"""

from __future__ import annotations

import json
from pathlib import Path

EXIT_FOR_STATUS = {"optimal": 0, "check_failed": 4}
_LABELS = {"e0_j": "--e0-j", "distance_m": "--distance-m", "vmax_ms": "--vmax-ms", "method": "--method"}


def add_parser(sub) -> None:
    p = sub.add_parser("evpcm", help="EVPCM range / travel-time problems (Wang & Cassandras)",
                       description="The second seed's optimal-control problems on the EVPCM power model (eq. 2): "
                                   "maximum range (eq. 3-10) and minimum travel time (eq. 24-31).")
    p.set_defaults(run=run)
    problems = p.add_subparsers(dest="problem", required=True, metavar="PROBLEM")

    r = problems.add_parser("range", help="maximise the distance driven on E0 (eq. 3-10)",
                            description="Maximise x(T) from rest to rest on the energy E0, free final time T.")
    r.add_argument("--e0-j", type=float, required=True, help="battery energy E0, J (supported: 1e2 to 1e9)")
    r.add_argument("--method", choices=("ocp", "parametric"), default="ocp",
                   help="ocp: the optimal-control problem (default); parametric: eq. 19-23")
    _common(r)

    t = problems.add_parser("time", help="minimise the time to cover a distance on E0 (eq. 24-31)",
                            description="Minimise T to cover S from rest on the energy E0.")
    t.add_argument("--distance-m", type=float, required=True, help="distance S, m")
    t.add_argument("--e0-j", type=float, required=True, help="battery energy E0, J (supported: 1e2 to 1e9)")
    t.add_argument("--vmax-ms", type=float, default=None, help="speed limit v_max, m/s (default: none)")
    t.add_argument("--method", choices=("ocp", "parametric", "closed-form"), default="ocp",
                   help="ocp (default); parametric: eq. 45-49; closed-form: policies 38-43 where they apply")
    _common(t)


def _common(p) -> None:
    p.add_argument("--vehicle", type=Path, help="EVPCM vehicle TOML (default: Table II, the Toyota COMS)")
    p.add_argument("--json", action="store_true", help="print one JSON object instead of text")


def run(args) -> int:
    import sys

    from strategist.evpcm import load_evpcm_vehicle, solve_range, solve_time

    vehicle = load_evpcm_vehicle(args.vehicle)
    if args.problem == "range":
        sol = solve_range(vehicle, args.e0_j, args.method, labels=_LABELS)
    else:
        sol = solve_time(vehicle, args.distance_m, args.e0_j, args.vmax_ms, args.method, labels=_LABELS)
    if args.json:
        print(json.dumps({**sol.summary_json(), "vehicle": vehicle.name}))
    else:
        print(_text(sol, vehicle.name))
    code = EXIT_FOR_STATUS.get(sol.status, 4)
    if code:
        print(f"strategist evpcm {args.problem}: {sol.status}: the forward simulation of the control disagrees "
              "with the solver's end point (see forward_check)", file=sys.stderr)
    return code


def _text(sol, vehicle_name: str) -> str:
    eq = "(3)-(10)" if sol.problem == "range" else "(24)-(31)"
    lines = [f"EVPCM {sol.problem} problem {eq} by {sol.method} ({sol.status}), {vehicle_name}"]
    if sol.problem == "range":
        lines.append(f"  E0 {sol.e0_j:g} J: range x(T) = {sol.distance_m:.4f} m in T = {sol.final_time_s:.4f} s")
    else:
        limit = "no speed limit" if sol.vmax_ms is None else f"v_max {sol.vmax_ms:g} m/s"
        lines.append(f"  S {sol.distance_m:g} m on E0 {sol.e0_j:g} J, {limit}: T = {sol.final_time_s:.4f} s, "
                     f"final speed {sol.final_speed_ms:.4f} m/s")
    cruise = "none" if sol.cruise_speed_ms is None else f"{sol.cruise_speed_ms:.4f} m/s"
    lines.append(f"  peak speed {sol.peak_speed_ms:.4f} m/s, cruise {cruise}, e(T) = {sol.final_energy_j:.6g} J")
    for key in ("policy", "reason", "A_m_s2", "t1_s", "t2_s"):
        if key in sol.details:
            val = sol.details[key]
            lines.append(f"  {key} = {val:.6g}" if isinstance(val, float) else f"  {key}: {val}")
    if sol.forward is not None:
        f, err = sol.forward, sol.forward_errors()
        lines.append(f"  forward check (DOP853): x(T) {f.final_distance_m:.6f} m "
                     f"(error {err['distance_error_m']:.2g} m), "
                     f"e(T) {f.final_energy_j:.6g} J (error {err['energy_error_j']:.2g} J), "
                     f"min e {f.min_energy_j:.3g} J")
    if sol.refinement is not None:
        r = sol.refinement
        lines.append(f"  grid refinement {'/'.join(map(str, r['intervals']))} -> "
                     f"{'/'.join(map(str, r['refined_intervals']))} intervals: relative change "
                     f"{r['relative_change']:.2g}")
    lines.append(f"  solved in {sol.solve_time_s:.2f} s")
    return "\n".join(lines)
