"""The race clock: seconds inside driving windows since the start (MODEL.md section 3).

Control-stop time counts on the race clock (the stop uses driving-window time); nights do
not. Day ``d`` (0-based) covers the race-clock interval ``[T_d, T_{d+1})`` and maps to the
wall-clock interval ``[open_d, close_d)``, so ``wall(t) = open_d + (t - T_d)``. No integer
variables are needed: the overnight stop happens wherever the car is when ``t`` reaches
``T_{d+1}``.
"""

from __future__ import annotations

import datetime as dt
from dataclasses import dataclass

import numpy as np
import pandas as pd

from strategist.config import EventConfig

__all__ = ["RaceCalendar", "Night"]


@dataclass(frozen=True)
class Night:
    """The stop between two driving days."""

    day: int
    """0-based index of the day that ends at this night."""
    clock_s: float
    """Race clock at which the night stop happens (T_{day+1})."""
    start: pd.Timestamp
    """Wall clock when driving stops (close of ``day``)."""
    end: pd.Timestamp
    """Wall clock when driving resumes (open of ``day + 1``)."""


@dataclass(frozen=True)
class RaceCalendar:
    """Driving windows of an event and the race-clock <-> wall-clock mapping."""

    timezone: str
    opens: tuple[pd.Timestamp, ...]
    closes: tuple[pd.Timestamp, ...]

    @classmethod
    def from_event(cls, event: EventConfig) -> "RaceCalendar":
        tz = event.tz
        start = event.localize(event.start)
        opens, closes = [], []
        day = start.date()
        while day <= event.last_day:
            o = dt.datetime.combine(day, event.driving_window.open, tz)
            c = dt.datetime.combine(day, event.driving_window.close, tz)
            if day == start.date():
                o = max(o, start)
            if c > o:
                opens.append(pd.Timestamp(o))
                closes.append(pd.Timestamp(c))
            day += dt.timedelta(days=1)
        if not opens:
            from strategist.errors import InputError

            raise InputError("the event has no driving time between its start and last_day", field="start")
        return cls(event.timezone, tuple(opens), tuple(closes))

    # ------------------------------------------------------------------ structure
    @property
    def n_days(self) -> int:
        return len(self.opens)

    @property
    def day_lengths_s(self) -> np.ndarray:
        return np.array([(c - o).total_seconds() for o, c in zip(self.opens, self.closes)])

    @property
    def day_starts_s(self) -> np.ndarray:
        """Race clock T_d at which each day starts, shape (n_days,)."""
        return np.concatenate([[0.0], np.cumsum(self.day_lengths_s)[:-1]])

    @property
    def total_s(self) -> float:
        """Race clock at the close of the last day."""
        return float(self.day_lengths_s.sum())

    @property
    def start(self) -> pd.Timestamp:
        return self.opens[0]

    def nights(self) -> list[Night]:
        starts = self.day_starts_s
        return [
            Night(d, float(starts[d + 1]), self.closes[d], self.opens[d + 1])
            for d in range(self.n_days - 1)
        ]

    # ------------------------------------------------------------------ mapping
    def day_index(self, clock_s, arrival: bool = False) -> np.ndarray:
        """0-based driving day of each race-clock value (clipped to the event).

        A clock exactly at a day boundary ``T_d`` is the next morning's start, or, with
        ``arrival=True``, the previous day's close (arriving somewhere at 17:00).
        """
        clock_s = np.asarray(clock_s, dtype=float)
        idx = np.searchsorted(self.day_starts_s, clock_s, side="left" if arrival else "right") - 1
        return np.clip(idx, 0, self.n_days - 1)

    def wall_epoch_s(self, clock_s, arrival: bool = False) -> np.ndarray:
        """Wall-clock time (Unix seconds) of race-clock values, vectorised."""
        clock_s = np.asarray(clock_s, dtype=float)
        d = self.day_index(clock_s, arrival)
        open_epoch = np.array([o.timestamp() for o in self.opens])
        return open_epoch[d] + (clock_s - self.day_starts_s[d])

    def wall_time(self, clock_s, arrival: bool = False) -> pd.DatetimeIndex:
        """Event-local wall-clock times of race-clock values (see :meth:`day_index`)."""
        epoch = np.atleast_1d(self.wall_epoch_s(clock_s, arrival))
        return pd.to_datetime(epoch, unit="s", utc=True).tz_convert(self.timezone)

    def wall_time_in_day(self, day: int, clock_s) -> pd.DatetimeIndex:
        """Wall-clock times of race-clock values taken as belonging to ``day``.

        Unlike :meth:`wall_time`, the day's end ``T_{day+1}`` maps to its close, not to
        the next morning: use it to sample a whole day including its last instant.
        """
        offs = np.atleast_1d(np.asarray(clock_s, dtype=float)) - self.day_starts_s[day]
        return pd.DatetimeIndex(self.opens[day] + pd.to_timedelta(offs, unit="s"))

    def driving_day(self, wall: dt.datetime | pd.Timestamp) -> int | None:
        """The 0-based day whose driving window holds the instant ``wall`` (None: outside
        every window: before the start, a night, after the last close)."""
        ts = pd.Timestamp(wall)
        return next((d for d, (o, c) in enumerate(zip(self.opens, self.closes)) if o <= ts < c), None)

    def next_open(self, wall: dt.datetime | pd.Timestamp) -> pd.Timestamp | None:
        """The first driving window's open after the instant ``wall`` (None: none)."""
        ts = pd.Timestamp(wall)
        return next((o for o in self.opens if o > ts), None)

    def clock_at(self, wall: dt.datetime | pd.Timestamp) -> float:
        """Race clock at a wall-clock instant.

        Before the start gives 0; during a night, the clock of the next morning's start
        (the clock is frozen overnight); after the last close, the total.
        """
        ts = pd.Timestamp(wall)
        if ts.tzinfo is None:
            raise ValueError("wall time must be timezone-aware")
        starts = self.day_starts_s
        for d, (o, c) in enumerate(zip(self.opens, self.closes)):
            if ts < o:
                return float(starts[d])
            if ts < c:
                return float(starts[d] + (ts - o).total_seconds())
        return self.total_s
