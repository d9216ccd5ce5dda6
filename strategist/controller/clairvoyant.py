"""The plan made knowing the truth: what a closed-loop race is compared with (its regret)."""

from __future__ import annotations

import multiprocessing
import os
import pickle
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass
from typing import Callable

import numpy as np

from strategist.controller.mpc import Strategist
from strategist.controller.pipeline import drive_from, remaining_driving_s
from strategist.plan import CLEAN_STATUSES

__all__ = ["KnowingPlan", "plan_knowing", "clairvoyant_driving_time_h", "start_clairvoyant"]


HELD_TOL_SOC = 0.005
"""The plan knowing the truth must hold the floor to this when driven under it, SoC."""
HOLD_ROUNDS = 3


@dataclass(frozen=True)
class KnowingPlan:
    """The plan made knowing the truth, as held to it."""

    driving_time_h: float
    speed_ms: np.ndarray
    """Its speed at each grid node, m/s."""
    lowest_soc: float
    """Its lowest SoC driven under the truth (100 m steps, camps' evenings included)."""
    rounds: int
    """How many times it was re-solved with the floor raised (0: the nominal plan held)."""


def plan_knowing(problem, truth, *, rounds: int = HOLD_ROUNDS) -> KnowingPlan | None:
    """The plan made at the start knowing ``truth`` (the nominal plan: nothing is
    uncertain) and held to it; None if there is none.

    Held: driven forward under the truth (the plan's check, 100 m steps), and where it
    goes below the floor there (beyond :data:`HELD_TOL_SOC`), re-solved with the floor
    raised at each node by how far the NLP's SoC was above the drive's, up to ``rounds``
    times. A sharp truth (cloud edges between the tables' 10 km stations, steps every half
    hour) leaves the NLP's tables a few hundredths of SoC off it, and the optimiser finds
    their optimistic errors: on seeded cloud fields the nominal plan knowing the truth
    ran down to SoC 0.12 when driven (floor 0.15), a reference no car can drive, which
    overstated the regret of the races compared with it."""
    p = problem
    settings = p.settings.model_copy(update={"risk_confidence": 0.0})
    st = Strategist(p.event, p.vehicle, p.route, truth, settings, check=False)
    res = st.replan(None)
    if res is None or res.plan.status not in CLEAN_STATUSES or st.nlp is None:
        return None
    ocp, sol, initial = st.nlp, res.solution, res.initial
    floor = p.vehicle.battery.soc_min
    raise_soc = np.zeros(len(sol.rollout.soc))

    def drive(sol):
        fwd = drive_from(p, sol.rollout.speed_ms, initial, truth)
        return fwd, min([fwd.min_soc] + [c.soc_evening for c in fwd.camps])

    fwd, lowest = drive(sol)
    done = 0
    while lowest < floor - HELD_TOL_SOC and done < rounds:
        raise_soc = np.maximum(raise_soc, np.asarray(sol.rollout.soc, dtype=float) - fwd.node_soc)
        held = ocp.tighten(initial, sol, raise_soc)
        if held.status != "optimal":
            break
        sol, done = held, done + 1
        fwd, lowest = drive(sol)
    return KnowingPlan(driving_time_h=remaining_driving_s(ocp, sol.rollout, initial) / 3600.0,
                       speed_ms=np.asarray(sol.rollout.speed_ms, dtype=float), lowest_soc=float(lowest), rounds=done)


def clairvoyant_driving_time_h(problem, truth) -> float | None:
    """The driving time of :func:`plan_knowing` (None: no plan knowing the truth)."""
    knowing = plan_knowing(problem, truth)
    return None if knowing is None else knowing.driving_time_h


def _clairvoyant_of(payload: bytes) -> float | None:
    return clairvoyant_driving_time_h(*pickle.loads(payload))


def start_clairvoyant(problem, truth) -> Callable[[], float | None]:
    """Start :func:`clairvoyant_driving_time_h` in a process of its own, beside the race
    (which plans on one core: on two, the comparison then costs no wall time); returns
    the function that waits for its answer. Where no second process can take it (one
    core, inputs that do not pickle, a failed start), that function plans it here."""
    here = lambda: clairvoyant_driving_time_h(problem, truth)  # noqa: E731
    if (os.cpu_count() or 1) < 2:
        return here
    try:
        payload = pickle.dumps((problem, truth))
        pool = ProcessPoolExecutor(1, mp_context=multiprocessing.get_context("spawn"))
        future = pool.submit(_clairvoyant_of, payload)
    except Exception:  # noqa: BLE001 - not picklable, no process: plan it here instead
        return here

    def wait() -> float | None:
        try:
            return future.result()
        except Exception:  # noqa: BLE001 - the process died: plan it here
            return here()
        finally:
            pool.shutdown(wait=False, cancel_futures=True)

    return wait
