"""Offline replay of recorded race logs: re-run the MPC at every recorded re-plan with
only what was known at that moment, and compare with what the service planned then.

The log holds everything needed: the /session record (event, car, planner settings and
the route as used), every telemetry record in arrival order, every forecast, and every
plan with the state it started from (``started_from.telemetry_count`` says how many
records the service had taken when it snapshot the state). Replay feeds the same records
to the same estimator, re-plans at the same points with the forecast the plan names, and
warm-starts each solve from the previous one as the service did (cold again after each
restart), so the same log gives the same report. The loop is the library's
:class:`~strategist.controller.loop.MPCLoop`, as in the service; the nowcast's settings
may be overridden to see what another window or decay would have planned.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Iterable

import numpy as np

from .reader import LogReport, log_files, read_log
from .schemas import PlanRecord, SessionInfo
from .session import configs_from_session

__all__ = ["ReplayReport", "ReplanComparison", "replay_logs", "plot_replay"]

TOPICS = ("/session", "/telemetry", "/forecast", "/plan")


@dataclass
class ReplanComparison:
    plan_id: str
    created_at: str
    status_recorded: str
    status_replayed: str
    telemetry_count: int
    start_km: float | None
    finish_recorded: str | None
    finish_replayed: str | None
    finish_diff_s: float | None
    max_speed_diff_kmh: float | None
    warm_start: bool
    solve_time_s: float | None
    iterations: int | None
    predicted_driving_h: float | None
    error: str | None = None
    """Why the re-run made no plan (status_replayed 'error'), e.g. the car had finished."""


@dataclass
class ReplayReport:
    files: list[str]
    messages: dict[str, int]
    torn: list[str]
    replans: list[ReplanComparison] = field(default_factory=list)
    driven: dict[str, list] = field(default_factory=dict)
    """What the car did: time, distance_km, speed_kmh, soc after each record."""
    wall_s: float = 0.0
    solve_s: float = 0.0
    """IPOPT time of the re-plans."""
    replan_s: float = 0.0
    """Whole re-plans: tables and NLP builds after a new forecast, solves, forward checks."""
    planner: dict[str, Any] = field(default_factory=dict)
    """The planner settings the replay ran with (the logged ones, with any overrides)."""

    @property
    def max_finish_diff_s(self) -> float | None:
        d = [r.finish_diff_s for r in self.replans if r.finish_diff_s is not None]
        return max(d) if d else None

    @property
    def max_speed_diff_kmh(self) -> float | None:
        d = [r.max_speed_diff_kmh for r in self.replans if r.max_speed_diff_kmh is not None]
        return max(d) if d else None

    def to_json(self) -> dict[str, Any]:
        return {
            "replans": len(self.replans),
            "max_finish_diff_s": self.max_finish_diff_s,
            "max_speed_diff_kmh": self.max_speed_diff_kmh,
            "messages": self.messages,
            "files": self.files,
            "torn": self.torn,
            "wall_s": self.wall_s,
            "solve_s": self.solve_s,
            "replan_s": self.replan_s,
            "planner": self.planner,
            "replan_details": [r.__dict__ for r in self.replans],
        }


def _finish(plan) -> tuple[str | None, float | None]:
    if plan is None or plan.totals is None:
        return None, None
    return plan.totals.finish_time, plan.totals.race_clock_h


def _speed_diff(recorded, replayed) -> float | None:
    if recorded is None or replayed is None or not recorded.has_speeds or not replayed.has_speeds:
        return None
    a, b = recorded.nodes, replayed.nodes
    # Compare on the recorded plan's nodes (the grids are the same; interpolate anyway).
    return float(np.max(np.abs(a.speed_kmh - np.interp(a.distance_km, b.distance_km, b.speed_kmh))))


def replay_logs(paths: Iterable[str | Path] | str | Path, *, progress: Callable[[int], None] | None = None,
                total: Callable[[int], None] | None = None, nowcast_window_h: float | None = None,
                nowcast_decay_h: float | None = None, learn: bool | None = None) -> ReplayReport:
    """Replay one or several flight logs (rotated files in order, torn files up to their
    last complete record). ``progress(n)`` is called as telemetry records are taken;
    ``total(n)`` once with their count. ``nowcast_window_h`` / ``nowcast_decay_h``
    replace the logged planner's (None: as logged; 0: no nowcast); ``learn`` False replays
    without learning the car and the sun (None: as logged)."""
    from strategist.errors import InputError

    t_start = time.perf_counter()
    files = log_files(paths)
    if not files:
        raise InputError("no MCAP logs found",
                         source=", ".join(map(str, paths if not isinstance(paths, (str, Path)) else [paths])))
    scan = _Scan.of(files)
    report = ReplayReport(files=[str(f) for f in files], messages=dict(scan.log.counts),
                          torn=[f"{p}: {why}" for p, why in scan.log.torn])
    if not scan.sessions:
        raise InputError("the log has no /session record (not written by the strategist service?)",
                         source=str(files[0]))
    overrides = {k: v for k, v in (("nowcast_window_h", nowcast_window_h), ("nowcast_decay_h", nowcast_decay_h),
                                   ("learn_car", learn), ("learn_sun", learn)) if v is not None}
    replayer = _Replayer(scan, report, overrides)
    if total:
        total(scan.telemetry)
    report.driven = replayer.drive(files, progress)
    report.wall_s = time.perf_counter() - t_start
    return report


@dataclass
class _Scan:
    """Pass 1 of a replay: the small things (sessions, forecasts, plans) and how many
    telemetry records there are (read without decoding them)."""

    sessions: list[SessionInfo] = field(default_factory=list)
    forecasts: dict[str, Any] = field(default_factory=dict)
    """Forecast bodies by id."""
    plans: list[PlanRecord] = field(default_factory=list)
    telemetry: int = 0
    log: LogReport = field(default_factory=LogReport)

    @classmethod
    def of(cls, files: list[Path]) -> _Scan:
        out = cls()
        for m in read_log(files, topics=TOPICS, report=out.log, decode=("/session", "/forecast", "/plan")):
            if m.topic == "/telemetry":
                out.telemetry += 1
            elif m.topic == "/session":
                out.sessions.append(m.message)
            elif m.topic == "/forecast":
                out.forecasts[m.message.forecast_id] = m.message.body
            elif m.topic == "/plan":
                out.plans.append(m.message)
        return out

    def due(self) -> dict[int, list]:
        """Re-plans and session starts (a restart first), keyed by how many records were
        in by then."""
        due: dict[int, list] = {}
        for p in self.plans:
            due.setdefault(p.started_from.telemetry_count if p.started_from else 0, []).append(("plan", p))
        for s in self.sessions[1:]:
            due.setdefault(s.telemetry_count, []).insert(0, ("session", s))
        return due


class _Replayer:
    """Pass 2: the service's loop on the first session's configs (the planner's
    ``overrides`` applied), fed the telemetry, re-planning where the log says it did (not
    on its own) into ``report``."""

    def __init__(self, scan: _Scan, report: ReplayReport, overrides: dict[str, Any]):
        from strategist.config import load_planner_settings
        from strategist.controller.loop import MPCLoop
        from strategist.controller.mpc import Strategist

        event, vehicle, route, planner = configs_from_session(scan.sessions[0])
        if overrides:
            planner = load_planner_settings({**planner.model_dump(), **overrides},
                                            source=", ".join("--" + k.replace("_", "-") for k in overrides))
        report.planner = planner.model_dump(mode="json")
        self.strategist = Strategist(event, vehicle, route, settings=planner, check=True)
        self.loop = MPCLoop(self.strategist, event.replan)
        self.forecasts, self.due, self.report = scan.forecasts, scan.due(), report
        self.weather_id: str | None = None
        """The forecast the loop plans with (None: the clear sky, as the service started)."""

    def drive(self, files: list[Path], progress: Callable[[int], None] | None) -> dict[str, list]:
        """Take the telemetry in order, re-planning as due; what the car did after each record."""
        estimator = self.loop.estimator
        driven: dict[str, list] = {"time": [], "distance_km": [], "speed_kmh": [], "soc": []}
        self.run_due(0)
        count = 0
        for m in read_log(files, topics=["/telemetry"]):
            estimator.ingest(m.message)
            count += 1
            if estimator.time is not None and estimator.distance_m is not None:
                driven["time"].append(estimator.time.isoformat())
                driven["distance_km"].append(estimator.distance_m / 1000.0)
                driven["speed_kmh"].append(estimator.speed_kmh)
                driven["soc"].append(estimator.soc)
            if progress and count % 1000 == 0:
                progress(1000)
            if count in self.due:
                self.run_due(count)
        for c in sorted(self.due):  # plans whose snapshot count was never reached (a torn log)
            self.run_due(c)
        if progress:
            progress(count % 1000)
        return driven

    def run_due(self, count: int) -> None:
        """Re-plan (or restart cold) where the service did once ``count`` records were in."""
        for kind, item in self.due.pop(count, []):
            if kind == "session":
                self.strategist.warm_from(None)  # the service restarted: its next solve was cold
                continue
            self._use_forecast(item.forecast_id)
            t0 = time.perf_counter()
            self.report.replans.append(_replan(self.loop, item))
            self.report.replan_s += time.perf_counter() - t0
            self.report.solve_s += self.report.replans[-1].solve_time_s or 0.0

    def _use_forecast(self, fid: str | None) -> None:
        """Plan with the forecast the recorded plan names (one the log lacks: the last one kept)."""
        if fid == self.weather_id:
            return
        if fid in self.forecasts:
            from strategist.model.forecast import read_forecast

            self.loop.set_weather(read_forecast(self.forecasts[fid]))
        elif fid is None:
            from strategist.model.weather import ClearSkyWeather

            self.loop.set_weather(ClearSkyWeather())
        self.weather_id = fid


def _replan(loop, recorded: PlanRecord) -> ReplanComparison:
    from strategist.plan import Plan

    estimator = loop.estimator
    out = loop.replan()
    if out.result is not None:
        plan = out.result.plan
        status, warm, solve, iters = plan.status, out.result.warm, plan.solver.solve_time_s, plan.solver.iterations
        error = None
    else:  # e.g. the car had finished
        plan, status, warm, solve, iters = None, "error", False, None, None
        error = out.failure
    recorded_plan = Plan.from_dict(recorded.plan) if recorded.plan else None
    f_rec, c_rec = _finish(recorded_plan)
    f_rep, c_rep = _finish(plan)
    diff = abs(c_rec - c_rep) * 3600.0 if c_rec is not None and c_rep is not None else None
    return ReplanComparison(
        plan_id=recorded.plan_id, created_at=recorded.created_at.isoformat(), status_recorded=recorded.status,
        status_replayed=status, telemetry_count=estimator.count,
        start_km=None if estimator.distance_m is None else estimator.distance_m / 1000.0,
        finish_recorded=f_rec, finish_replayed=f_rep, finish_diff_s=diff,
        max_speed_diff_kmh=_speed_diff(recorded_plan, plan), warm_start=warm, solve_time_s=solve, iterations=iters,
        predicted_driving_h=None if plan is None else plan.driving_time_h, error=error)


def plot_replay(report: ReplayReport, plans: dict, out_dir: str | Path) -> list[Path]:
    """PNG plots: planned vs driven speed and SoC along the route, predicted finish over time."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import pandas as pd

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    paths = []
    d = report.driven
    cmap = plt.get_cmap("viridis")
    fig, ax = plt.subplots(2, 1, figsize=(13, 8), constrained_layout=True)
    for i, plan in enumerate(plans.values()):
        if plan is None or not plan.has_speeds:
            continue
        c = cmap(i / max(1, len(plans) - 1))
        ax[0].plot(plan.nodes.distance_km, plan.nodes.speed_kmh, color=c, lw=0.8, alpha=0.7)
        ax[1].plot(plan.nodes.distance_km, plan.nodes.soc, color=c, lw=0.8, alpha=0.7)
    if d["distance_km"]:
        ax[0].plot(d["distance_km"], d["speed_kmh"], color="k", lw=0.6, alpha=0.6, label="driven (telemetry)")
        ax[1].plot(d["distance_km"], d["soc"], color="k", lw=1.2, label="driven (telemetry)")
    ax[0].set_ylabel("speed, km/h")
    ax[1].set_ylabel("state of charge")
    for a in ax:
        a.set_xlabel("distance, km")
        a.grid(alpha=0.3)
        a.legend(loc="lower left", fontsize=8)
    ax[0].set_title("planned (one line per re-plan, dark = early) vs driven")
    p = out / "planned_vs_driven.png"
    fig.savefig(p, dpi=100)
    plt.close(fig)
    paths.append(p)

    fig, a = plt.subplots(figsize=(12, 4), constrained_layout=True)
    rows = [r for r in report.replans if r.finish_recorded or r.finish_replayed]
    if rows:
        created = pd.to_datetime([r.created_at for r in rows], format="ISO8601", utc=True)
        for attr, label, style in (("finish_recorded", "recorded plans", "o-"), ("finish_replayed", "replayed", "x--")):
            vals = pd.to_datetime([getattr(r, attr) for r in rows], format="ISO8601", utc=True)
            a.plot(created, vals, style, label=label)
    a.set_xlabel("when the plan was made (UTC)")
    a.set_ylabel("predicted finish (UTC)")
    a.grid(alpha=0.3)
    a.legend()
    p = out / "predicted_finish.png"
    fig.savefig(p, dpi=100)
    plt.close(fig)
    paths.append(p)
    return paths


def recorded_plans(paths) -> dict:
    """plan_id -> Plan (None: nothing was solved) of every recorded plan (for plots)."""
    from strategist.plan import Plan

    return {m.message.plan_id: Plan.from_dict(m.message.plan) if m.message.plan else None
            for m in read_log(paths, topics=["/plan"])}
