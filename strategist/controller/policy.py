"""When the loop re-plans: every rule in one place (MODEL.md section 10).

The estimator reports facts (the race clock moved on, the car arrived at a control stop,
the measured SoC and where the car is); :class:`ReplanPolicy` decides what they set off.
Every rule is a :class:`Trigger`, each with its own method here:

- :attr:`Trigger.DAILY`: the event's daily re-plan times (``[replan] daily_times``);
- :attr:`Trigger.CONTROL_STOP`: arriving at a control stop (``on_control_stop_arrival``);
- :attr:`Trigger.SOC_DEVIATION`: the SoC straying from the plan (``soc_deviation``, at
  most every ``min_interval_min``);
- :attr:`Trigger.FLOOR_GUARD`: the SoC fallen below the plan by half its margin over the
  floor (``floor_guard``, on in every schedule but ``never``), so that a loop that
  re-plans once a day still replaces a plan its error has overtaken;
- :attr:`Trigger.FORECAST`: a new forecast (``on_forecast``);
- :attr:`Trigger.API` and :attr:`Trigger.STARTUP`: asked for (``POST /v1/replan``) and the
  service's first plan.

The robust back-off guards the floor only between two of these re-plans, so the policy
also says where its re-plans come whatever happens (:meth:`ReplanPolicy.feedback`).

A new rule is a member of :class:`Trigger`, its method here and its test: the loop, the
service, the studies and the command line read the triggers and the named schedules
(:data:`SCHEDULES`) from here.
"""

from __future__ import annotations

import datetime as dt
from dataclasses import dataclass
from enum import Enum
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:  # the command line reads the names here: no pydantic, NumPy or risk model to start it
    import pandas as pd

    from strategist.config import ReplanSchedule
    from strategist.controller.risk import Feedback
    from strategist.model.racetime import RaceCalendar

    SCHEDULES: dict[str, ReplanSchedule]  # built on first use by __getattr__ below

__all__ = ["Trigger", "Reason", "ReplanPolicy", "SCHEDULES", "SCHEDULE_CHOICES"]


class Trigger(str, Enum):
    """What sets a re-plan off (its value is how logs, metrics and the API name it)."""

    DAILY = "schedule"
    CONTROL_STOP = "control-stop"
    SOC_DEVIATION = "soc-deviation"
    FLOOR_GUARD = "floor-guard"
    FORECAST = "forecast"
    API = "api"
    STARTUP = "startup"


@dataclass(frozen=True)
class Reason:
    """Why a re-plan is due: its trigger and what exactly (``07:30``, ``Katherine``, ``-0.052``)."""

    trigger: Trigger
    detail: str = ""

    def __str__(self) -> str:
        return f"{self.trigger.value}:{self.detail}" if self.detail else self.trigger.value


_PRESETS: dict[str, dict[str, Any]] = {
    "never": dict(daily_times=[], on_control_stop_arrival=False, on_forecast=False, floor_guard=False),
    "daily": dict(daily_times=[dt.time(7, 30)], on_control_stop_arrival=False, on_forecast=False),
    "stops": dict(daily_times=[dt.time(7, 30)], on_control_stop_arrival=True, on_forecast=False),
    # Closing the loop tighter: also whenever the SoC strays 4 % from the plan.
    "adaptive": dict(daily_times=[dt.time(7, 30)], on_control_stop_arrival=True, on_forecast=False,
                     soc_deviation=0.04, min_interval_min=20.0),
}
FLOOR_GUARD_SHARE = 0.5
"""The floor guard re-plans when the SoC error has eaten this share of the plan's margin
over the floor at the car's place..."""
FLOOR_GUARD_MIN_SOC = 0.02
"""... and at least this much SoC (a plan at its floor is not re-planned for noise)."""
SCHEDULE_CHOICES = ("event", *_PRESETS)
"""``event``: the event config's own ``[replan]``; or one of :data:`SCHEDULES`."""


def __getattr__(name: str):
    # SCHEDULES, the named ReplanSchedules, built on first use (a pydantic model each).
    if name == "SCHEDULES":
        from strategist.config import ReplanSchedule

        return {k: ReplanSchedule(**v) for k, v in _PRESETS.items()}
    raise AttributeError(name)


class ReplanPolicy:
    """A re-plan schedule on a race's calendar: which facts set a re-plan off.

    Parameters
    ----------
    schedule : ReplanSchedule
        The rules (an event config's ``[replan]``, or one of :data:`SCHEDULES`).
    calendar : RaceCalendar
        The race's days (the daily times fall on its dates, in its time zone).
    """

    def __init__(self, schedule: ReplanSchedule, calendar: RaceCalendar):
        import numpy as np
        import pandas as pd

        self.schedule = schedule
        self.calendar = calendar
        days = pd.date_range(calendar.opens[0].normalize() - pd.Timedelta(days=1),
                             calendar.closes[-1].normalize() + pd.Timedelta(days=1), freq="1D")
        times = sorted(schedule.daily_times)
        instants = [(pd.Timestamp(dt.datetime.combine(d.date(), tod), tz=calendar.timezone), tod)
                    for d in days for tod in times]
        # Epoch seconds: checked for every record on the ingestion path, so a lookup.
        self._daily_epoch = np.array([t.timestamp() for t, _ in instants])
        self._daily_label = [tod.strftime("%H:%M") for _, tod in instants]
        self._last_deviation: pd.Timestamp | None = None
        self._last_guard: pd.Timestamp | None = None

    @classmethod
    def named(cls, name: str, event_schedule: ReplanSchedule, calendar: RaceCalendar) -> "ReplanPolicy":
        """The policy of a schedule by name (:data:`SCHEDULE_CHOICES`; ``event``: ``event_schedule``)."""
        return cls(schedule_named(name, event_schedule), calendar)

    # ------------------------------------------------------------------ the rules
    def daily(self, before: pd.Timestamp | None, now: pd.Timestamp) -> list[Reason]:
        """:attr:`Trigger.DAILY`: the daily times after ``before`` up to ``now``."""
        import numpy as np
        import pandas as pd

        if before is None:
            return []
        a = np.searchsorted(self._daily_epoch, pd.Timestamp(before).timestamp(), side="right")
        b = np.searchsorted(self._daily_epoch, pd.Timestamp(now).timestamp(), side="right")
        return [Reason(Trigger.DAILY, self._daily_label[i]) for i in range(a, b)]

    def control_stop(self, name: str) -> Reason | None:
        """:attr:`Trigger.CONTROL_STOP`: the car arrived at control stop ``name``."""
        return Reason(Trigger.CONTROL_STOP, name) if self.schedule.on_control_stop_arrival else None

    def soc_deviation(self, deviation_soc: float | None, now: pd.Timestamp) -> Reason | None:
        """:attr:`Trigger.SOC_DEVIATION`: the measured SoC less the plan's at the car's place
        (None: not driving, no plan there), if beyond ``soc_deviation`` and no deviation
        re-plan came within ``min_interval_min``."""
        import pandas as pd

        if self.deviation_due(deviation_soc, now):
            self._last_deviation = pd.Timestamp(now)
            return Reason(Trigger.SOC_DEVIATION, f"{deviation_soc:+.3f}")
        return None

    def deviation_due(self, deviation_soc: float | None, now: pd.Timestamp) -> bool:
        """Whether :meth:`soc_deviation` would set a re-plan off (without noting it)."""
        import pandas as pd

        sched = self.schedule
        if sched.soc_deviation is None or deviation_soc is None or not abs(deviation_soc) > sched.soc_deviation:
            return False  # NaN (off the plan) compares False
        last = self._last_deviation
        return last is None or (pd.Timestamp(now) - last).total_seconds() >= 60.0 * sched.min_interval_min

    def floor_guard(self, deviation_soc: float | None, margin_soc: float | None, now: pd.Timestamp) -> Reason | None:
        """:attr:`Trigger.FLOOR_GUARD`: the measured less the planned SoC at the car's place
        (None: not driving, no plan) below minus :data:`FLOOR_GUARD_SHARE` of the plan's
        margin over the floor there (``margin_soc``), at most every ``min_interval_min``."""
        import pandas as pd

        if not self.schedule.floor_guard or deviation_soc is None or margin_soc is None:
            return None
        if not deviation_soc < -max(FLOOR_GUARD_SHARE * margin_soc, FLOOR_GUARD_MIN_SOC):
            return None  # NaN (off the plan) compares False
        last, now = self._last_guard, pd.Timestamp(now)
        if last is not None and (now - last).total_seconds() < 60.0 * self.schedule.min_interval_min:
            return None
        self._last_guard = now
        return Reason(Trigger.FLOOR_GUARD, f"{deviation_soc:+.3f} of a margin {margin_soc:.3f}")

    def forecast(self) -> Reason | None:
        """:attr:`Trigger.FORECAST`: a new forecast arrived."""
        return Reason(Trigger.FORECAST) if self.schedule.on_forecast else None

    # ------------------------------------------------------------------ what the back-off may count on
    def feedback(self, grid, clock_s, node0: int = 0) -> Feedback:
        """Where this policy re-plans whatever happens, on a plan whose race clock at nodes
        ``node0, node0 + 1, ...`` is ``clock_s``: each control-stop arrival and, with daily
        times, the first node of each driving day; and its deviation rule (the tube the
        robust back-off has to cover, :func:`strategist.controller.risk.backoff`)."""
        import numpy as np

        from strategist.controller.risk import Feedback

        sched = self.schedule
        nodes = [np.asarray(grid.stop_nodes, dtype=int)] if sched.on_control_stop_arrival else []
        if sched.daily_times:
            day = self.calendar.day_index(np.asarray(clock_s, dtype=float), arrival=True)
            nodes.append(node0 + np.nonzero(np.diff(day) > 0)[0] + 1)
        points = np.unique(np.concatenate(nodes)).astype(int) if nodes else np.zeros(0, dtype=int)
        return Feedback(points, sched.soc_deviation, sched.min_interval_min / 60.0)


def schedule_named(name: str, event_schedule: ReplanSchedule) -> ReplanSchedule:
    """The schedule a name means (:data:`SCHEDULE_CHOICES`; ``event``: ``event_schedule``)."""
    from strategist.config import ReplanSchedule

    if name == "event":
        return event_schedule
    if name not in _PRESETS:
        raise ValueError(f"replan must be one of {', '.join(SCHEDULE_CHOICES)}, not {name!r}")
    return ReplanSchedule(**_PRESETS[name])
