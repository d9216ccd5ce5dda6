"""Signals in, telemetry records out: the latest value of each mapped signal, one record
per period, and a tally of everything that was not usable (never fatal)."""

from __future__ import annotations

import datetime as dt
import logging
from collections import Counter

from pydantic import ValidationError

from ..schemas import TelemetryRecord
from .mapping import FIELD_BOUNDS, BridgeMap

__all__ = ["Tally", "RecordAssembler"]

log = logging.getLogger("strategist.bridge")

LOGGED_PER_KEY = 3
"""Problems of one kind from one signal logged before the bridge only counts them (a
broken sensor at 100 Hz must not flood the log)."""


class Tally:
    """Counts by kind (``undecodable``, ``out_of_range``, ``incomplete``, ``refused``, ...);
    the first few of each kind and signal are logged as warnings."""

    def __init__(self) -> None:
        self.counts: Counter[str] = Counter()
        self._per_key: Counter[tuple[str, str]] = Counter()

    def note(self, kind: str, key: str, message: str) -> None:
        self.counts[kind] += 1
        n = self._per_key[kind, key] = self._per_key[kind, key] + 1
        if n <= LOGGED_PER_KEY:
            more = f" (further {kind} from {key} are only counted)" if n == LOGGED_PER_KEY else ""
            log.warning("%s: %s%s", kind, message, more)


class RecordAssembler:
    """Keeps the newest value of every source of a :class:`BridgeMap` and makes a
    :class:`TelemetryRecord` once per ``period_s`` of the time source.

    A value outside the telemetry field's range (after the map's scale and offset) is
    tallied and dropped, the previous one stays; a value older than ``max_age_s`` is left
    out of the record. A record missing what the service requires (SoC, speed, position)
    is not made (tallied as ``incomplete``). ``battery_power_w`` comes from current times
    voltage where the map gives those and not the power.
    """

    def __init__(self, bmap: BridgeMap, tally: Tally):
        self.map = bmap
        self.tally = tally
        self.sources = bmap.sources()
        """Index -> Source; :meth:`put` takes the index (a bridge resolves names once)."""
        self._bounds = [FIELD_BOUNDS[s.field] for s in self.sources]
        self._labels = [s.label() for s in self.sources]
        self._value: list[float] = [0.0] * len(self.sources)
        self._time: list[float | None] = [None] * len(self.sources)
        index = {id(s): i for i, s in enumerate(self.sources)}
        self._fields = [(name, [index[id(s)] for s in group]) for name, group in bmap.fields.items()]
        self._derive_power = ("battery_power_w" not in bmap.fields and "battery_current_a" in bmap.fields
                              and "battery_voltage_v" in bmap.fields)
        self._next_s: float | None = None
        self.records = 0

    def put(self, i: int, t_s: float, raw: float) -> None:
        """Source ``i``'s raw physical value, measured at Unix time ``t_s``."""
        source = self.sources[i]
        value = raw * source.scale + source.offset
        lo, hi = self._bounds[i]
        if not lo <= value <= hi:  # also NaN
            self.tally.note("out_of_range", self._labels[i],
                            f"{self._labels[i]} = {raw!r} gives {source.field} = {value!r}, outside [{lo:g}, {hi:g}]")
            return
        self._value[i] = value
        self._time[i] = t_s

    def due(self, t_s: float) -> bool:
        """Whether a record is due at ``t_s`` (the first one a period after the first value)."""
        if self._next_s is None:
            self._next_s = t_s + self.map.period_s
            return False
        return t_s >= self._next_s

    def emit(self, t_s: float) -> TelemetryRecord | None:
        """The record at Unix time ``t_s`` from the newest values (None: not enough of them)."""
        self._next_s = t_s + self.map.period_s
        oldest = t_s - self.map.max_age_s
        fields: dict[str, float] = {}
        for name, indices in self._fields:
            total = 0.0
            for i in indices:
                seen = self._time[i]
                if seen is None or seen < oldest:
                    break
                total += self._value[i]
            else:
                fields[name] = total
        if self._derive_power and "battery_current_a" in fields and "battery_voltage_v" in fields:
            fields["battery_power_w"] = fields["battery_current_a"] * fields["battery_voltage_v"]
        for name, value in list(fields.items()):
            lo, hi = FIELD_BOUNDS[name]
            if not lo <= value <= hi:  # a sum (several MPPTs) or the derived power
                self.tally.note("out_of_range", name, f"{name} = {value!r} outside [{lo:g}, {hi:g}]")
                del fields[name]
        if ("lat" in fields) != ("lon" in fields):  # half a fix is no position
            fields.pop("lat", None)
            fields.pop("lon", None)
        missing = [n for n in ("soc", "speed_kmh") if n not in fields]
        if not (("lat" in fields and "lon" in fields) or "distance_km" in fields):
            missing.append("lat/lon" if "lat" in self.map.fields else "distance_km")
        if missing:
            self.tally.note("incomplete", ",".join(missing),
                            f"no record at {t_s:.3f}: no recent value (within {self.map.max_age_s:g} s) of "
                            + ", ".join(missing))
            return None
        try:
            rec = TelemetryRecord(time=dt.datetime.fromtimestamp(t_s, dt.timezone.utc), **fields)
        except ValidationError as exc:  # e.g. a time before 1970 in a log
            self.tally.note("invalid", "record", f"no record at {t_s:.3f}: {exc.errors()[0]['msg']}")
            return None
        self.records += 1
        return rec
