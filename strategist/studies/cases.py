"""One case on a worker: its inputs built once per worker process, then a plan or a closed-loop race.

A worker gets each input file as bytes (so a worker on another machine needs nothing but
the installed strategist) and keeps what it builds from them (route, forecast weather,
places) in a per-process cache keyed on the files' content hashes: a study of a thousand
cases on one route reads and builds that route once per worker, not a thousand times.
"""

from __future__ import annotations

import logging
import tempfile
import threading
import warnings
from collections import Counter, OrderedDict
from pathlib import Path
from typing import Any, Callable

from .study import Case, FileRef

__all__ = ["run_case", "case_inputs", "BUILDS", "clear_cache", "RaceFn"]

BUILDS: Counter = Counter()
"""What this process built from input files, by kind (route, forecast, truth, places)."""

_CACHE: "OrderedDict[tuple, Any]" = OrderedDict()
_CACHE_SIZE = 32
_LOCK = threading.Lock()


def clear_cache() -> None:
    with _LOCK:
        _CACHE.clear()
        BUILDS.clear()


def _cached(key: tuple, build: Callable[[], Any]) -> Any:
    with _LOCK:
        if key in _CACHE:
            _CACHE.move_to_end(key)
            return _CACHE[key]
    value = build()  # outside the lock: another thread may build the same once more, harmlessly
    with _LOCK:
        BUILDS[key[0]] += 1
        _CACHE[key] = value
        while len(_CACHE) > _CACHE_SIZE:
            _CACHE.popitem(last=False)
    return value


def _from_bytes(ref: FileRef, data: bytes | None, reader: Callable[[Path], Any]) -> Any:
    """Run a file reader on a file's content (written to a temporary file of the same name),
    or on the client's path when the bytes were not sent (an in-process run)."""
    if data is None:
        return reader(Path(ref.path))
    with tempfile.TemporaryDirectory(prefix="strategist-sweep-") as d:
        p = Path(d) / ref.name
        p.write_bytes(data)
        return reader(p)


def _quiet() -> None:
    warnings.filterwarnings("ignore", category=RuntimeWarning, module="pvlib")
    warnings.filterwarnings("ignore", message=".*dayofyear is deprecated")


def case_inputs(case: Case, data: dict[str, bytes] | None = None):
    """(event, vehicle, route, planning weather, forecast body) of a case, as ``strategist
    plan`` builds them from the same files (``strategist.cli._inputs.load_inputs``)."""
    from strategist.model.weather import ClearSkyWeather

    data = data or {}
    files = case.files
    route_ref, limits_ref = files.get("route"), files.get("speed_limits")

    def build_route():
        from strategist.model.route import load_route

        route = load_route(None) if route_ref is None else _from_bytes(route_ref, data.get("route"), load_route)
        if limits_ref is not None:
            from strategist.iotools.speed_limits import apply_speed_limits, read_speed_limits

            route = apply_speed_limits(route, _from_bytes(limits_ref, data.get("speed_limits"), read_speed_limits))
        return route

    route = _cached(("route", route_ref and route_ref.sha256, limits_ref and limits_ref.sha256), build_route)
    event = case.event
    if "stops" in files:
        from strategist.iotools.places import read_places
        from strategist.model.matching import event_with_places

        ref = files["stops"]
        places = _cached(("places", ref.sha256), lambda: _from_bytes(ref, data.get("stops"), read_places))
        event = event_with_places(event, route, places, source=ref.name)
    elif route_ref is not None:
        from strategist.model.matching import event_on_route

        event = event_on_route(event, route, source=case.event_source)
    weather, body = ClearSkyWeather(), None
    if "forecast" in files:
        ref = files["forecast"]
        weather, body = _cached(("forecast", ref.sha256),
                                lambda: _from_bytes(ref, data.get("forecast"), _read_forecast))
    return event, case.vehicle, route, weather, body


def _read_forecast(path: Path):
    from strategist.model.forecast import forecast_body, read_forecast

    return read_forecast(path), forecast_body(path)


RaceFn = Callable[..., Any]
"""The closed loop: ``race_fn(event, vehicle, route, forecast_body, truth, *, replan, log_path,
step_km, nowcast_window_h, nowcast_decay_h, seed, driver_noise, telemetry_period_s)`` returning
a result with ``finished``, ``reason``, ``driving_time_h``, ``finish_time``, ``min_soc`` (and
``regret_pct`` where it has one). The library does not import the service: the CLI passes
``strategist.cli._sweep._run_race_case``."""


def run_case(case: Case, data: dict[str, bytes] | None = None, race_fn: RaceFn | None = None) -> dict[str, Any]:
    """Plan or race one case; returns its results columns (status, driving_time_h, ...).

    ``data``: the input files' bytes by option name (None: read them from the client's
    paths); ``race_fn``: the closed loop for race mode (see :data:`RaceFn`). Errors
    propagate: the runner records them as the case's failure."""
    _quiet()
    from strategist.config import PlannerSettings

    if case.mode == "race" and race_fn is None:
        raise ValueError("race mode needs the closed-loop simulator (race_fn); the CLI passes it")
    event, vehicle, route, weather, body = case_inputs(case, data)
    settings = PlannerSettings(**case.settings)
    if case.mode == "race" and race_fn is not None:  # (checked above)
        return _race(case, data or {}, event, vehicle, route, weather, body, settings, race_fn)
    from strategist.controller.mpc import plan_race

    s = plan_race(event, vehicle, route, weather, settings).summary_json()
    return {"status": s.get("status"), "message": s.get("message") or "", "driving_time_h": s.get("driving_time_h"),
            "finish_time": s.get("finish_time"), "min_soc": s.get("min_soc"), "final_soc": s.get("final_soc"),
            "solve_time_s": s.get("solve_time_s"), "iterations": s.get("iterations"),
            "constant_speed_baseline_h": s.get("constant_speed_baseline_h")}


def _race(case: Case, data, event, vehicle, route, weather, body, settings, race_fn: RaceFn) -> dict[str, Any]:
    race = case.race
    if "truth" in case.files:
        ref = case.files["truth"]
        truth = _cached(("truth", ref.sha256), lambda: _from_bytes(ref, data.get("truth"), _read_truth))
    elif "truth_member" in race:
        truth = _member(weather, race["truth_member"], case.files["forecast"].name)
    else:
        from strategist.simulator.perturbed import PerturbedWeather

        truth = PerturbedWeather(weather, seed=race["seed"])
    logging.getLogger("strategist.service").setLevel(logging.ERROR)  # a failed re-plan is in the result
    with tempfile.TemporaryDirectory(prefix="strategist-race-") as d:
        res = race_fn(event, vehicle, route, body, truth, replan=race["replan"],
                             log_path=Path(d) / "race.mcap", step_km=settings.step_km,
                             nowcast_window_h=settings.nowcast_window_h, nowcast_decay_h=settings.nowcast_decay_h,
                             seed=race["seed"], driver_noise=race["driver_noise"],
                             telemetry_period_s=1.0 / race["telemetry_hz"])
    finished = bool(res.finished)
    return {"status": "finished" if finished else "did_not_finish", "message": res.reason or "",
            "driving_time_h": res.driving_time_h, "finish_time": res.finish_time, "min_soc": res.min_soc,
            "finished": finished, "regret_pct": getattr(res, "regret_pct", None),
            "replans": getattr(res, "replans", None), "solve_time_s": getattr(res, "solve_time_s", None)}


def _member(weather, i: int, source: str):
    """Member ``i`` of the ensemble forecast ``weather`` as the truth (an InputError naming
    ``truth_member`` where there is no such member)."""
    from strategist.errors import InputError

    n = getattr(weather, "n_members", 0)
    if not n:
        raise InputError(f"truth_member: the forecast {source} is not an ensemble (it has no members)")
    if i >= n:
        raise InputError(f"truth_member: the forecast {source} has {n} members (0 to {n - 1}), not {i}")
    return weather.member(i)


def _read_truth(path: Path):
    from strategist.model.forecast import read_forecast

    return read_forecast(path)
