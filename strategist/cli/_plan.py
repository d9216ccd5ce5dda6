"""``strategist plan``: a full race plan on the embedded defaults or given files."""

from __future__ import annotations

import json
import sys
import time
from pathlib import Path

from strategist.errors import InputError

from ._inputs import add_input_arguments

EXIT_FOR_STATUS = {"optimal": 0, "baseline": 0, "infeasible": 3, "iteration_limit": 4, "error": 4, "check_failed": 5}
"""Exit codes; 2 is bad input. ``check_failed`` (5): the solver converged, but the forward
simulation of the plan disagrees with it (the message says where and by how much).
``baseline`` (0): the best constant speed beat the NLP's plan and is the plan (labelled)."""


def add_parser(sub) -> None:
    p = sub.add_parser("plan", help="plan the race: the minimum-time speed profile from start to finish",
                       description="Solve the minimum-time NLP for the whole race and check it by forward simulation.")
    add_input_arguments(p)
    p.add_argument("--out", type=Path, help="write the full plan as JSON here")
    p.add_argument("--plot", type=Path, help="draw the plan as a PNG here")
    p.add_argument("--export-power", type=Path, metavar="CSV",
                   help="write the plan's power balance per 100 m step (aero, rolling, gravity, kinetic, array, motor "
                        "and battery losses, standing load, curtailed) from its forward simulation, as CSV")
    p.add_argument("--json", action="store_true", help="print one JSON object (the headline figures) instead of text")
    p.add_argument("--quiet", action="store_true", help="no progress messages on stderr")
    p.set_defaults(run=run)


def run(args) -> int:
    from strategist.controller.mpc import plan_race

    from ._inputs import load_inputs

    inputs = load_inputs(args)
    t0 = time.perf_counter()

    def progress(msg: str) -> None:
        if not args.quiet:
            print(f"[{time.perf_counter() - t0:5.1f} s] {msg}", file=sys.stderr, flush=True)

    plan = plan_race(inputs.event, inputs.vehicle, inputs.route, inputs.weather, inputs.settings, progress=progress)
    if args.out:
        _writable(args.out, "--out")
        plan.save(args.out)
        progress(f"plan written to {args.out}")
    if getattr(args, "export_power", None):
        _writable(args.export_power, "--export-power")
        if plan.has_speeds:
            _export_power(inputs, plan, args.export_power)
            progress(f"power balance written to {args.export_power}")
        else:
            progress(f"no power balance written: the plan has no speeds ({plan.status})")
    if args.plot and plan.has_speeds:
        _writable(args.plot, "--plot")
        from strategist.plot import plot_plan

        plot_plan(plan, args.plot)
        progress(f"plot written to {args.plot}")
    if args.json:
        print(json.dumps(plan.summary_json()))
    else:
        print(plan.summary())
    code = EXIT_FOR_STATUS.get(plan.status, 4)
    if code:
        print(f"strategist plan: {plan.status}: {plan.message}", file=sys.stderr)
    return code


def _export_power(inputs, plan, path: Path) -> None:
    """The plan's speeds driven forward (the check's simulation, from the start) and
    its power balance per step written to ``path``."""
    from strategist.model.problem import prepare
    from strategist.simulator.car import grid_speeds
    from strategist.simulator.forward import power_frame, simulate_profile

    problem = prepare(inputs.event, inputs.vehicle, inputs.route, inputs.weather, inputs.settings)
    speeds = grid_speeds(plan, problem.grid, 0.0, None)
    fwd = simulate_profile(problem.route, problem.grid, problem.calendar, problem.weather, problem.vehicle, speeds,
                           start_soc=problem.start_soc, step_m=problem.settings.forward_step_m)
    try:
        power_frame(fwd, problem.calendar).to_csv(path, index=False, float_format="%.9g")
    except OSError as exc:
        raise InputError(f"cannot write {path} ({exc.strerror})", field="--export-power") from None


def _writable(path: Path, flag: str) -> None:
    parent = path.resolve().parent
    if not parent.is_dir():
        raise InputError(f"directory {parent} does not exist", field=flag)
