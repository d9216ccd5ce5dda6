"""The Plan: one value type for the CLI's JSON, the service's ``GET /v1/plan``, the
flight recorder's ``/plan`` channel and replay.

Units: the plan speaks the strategist's language at its edges, km, km/h and event-local
ISO 8601 times (with offset); energies in J, powers in W.
"""

from __future__ import annotations

import json
import math
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

__all__ = ["Plan", "ControlStopPlan", "CampPlan", "PLAN_SCHEMA_VERSION"]

PLAN_SCHEMA_VERSION = 1

NODE_COLUMNS = ("distance_km", "lat", "lon", "speed_kmh", "speed_limit_kmh", "soc", "race_clock_h", "wall_time",
                "solar_power_w", "battery_power_w")
SEGMENT_COLUMNS = ("start_km", "end_km", "mean_speed_kmh", "speed_limit_kmh", "slope_pct", "solar_power_w",
                   "battery_power_w", "motor_power_w", "wind_along_ms")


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


def _clean(v):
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
    """'optimal', or why not: 'infeasible', 'iteration_limit', 'error'."""
    message: str
    event: str
    vehicle: str
    route: str
    weather: str
    timezone: str
    step_km: float
    start: dict[str, Any]
    """The state the plan starts from: race_clock_h, soc, km, speed_kmh (or None), time."""
    nodes: dict[str, list]
    """Per node: NODE_COLUMNS (power columns: the segment starting at the node)."""
    segments: dict[str, list]
    control_stops: list[ControlStopPlan]
    camps: list[CampPlan]
    totals: dict[str, Any]
    solver: dict[str, Any]
    forward_check: dict[str, Any] = field(default_factory=dict)
    baseline: dict[str, Any] = field(default_factory=dict)
    schema_version: int = PLAN_SCHEMA_VERSION

    # ----------------------------------------------------------------- views
    @property
    def driving_time_h(self) -> float:
        return self.totals["driving_time_h"]

    def node_array(self, column: str) -> np.ndarray:
        return np.asarray(self.nodes[column], dtype=float if column != "wall_time" else object)

    def speed_at_km(self, km: float) -> float:
        """Planned speed (km/h) at a distance: the mean speed of the segment there."""
        start = np.asarray(self.segments["start_km"])
        i = int(np.clip(np.searchsorted(start, km, side="right") - 1, 0, len(start) - 1))
        return float(self.segments["mean_speed_kmh"][i])

    def summary_json(self) -> dict[str, Any]:
        """The CLI's ``--json`` object: headline figures, stops, camps, checks."""
        t, s = self.totals, self.solver
        return _clean({
            "status": self.status,
            "message": self.message,
            "driving_time_h": t.get("driving_time_h"),
            "race_clock_h": t.get("race_clock_h"),
            "finish_time": t.get("finish_time"),
            "average_speed_kmh": t.get("average_speed_kmh"),
            "min_soc": t.get("min_soc"),
            "min_soc_km": t.get("min_soc_km"),
            "final_soc": t.get("final_soc"),
            "solve_time_s": s.get("solve_time_s"),
            "iterations": s.get("iterations"),
            "step_km": self.step_km,
            "segments": len(self.segments["start_km"]),
            "control_stops": [{"name": c.name, "km": c.km, "arrival": c.arrival, "departure": c.departure,
                               "soc_arrival": c.soc_arrival, "soc_departure": c.soc_departure} for c in self.control_stops],
            "camps": [{"day": c.day, "km": c.km, "lat": c.lat, "lon": c.lon, "soc": c.soc, "soc_morning": c.soc_morning}
                      for c in self.camps],
            "constant_speed_baseline_h": self.baseline.get("driving_time_h"),
            "constant_speed_baseline_kmh": self.baseline.get("cruise_speed_kmh"),
            "forward_check": self.forward_check,
            "event": self.event,
            "vehicle": self.vehicle,
            "route": self.route,
            "weather": self.weather,
        })

    # ----------------------------------------------------------------- I/O
    def to_dict(self) -> dict[str, Any]:
        return _clean(asdict(self))

    def to_json(self, indent: int | None = None) -> str:
        return json.dumps(self.to_dict(), indent=indent)

    def save(self, path: str | Path) -> Path:
        path = Path(path)
        path.write_text(self.to_json(indent=1))
        return path

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> "Plan":
        d = dict(data)
        d["control_stops"] = [ControlStopPlan(**c) for c in d.get("control_stops", [])]
        d["camps"] = [CampPlan(**c) for c in d.get("camps", [])]
        return cls(**d)

    @classmethod
    def load(cls, path: str | Path) -> "Plan":
        return cls.from_dict(json.loads(Path(path).read_text()))

    # ----------------------------------------------------------------- text
    def summary(self) -> str:
        """A readable summary for the terminal."""
        t, s = self.totals, self.solver
        out = [f"{self.event}: {self.vehicle}", f"route {self.route}; weather {self.weather}; grid {self.step_km:g} km",
               f"status {self.status}" + (f" ({self.message})" if self.message else "")]
        if t.get("driving_time_h") is not None:
            out.append(
                f"driving time {t['driving_time_h']:.2f} h (race clock {t['race_clock_h']:.2f} h), "
                f"average {t['average_speed_kmh']:.1f} km/h, finish {_short_time(t['finish_time'])}")
            out.append(f"SoC: min {t['min_soc']:.3f} at km {t['min_soc_km']:.0f}, final {t['final_soc']:.3f}")
        out.append(f"solver: {s.get('iterations')} IPOPT iterations, {s.get('solve_time_s', float('nan')):.2f} s "
                   f"(build {s.get('build_time_s', float('nan')):.2f} s)")
        if self.control_stops:
            out.append("control stops:")
            for c in self.control_stops:
                out.append(f"  {c.name:<16} km {c.km:7.1f}  arrive {_short_time(c.arrival)}  "
                           f"SoC {c.soc_arrival:.2f} -> {c.soc_departure:.2f}")
        if self.camps:
            out.append("camps:")
            for c in self.camps:
                out.append(f"  day {c.day} ({c.date})  km {c.km:7.1f}  ({c.lat:.3f}, {c.lon:.3f})  "
                           f"SoC {c.soc:.2f} -> {c.soc_morning:.2f} overnight")
        b = self.baseline
        if b.get("driving_time_h") is not None and t.get("driving_time_h") is not None:
            gain = 100.0 * (b["driving_time_h"] - t["driving_time_h"]) / b["driving_time_h"]
            out.append(f"constant-speed baseline: {b['cruise_speed_kmh']:.1f} km/h, {b['driving_time_h']:.2f} h "
                       f"(this plan is {gain:.1f} % faster)")
        elif b:
            out.append("constant-speed baseline: no constant speed finishes within the SoC bounds")
        f = self.forward_check
        if f:
            out.append(f"forward check ({f.get('step_m', 0):g} m steps): clock error {f['clock_error_pct']:.3f} %, "
                       f"max SoC error {f['max_soc_error']:.4f}" + ("" if f.get("passed") else "  ** FAILED **"))
        return "\n".join(out)


def _short_time(iso: str | None) -> str:
    if not iso:
        return "-"
    import pandas as pd

    return pd.Timestamp(iso).strftime("%a %d %b %H:%M")
