"""The plan made knowing the truth: what a closed-loop race is compared with (its regret)."""

from __future__ import annotations

import multiprocessing
import os
import pickle
from concurrent.futures import ProcessPoolExecutor
from typing import Callable

from strategist.controller.mpc import Strategist
from strategist.plan import CLEAN_STATUSES

__all__ = ["clairvoyant_driving_time_h", "start_clairvoyant"]


def clairvoyant_driving_time_h(problem, truth) -> float | None:
    """The driving time of the plan made at the start knowing ``truth`` (the nominal
    plan: nothing is uncertain), None if it finds none."""
    p = problem
    settings = p.settings.model_copy(update={"risk_confidence": 0.0})
    res = Strategist(p.event, p.vehicle, p.route, truth, settings, check=False).replan(None)
    if res is None or res.plan.status not in CLEAN_STATUSES:
        return None
    return res.plan.driving_time_h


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
