"""Plots of a Plan (matplotlib, no screen needed)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pandas as pd

from strategist.plan import Plan

__all__ = ["plot_plan"]


def plot_plan(plan: Plan, path: str | Path, *, soc_bounds: tuple[float, float] | None = None) -> Path:
    """Draw speed and limit vs km, SoC vs km and vs time, and solar power; save as PNG.

    ``soc_bounds`` (min, max) draws the SoC limits; default: those the plan was made with.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    seg = plan.segments
    x_steps = np.column_stack([seg.start_km, seg.end_km]).ravel()  # each segment's start and end
    fig, ax = plt.subplots(4, 1, figsize=(13, 13), constrained_layout=True)
    fig.suptitle(f"{plan.event}: {plan.vehicle}\n{plan.route}; {plan.weather}; "
                 f"{plan.driving_time_h or float('nan'):.2f} h driving, status {plan.status}", fontsize=11)
    a, b, c, d = ax
    _speeds(a, plan, x_steps)
    b.plot(plan.nodes.distance_km, plan.nodes.soc, color="C2", lw=1.2, label="SoC")
    b.set_ylabel("state of charge")
    b.set_xlabel("distance, km")
    _soc_by_time(c, plan)
    _power(d, plan, x_steps)
    _stops_and_camps(a, b, d, plan)
    if soc_bounds is None and plan.totals is not None:
        soc_bounds = (plan.totals.soc_min_bound, plan.totals.soc_max_bound)
    if soc_bounds is not None:
        for axis in (b, c):
            for bound in soc_bounds:
                axis.axhline(bound, color="C3", lw=0.7, ls="--")
            axis.set_ylim(0, 1)
    for axis in ax:
        axis.grid(alpha=0.3)
    a.legend(loc="lower left", fontsize=8)
    d.legend(loc="upper right", fontsize=8)
    path = Path(path)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def _steps(v: np.ndarray) -> np.ndarray:
    """A per-segment value at both ends of its segment (drawn as steps against ``x_steps``)."""
    return np.repeat(v, 2)


def _speeds(a, plan: Plan, x_steps: np.ndarray) -> None:
    """Planned speed and the limit by segment, and the best constant speed."""
    seg = plan.segments
    a.plot(x_steps, _steps(seg.speed_limit_kmh), color="0.6", lw=1, label="speed limit")
    a.plot(x_steps, _steps(seg.mean_speed_kmh), color="C0", lw=1.2, label="planned (segment mean)")
    base = plan.baseline
    if base is not None and base.cruise_speed_kmh is not None:
        a.axhline(base.cruise_speed_kmh, color="C3", ls="--", lw=1,
                  label=f"best constant speed ({base.driving_time_h:.2f} h)")
    a.set_ylabel("speed, km/h")
    a.set_xlabel("distance, km")
    a.set_ylim(0, max(np.nanmax(seg.speed_limit_kmh), np.nanmax(seg.mean_speed_kmh)) * 1.1)


def _soc_by_time(c, plan: Plan) -> None:
    """SoC against local time, and each night's charge from evening to morning."""
    import matplotlib.dates as mdates

    wall = pd.to_datetime(plan.nodes.wall_time, format="ISO8601", utc=True).tz_convert(plan.timezone).tz_localize(None)
    # Nights leave gaps: plot each driving day on its own.
    soc = plan.nodes.soc
    day = wall.normalize()
    for d in np.unique(day):
        sel = day == d
        c.plot(wall[sel], soc[sel], color="C2", lw=1.2)
    for camp in plan.camps:
        c.annotate("", xy=(pd.Timestamp(camp.date) + pd.Timedelta(days=1, hours=8), camp.soc_morning),
                   xytext=(pd.Timestamp(camp.date) + pd.Timedelta(hours=17), camp.soc),
                   arrowprops=dict(arrowstyle="->", color="C1", lw=1, ls=":"))
    c.set_ylabel("state of charge")
    c.set_xlabel(f"local time ({plan.timezone})")
    c.xaxis.set_major_formatter(mdates.DateFormatter("%a %d %H:%M"))


def _power(d, plan: Plan, x_steps: np.ndarray) -> None:
    """The array's and the battery's power by segment."""
    seg = plan.segments
    d.plot(x_steps, _steps(seg.solar_power_w), color="C1", lw=1, label="array power while driving")
    d.plot(x_steps, _steps(seg.battery_power_w), color="C4", lw=0.8, alpha=0.8, label="battery power (+ discharge)")
    d.axhline(0, color="0.5", lw=0.5)
    d.set_ylabel("power, W")
    d.set_xlabel("distance, km")


def _stops_and_camps(a, b, d, plan: Plan) -> None:
    """The control stops and camps as lines on the distance axes, named on the top two."""
    for axis in (a, b, d):
        for st in plan.control_stops:
            axis.axvline(st.km, color="0.3", lw=0.6, ls=":")
        for camp in plan.camps:
            axis.axvline(camp.km, color="C1", lw=0.8, ls="--")
    for st in plan.control_stops:
        a.text(st.km, a.get_ylim()[1] * 0.98, st.name, rotation=90, va="top", ha="right", fontsize=7, color="0.3")
    for camp in plan.camps:
        b.text(camp.km, 0.02, f"day {camp.day}", rotation=90, va="bottom", ha="right", fontsize=7, color="C1")
