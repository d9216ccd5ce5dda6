"""The Plan: one typed value for the CLI's JSON, the service's ``GET /v1/plan``, the
flight recorder's ``/plan`` channel and replay.

Units: the plan speaks the strategist's language at its edges, km, km/h and event-local
ISO 8601 times (with offset); energies in J, powers in W.

The JSON is the contract (``schema_version``): within a version fields are only added
(readers ignore fields they do not know); a field removed or changed in meaning bumps
the version, and a reader refuses a plan newer than it knows.
"""

from __future__ import annotations

import json
import math
from dataclasses import asdict, dataclass, field, fields
from pathlib import Path
from typing import Any

import numpy as np

from strategist.errors import InputError

__all__ = ["Plan", "SolverStats", "ForwardCheck", "RiskHeadline", "PlanStart", "PlanNodes", "PlanSegments",
           "PlanTotals", "BaselineSummary", "RiskSummary", "MemberRiskSummary", "ControlStopPlan", "CampPlan",
           "PLAN_SCHEMA_VERSION", "CLEAN_STATUSES"]

CLEAN_STATUSES = ("optimal", "baseline")
"""Plan statuses the loop follows as they are (the NLP's optimum, or the constant speed
that beat it); any other is followed only while there is no clean plan."""

PLAN_SCHEMA_VERSION = 1


def _floats(values) -> np.ndarray:
    """A JSON list (None for a missing value) as a float array (NaN)."""
    return np.array([np.nan if v is None else v for v in values], dtype=float)


def _known(cls, data: dict[str, Any]) -> dict[str, Any]:
    """The entries of ``data`` that are fields of the dataclass ``cls`` (a newer writer's
    additions are ignored)."""
    names = {f.name for f in fields(cls)}
    return {k: v for k, v in data.items() if k in names}


@dataclass
class PlanStart:
    """The state the plan starts from."""

    race_clock_h: float
    soc: float
    km: float
    speed_kmh: float | None = None
    """None: from rest."""
    time: str | None = None
    """Event-local ISO 8601."""


@dataclass
class PlanNodes:
    """Per grid node, from the plan's start to the finish (the power columns: the segment
    that starts at the node)."""

    distance_km: np.ndarray
    lat: np.ndarray
    lon: np.ndarray
    speed_kmh: np.ndarray
    speed_limit_kmh: np.ndarray
    soc: np.ndarray
    race_clock_h: np.ndarray
    wall_time: list[str]
    """Event-local ISO 8601 arrival time at each node."""
    solar_power_w: np.ndarray
    battery_power_w: np.ndarray

    def __len__(self) -> int:
        return len(self.distance_km)

    @classmethod
    def empty(cls) -> "PlanNodes":
        cols: dict[str, Any] = {f.name: ([] if f.name == "wall_time" else np.zeros(0)) for f in fields(cls)}
        return cls(**cols)

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> "PlanNodes":
        n = len(data.get("distance_km", []))
        cols: dict[str, Any] = {f.name: (list(data.get(f.name, [None] * n)) if f.name == "wall_time"
                                         else _floats(data.get(f.name, [None] * n))) for f in fields(cls)}
        return cls(**cols)

    def soc_at_km(self, km: float) -> float:
        """The planned SoC at a distance (linear between nodes; NaN off the plan)."""
        if not len(self) or not self.distance_km[0] <= km <= self.distance_km[-1]:
            return math.nan
        return float(np.interp(km, self.distance_km, self.soc))


@dataclass
class PlanSegments:
    """Per segment between two nodes, from the plan's start."""

    start_km: np.ndarray
    end_km: np.ndarray
    mean_speed_kmh: np.ndarray
    speed_limit_kmh: np.ndarray
    slope_pct: np.ndarray
    solar_power_w: np.ndarray
    """What the array delivers while driving the segment."""
    battery_power_w: np.ndarray
    """Positive: discharge."""
    motor_power_w: np.ndarray
    wind_along_ms: np.ndarray
    """Tailwind component (positive: pushes the car)."""

    def __len__(self) -> int:
        return len(self.start_km)

    @classmethod
    def empty(cls) -> "PlanSegments":
        return cls(**{f.name: np.zeros(0) for f in fields(cls)})

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> "PlanSegments":
        n = len(data.get("start_km", []))
        return cls(**{f.name: _floats(data.get(f.name, [None] * n)) for f in fields(cls)})

    def index_at_km(self, km: float) -> int:
        """The segment a distance falls in (the first or last one beyond the plan)."""
        i = int(np.searchsorted(self.start_km, km, side="right")) - 1
        return int(np.clip(i, 0, len(self) - 1))


@dataclass
class PlanTotals:
    """Headline figures of a solved plan, from its start to the finish."""

    distance_km: float
    driving_time_h: float
    race_clock_h: float
    finish_time: str
    """Event-local ISO 8601."""
    average_speed_kmh: float | None
    min_soc: float
    min_soc_km: float
    final_soc: float
    max_soc: float
    soc_min_bound: float
    soc_max_bound: float
    energy_solar_driving_j: float
    energy_solar_stops_j: float
    energy_solar_nights_j: float
    energy_motor_j: float
    energy_battery_out_j: float
    energy_battery_in_j: float
    energy_curtailed_j: float
    """What a full pack could not take (spilled), J."""
    curtailed_by_day_j: dict[str, float] = field(default_factory=dict)
    """The curtailed energy per local date, J."""


@dataclass
class MemberRiskSummary:
    """The plan's speeds driven under each member of an ensemble forecast
    (strategist.controller.ensemble_risk says how)."""

    members: int
    holding: int
    """Members whose SoC stays at or above the floor all the way."""
    probability_below_floor: float
    """The share of members that go below it."""
    failing: list[str] = field(default_factory=list)
    """The names of those members."""
    breach_days: list[int] = field(default_factory=list)
    """The driving days (1-based) on which they first reach the floor."""
    breach_km_min: float | None = None
    breach_km_max: float | None = None
    """Where the first and the last of them first reach it."""
    worst_shortfall_kwh: float = 0.0
    """The worst member's energy below the floor at its lowest, kWh."""
    running_empty: int = 0
    """Members whose pack would be empty before the finish (the car stops there)."""
    lowest_soc: float | None = None
    """The lowest SoC of the members that hold the floor (None: none does)."""
    arrival_soc_p10: float | None = None
    arrival_soc_p50: float | None = None
    arrival_soc_p90: float | None = None
    """The members' SoC at the finish: 10th, 50th and 90th percentiles, within [0, 1]."""
    advice_day: int | None = None
    advice_slower_kmh: float | None = None
    advice_holding: int | None = None
    advice_later_min: float | None = None
    """Where members fail: the least slowing on one driving day (up to the first that
    fails) that holds the floor in all of them, or in the most (how many), and how much
    later the plan then finishes, minutes (strategist.controller.ensemble_risk.holding_change)."""
    fan_km: list[float] = field(default_factory=list)
    """The plan's nodes from its start, km: where the fan's SoC are (the dashboard's fan chart)."""
    fan_soc_min: list[float] = field(default_factory=list)
    fan_soc_p10: list[float] = field(default_factory=list)
    fan_soc_p50: list[float] = field(default_factory=list)
    fan_soc_p90: list[float] = field(default_factory=list)
    fan_soc_max: list[float] = field(default_factory=list)
    """The members' SoC on reaching each of those nodes: lowest, 10th, 50th, 90th
    percentile, highest; within [0, 1] (an empty pack is 0: the shortfall is
    ``worst_shortfall_kwh``)."""


@dataclass
class RiskHeadline:
    """How near the SoC floor a plan runs if the sun is worse than forecast: what the risk
    model (strategist.controller.risk) finds and the plan reports."""

    method: str
    """Where the P10 sun came from: 'forecast P10' (the forecast's quantiles; an
    ensemble's: its members' 10th percentile period by period), 'error model' or
    'learned' (the race's own measured error)."""
    p10_min_soc: float
    """The lowest SoC of the plan under the P10 sun (in a plan's report within [0, 1]: an
    empty pack is 0; what the P10 sun takes beyond the floor is ``shortfall_kwh``)."""
    p10_margin_soc: float
    """... less the floor, at the tightest point (negative: below the floor)."""
    p10_margin_km: float
    probability_below_floor: float
    """Of going below the floor somewhere if the plan is followed with no re-plan, from
    the forecast's spread."""


@dataclass
class RiskSummary(RiskHeadline):
    """The plan's risk as it reports it (with an ensemble forecast, also under each
    member: ``members``). No SoC outside [0, 1] is stated: beyond the floor the risk is
    the energy short of it (``shortfall_kwh``)."""

    confidence: float = 0.0
    """The confidence the plan's floor was raised for (0: the nominal plan)."""
    max_backoff_soc: float = 0.0
    """The largest raise of the floor in the plan, SoC."""
    nominal_driving_time_h: float | None = None
    """The nominal plan's driving time (what the back-off costs), when one was raised."""
    error_scale: float = 1.0
    """The back-off's sigma against the forecast's stated one: how large the race's
    measured error has turned out (1: nothing measured yet, or calibration off)."""
    statement: str = ""
    """The risk in a strategist's words ("the floor holds in 27 of 30 members; ...")."""
    first_breach_day: int | None = None
    first_breach_km: float | None = None
    """Where the floor is first reached (1-based driving day, km): by the first failing
    member, or under the P10 sun where there are no members (None: it holds)."""
    shortfall_kwh: float = 0.0
    """The energy below the floor at the worst point (the worst member's, or the P10
    sun's), kWh."""
    members: MemberRiskSummary | None = None
    """The plan under each member of an ensemble forecast (None: no ensemble)."""

    def __post_init__(self):
        floor = self.p10_min_soc - self.p10_margin_soc
        self.p10_min_soc = float(np.clip(self.p10_min_soc, 0.0, 1.0))
        self.p10_margin_soc = self.p10_min_soc - floor

    @classmethod
    def of(cls, headline: RiskHeadline, **more: Any) -> "RiskSummary":
        """The summary of a risk model's ``headline`` (its own fields), with ``more``."""
        return cls(**{f.name: getattr(headline, f.name) for f in fields(RiskHeadline)}, **more)


@dataclass
class BaselineSummary:
    """The best constant speed the plan was compared with (None: none finishes)."""

    cruise_speed_kmh: float | None
    driving_time_h: float | None
    min_soc: float | None = None


@dataclass
class ControlStopPlan:
    name: str
    km: float
    arrival: str
    departure: str
    soc_arrival: float
    soc_departure: float
    energy_kwh: float
    """Energy stored during the stop."""
    closes: str | None = None


@dataclass
class CampPlan:
    day: int
    """1-based driving day that ends at this camp."""
    date: str
    km: float
    lat: float
    lon: float
    soc: float
    """State of charge on arrival at the camp (17:00)."""
    soc_morning: float
    """... and at 08:00 after the overnight charge (what a full pack cannot take is spilled)."""
    energy_kwh: float


@dataclass
class SolverStats:
    """How the plan was solved (IPOPT's figures and what the re-plan believed)."""

    iterations: int | None = None
    solve_time_s: float | None = None
    build_time_s: float | None = None
    """Building the NLP (tables and derivatives), s; 0 where it was built before."""
    return_status: str | None = None
    max_slack: float | None = None
    objective: float | None = None
    planning_time_s: float | None = None
    """The whole re-plan, s (the checks included)."""
    variables: int | None = None
    constraints: int | None = None
    warm_start: bool | None = None
    sun_factor: float | None = None
    """The nowcast's factor on the (learned) sun (None: no nowcast)."""
    sun_gain: float | None = None
    """The learned array and forecast bias, on the forecast's array energy (1: none)."""
    nlp_driving_time_h: float | None = None
    """Where the constant speed beat the NLP: the NLP's own plan's driving time."""
    nlp_status: str | None = None


@dataclass
class ForwardCheck:
    """The forward simulation of the plan (100 m steps, the physics without the NLP's
    devices) against the plan's own clock and SoC."""

    step_m: float
    finish_clock_h: float
    clock_error_pct: float
    max_soc_error: float
    max_soc_error_km: float
    min_soc: float
    final_soc: float
    curtailed_j: float
    power_limit_exceeded_m: float
    """Where the speeds asked more than the motor's peak power, m."""
    battery_limited_m: float
    """... or than the pack could deliver (the simulated car drove slower there), m."""
    curtailed_by_day_j: dict[str, float] = field(default_factory=dict)
    curtailed_error_pct: float | None = None
    passed: bool = True
    failures: list[str] = field(default_factory=list)


def _clean(v):
    """JSON-ready: arrays as lists, NaN and infinities as None."""
    if isinstance(v, (np.floating, float)):
        return None if not math.isfinite(float(v)) else float(v)
    if isinstance(v, np.integer):
        return int(v)
    if isinstance(v, np.ndarray):
        return [_clean(x) for x in v.tolist()]
    if isinstance(v, (list, tuple)):
        return [_clean(x) for x in v]
    if isinstance(v, dict):
        return {k: _clean(x) for k, x in v.items()}
    return v


@dataclass
class Plan:
    """A speed plan from the car's state to the finish."""

    status: str
    """'optimal', or why not: 'infeasible', 'iteration_limit', 'check_failed', 'baseline', 'error'."""
    message: str
    event: str
    vehicle: str
    route: str
    weather: str
    timezone: str
    step_km: float
    start: PlanStart
    nodes: PlanNodes
    segments: PlanSegments
    control_stops: list[ControlStopPlan]
    camps: list[CampPlan]
    totals: PlanTotals | None
    """None: nothing was solved (the message says why)."""
    solver: SolverStats
    """IPOPT's figures: iterations, solve_time_s, build_time_s, return_status, ..."""
    forward_check: ForwardCheck | None = None
    """The forward simulation of the plan against its own SoC and clock (None: not checked;
    ``{}`` in the JSON)."""
    baseline: BaselineSummary | None = None
    risk: RiskSummary | None = None
    """The plan's risk under the sun's error (None: not assessed, e.g. no forward check)."""
    schema_version: int = PLAN_SCHEMA_VERSION

    # ----------------------------------------------------------------- views
    @property
    def driving_time_h(self) -> float | None:
        return None if self.totals is None else self.totals.driving_time_h

    @property
    def has_speeds(self) -> bool:
        """A plan a car can follow: a finite speed at every node."""
        return len(self.nodes) > 0 and bool(np.all(np.isfinite(self.nodes.speed_kmh)))

    def speed_at_km(self, km: float) -> float:
        """Planned speed (km/h) at a distance: the mean speed of the segment there."""
        return float(self.segments.mean_speed_kmh[self.segments.index_at_km(km)])

    def advice(self, km: float | None = None, date: str | None = None) -> dict[str, Any]:
        """What the car should do at ``km`` (default: where the plan starts): the target
        speed and limit there, the planned SoC, the next control stop (name, km, ETA,
        arrival SoC) and the camp planned for local date ``date`` (YYYY-MM-DD)."""
        km = self.start.km if km is None else km
        if not len(self.segments):
            raise LookupError(f"the plan has no speeds ({self.status}: {self.message})")
        nxt = next((s for s in self.control_stops if s.km >= km - 0.5), None)
        camp = next((c for c in self.camps if c.date == date), None)
        return {
            "distance_km": km,
            "target_speed_kmh": self.speed_at_km(km),
            "speed_limit_kmh": float(self.segments.speed_limit_kmh[self.segments.index_at_km(km)]),
            "planned_soc": _clean(self.nodes.soc_at_km(km)),
            "next_stop": None if nxt is None else {"name": nxt.name, "km": nxt.km, "eta": nxt.arrival,
                                                   "soc_arrival": nxt.soc_arrival},
            "camp_today": None if camp is None else {"km": camp.km, "lat": camp.lat, "lon": camp.lon, "soc": camp.soc,
                                                     "soc_morning": camp.soc_morning},
            "status": self.status,
            "risk": None if self.risk is None else _clean(asdict(self.risk)),
        }

    def summary_json(self) -> dict[str, Any]:
        """The CLI's ``--json`` object: headline figures, stops, camps, checks."""
        t, s, b = self.totals, self.solver, self.baseline
        return _clean({
            "status": self.status,
            "message": self.message,
            "driving_time_h": t and t.driving_time_h,
            "race_clock_h": t and t.race_clock_h,
            "finish_time": t and t.finish_time,
            "average_speed_kmh": t and t.average_speed_kmh,
            "min_soc": t and t.min_soc,
            "min_soc_km": t and t.min_soc_km,
            "final_soc": t and t.final_soc,
            "solve_time_s": s.solve_time_s,
            "build_time_s": s.build_time_s,
            "planning_time_s": s.planning_time_s,
            "iterations": s.iterations,
            "step_km": self.step_km,
            "segments": len(self.segments),
            "control_stops": [{"name": c.name, "km": c.km, "arrival": c.arrival, "departure": c.departure,
                               "soc_arrival": c.soc_arrival, "soc_departure": c.soc_departure}
                              for c in self.control_stops],
            "camps": [{"day": c.day, "km": c.km, "lat": c.lat, "lon": c.lon, "soc": c.soc, "soc_morning": c.soc_morning}
                      for c in self.camps],
            "constant_speed_baseline_h": b and b.driving_time_h,
            "constant_speed_baseline_kmh": b and b.cruise_speed_kmh,
            "forward_check": {} if self.forward_check is None else asdict(self.forward_check),
            "risk": asdict(self.risk) if self.risk is not None else None,
            "event": self.event,
            "vehicle": self.vehicle,
            "route": self.route,
            "weather": self.weather,
        })

    # ----------------------------------------------------------------- I/O
    def to_dict(self) -> dict[str, Any]:
        """The plan's JSON object (no totals or baseline: ``{}``, as version 1 wrote them)."""
        d = asdict(self)
        d["totals"] = d["totals"] or {}
        d["baseline"] = d["baseline"] or {}
        d["forward_check"] = d["forward_check"] or {}
        return _clean(d)

    def to_json(self, indent: int | None = None) -> str:
        return json.dumps(self.to_dict(), indent=indent)

    def save(self, path: str | Path) -> Path:
        path = Path(path)
        path.write_text(self.to_json(indent=1))
        return path

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> "Plan":
        """A plan from its JSON object (refused, naming the field, if it is not one)."""
        try:
            version = int(data.get("schema_version", 1))
            if version > PLAN_SCHEMA_VERSION:
                raise InputError(f"plan schema version {version} is newer than this strategist reads "
                                 f"({PLAN_SCHEMA_VERSION}): upgrade solar-strategist", field="schema_version")
            d = _known(cls, data)
            d["start"] = PlanStart(**_known(PlanStart, d["start"]))
            d["nodes"] = PlanNodes.from_dict(d.get("nodes") or {})
            d["segments"] = PlanSegments.from_dict(d.get("segments") or {})
            d["control_stops"] = [ControlStopPlan(**_known(ControlStopPlan, c)) for c in d.get("control_stops", [])]
            d["camps"] = [CampPlan(**_known(CampPlan, c)) for c in d.get("camps", [])]
            d["totals"] = PlanTotals(**_known(PlanTotals, d["totals"])) if d.get("totals") else None
            d["baseline"] = BaselineSummary(**_known(BaselineSummary, d["baseline"])) if d.get("baseline") else None
            d["risk"] = _risk_from_dict(d["risk"]) if d.get("risk") else None
            d["solver"] = SolverStats(**_known(SolverStats, d.get("solver") or {}))
            d["forward_check"] = ForwardCheck(**_known(ForwardCheck, d["forward_check"])) if d.get("forward_check") \
                else None
            return cls(**d)
        except InputError:
            raise
        except (KeyError, TypeError, ValueError, AttributeError) as exc:
            raise InputError(f"not a plan: {type(exc).__name__}: {exc}") from None

    @classmethod
    def load(cls, path: str | Path) -> "Plan":
        try:
            return cls.from_dict(json.loads(Path(path).read_text()))
        except InputError as exc:
            raise InputError(exc.reason, source=str(path), field=exc.field) from None

    # ----------------------------------------------------------------- text
    def summary(self) -> str:
        """A readable summary for the terminal."""
        t, s = self.totals, self.solver
        out = [f"{self.event}: {self.vehicle}", f"route {self.route}; weather {self.weather}; grid {self.step_km:g} km",
               f"status {self.status}" + (f" ({self.message})" if self.message else "")]
        if t is not None:
            out.append(
                f"driving time {t.driving_time_h:.2f} h (race clock {t.race_clock_h:.2f} h), "
                f"average {t.average_speed_kmh:.1f} km/h, finish {_short_time(t.finish_time)}")
            out.append(f"SoC: min {t.min_soc:.3f} at km {t.min_soc_km:.0f}, final {t.final_soc:.3f}")
        nan = float("nan")
        out.append(f"solver: {s.iterations} IPOPT iterations, "
                   f"{nan if s.solve_time_s is None else s.solve_time_s:.2f} s "
                   f"(build {nan if s.build_time_s is None else s.build_time_s:.2f} s)")
        if self.control_stops:
            out.append("control stops:")
            for c in self.control_stops:
                out.append(f"  {c.name:<16} km {c.km:7.1f}  arrive {_short_time(c.arrival)}  "
                           f"SoC {c.soc_arrival:.2f} -> {c.soc_departure:.2f}")
        if self.camps:
            out.append("camps:")
            for cp in self.camps:
                out.append(f"  day {cp.day} ({cp.date})  km {cp.km:7.1f}  ({cp.lat:.3f}, {cp.lon:.3f})  "
                           f"SoC {cp.soc:.2f} -> {cp.soc_morning:.2f} overnight")
        b = self.baseline
        if b is not None and b.driving_time_h is not None and t is not None:
            gain = 100.0 * (b.driving_time_h - t.driving_time_h) / b.driving_time_h
            out.append(f"constant-speed baseline: {b.cruise_speed_kmh:.1f} km/h, {b.driving_time_h:.2f} h "
                       f"(this plan is {gain:.1f} % faster)")
        elif b is not None:
            out.append("constant-speed baseline: no constant speed finishes within the SoC bounds")
        r = self.risk
        if r is not None:
            said = r.statement or (f"under the P10 sun the lowest SoC is {r.p10_min_soc:.3f} "
                                   f"at km {r.p10_margin_km:.0f}"
                                   f" (margin {r.p10_margin_soc:+.3f}); P(below the floor) "
                                   f"{r.probability_below_floor:.1%}")
            label = f"ensemble of {r.members.members} members" if r.members is not None else r.method
            out.append(f"risk ({label}): {said}" + (f"; floor raised by up to {r.max_backoff_soc:.3f} for "
                                                       f"{r.confidence:.0%} confidence (nominal "
                                                       f"{r.nominal_driving_time_h:.2f} h)"
                                                       if r.confidence and r.nominal_driving_time_h else ""))
        f = self.forward_check
        if f is not None:
            out.append(f"forward check ({f.step_m:g} m steps): clock error {f.clock_error_pct:.3f} %, "
                       f"max SoC error {f.max_soc_error:.4f}" + ("" if f.passed else "  ** FAILED **"))
        return "\n".join(out)


def _risk_from_dict(data: dict[str, Any]) -> RiskSummary:
    d = _known(RiskSummary, data)
    if d.get("members"):
        d["members"] = MemberRiskSummary(**_known(MemberRiskSummary, d["members"]))
    return RiskSummary(**d)


def _short_time(iso: str | None) -> str:
    if not iso:
        return "-"
    import pandas as pd

    return pd.Timestamp(iso).strftime("%a %d %b %H:%M")
