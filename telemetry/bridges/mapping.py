"""A bridge's map: which of the team's signals become which telemetry field, in a small TOML.

::

    [time]
    source = "log"            # CAN: "log" (the frame's timestamp) or "now"; MQTT: "now" or "payload"

    [record]
    period_s = 1.0            # one record per second of the time source
    max_age_s = 5.0           # a value older than this is left out of the record

    [signals]
    soc = { message = "BMS_Status", signal = "SOC", scale = 0.01 }          # CAN: % -> 0..1
    speed_kmh = { topic = "car/mc/velocity_ms", scale = 3.6 }                 # MQTT: a plain value, m/s -> km/h
    array_power_w = [{ message = "MPPT1_Power", signal = "OutputPower" },    # a list: summed (one per MPPT)
                     { message = "MPPT2_Power", signal = "OutputPower" }]

Each value is ``scale * raw + offset`` where raw is the source's physical value (the DBC's
own scaling already applied), so that it comes out in the unit of our field's name
(``_kmh``, ``_w``, ``_a``, ``_v``; ``soc`` 0..1; ``lat``/``lon`` degrees; ``distance_km``).
Only the fields of :class:`telemetry.schemas.TelemetryRecord` can be targets; every
error names the file and the key.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from strategist.config import read_toml
from strategist.errors import InputError

from ..schemas import TelemetryRecord

__all__ = ["Source", "BridgeMap", "FIELD_BOUNDS", "read_map", "parse_map"]


def _field_bounds() -> dict[str, tuple[float, float]]:
    """(minimum, maximum) of every numeric telemetry field, from the record's own schema
    (so the bridge refuses exactly what the service would)."""
    out = {}
    for name, prop in TelemetryRecord.model_json_schema()["properties"].items():
        for option in prop.get("anyOf", [prop]):
            if option.get("type") == "number":
                out[name] = (option.get("minimum", -math.inf), option.get("maximum", math.inf))
    return out


FIELD_BOUNDS: dict[str, tuple[float, float]] = _field_bounds()
"""Telemetry field -> (min, max) in its own unit; ``time`` is not a map target."""

_TIME_SOURCES = {"can": ("log", "now"), "mqtt": ("now", "payload")}
_SOURCE_KEYS = {"can": {"message", "signal"}, "mqtt": {"topic", "key"}}
_REQUIRED_KEYS = {"can": ("message", "signal"), "mqtt": ("topic",)}


@dataclass(frozen=True)
class Source:
    """One signal of the team's: a CAN message's signal, or an MQTT topic (and a key path
    into its JSON payload; None: the payload is the plain value)."""

    field: str
    message: str | None = None
    signal: str | None = None
    topic: str | None = None
    key: str | None = None
    scale: float = 1.0
    offset: float = 0.0

    def value(self, raw: float) -> float:
        """The raw physical value in our field's unit."""
        return raw * self.scale + self.offset

    def label(self) -> str:
        if self.message is not None:
            return f"{self.message}.{self.signal}"
        return str(self.topic) + (f" [{self.key}]" if self.key else "")  # (a source has a message or a topic)


@dataclass(frozen=True)
class BridgeMap:
    """A checked map. ``fields``: telemetry field -> its sources (several: summed)."""

    fields: dict[str, tuple[Source, ...]]
    time_source: str
    time_key: str = "time"
    """MQTT with ``source = "payload"``: the JSON key holding the measurement time."""
    period_s: float = 1.0
    max_age_s: float = 5.0
    path: str = "map"

    def sources(self) -> list[Source]:
        return [s for group in self.fields.values() for s in group]


def _number(value: Any, where: str, path: str) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
        raise InputError(f"must be a finite number, not {value!r}", source=path, field=where)
    return float(value)


def _source(field: str, spec: Any, where: str, kind: str, path: str) -> Source:
    if not isinstance(spec, dict):
        raise InputError("must be a table such as { message = \"BMS_Status\", signal = \"SOC\" }" if kind == "can"
                         else "must be a table such as { topic = \"car/bms/soc\" }", source=path, field=where)
    allowed = _SOURCE_KEYS[kind] | {"scale", "offset"}
    for key in spec:
        if key not in allowed:
            raise InputError(f"unknown key (a {kind.upper()} map's signal takes {', '.join(sorted(allowed))})",
                             source=path, field=f"{where}.{key}")
    for key in _REQUIRED_KEYS[kind]:
        if key not in spec:
            raise InputError("required key is missing", source=path, field=f"{where}.{key}")
    for key in _SOURCE_KEYS[kind]:
        if key in spec and (not isinstance(spec[key], str) or not spec[key]):
            raise InputError(f"must be a non-empty string, not {spec[key]!r}", source=path, field=f"{where}.{key}")
    scale = _number(spec.get("scale", 1.0), f"{where}.scale", path)
    if scale == 0:
        raise InputError("must not be 0 (every value would be the offset)", source=path, field=f"{where}.scale")
    return Source(field=field, message=spec.get("message"), signal=spec.get("signal"), topic=spec.get("topic"),
                  key=spec.get("key"), scale=scale, offset=_number(spec.get("offset", 0.0), f"{where}.offset", path))


def read_map(path: str | Path, kind: str) -> BridgeMap:
    """The map in ``path`` for a ``kind`` ("can" or "mqtt") bridge; an InputError naming
    the file and key where it is wrong."""
    data = read_toml(path)
    return parse_map(data, kind, str(path))


def parse_map(data: dict[str, Any], kind: str, path: str = "map") -> BridgeMap:
    """A map from its TOML content (see :func:`read_map`)."""
    for key in data:
        if key not in ("signals", "time", "record"):
            raise InputError("unknown table (a map has [signals], [time] and [record])", source=path, field=key)
    signals = data.get("signals")
    if not isinstance(signals, dict) or not signals:
        raise InputError("a map needs a [signals] table with one line per telemetry field", source=path,
                         field="signals")
    fields: dict[str, tuple[Source, ...]] = {}
    for name, spec in signals.items():
        where = f"signals.{name}"
        if name not in FIELD_BOUNDS:
            raise InputError(f"not a telemetry field (targets: {', '.join(FIELD_BOUNDS)})", source=path, field=where)
        specs = spec if isinstance(spec, list) else [spec]
        if not specs:
            raise InputError("an empty list maps nothing", source=path, field=where)
        fields[name] = tuple(_source(name, s, f"{where}[{i}]" if isinstance(spec, list) else where, kind, path)
                             for i, s in enumerate(specs))
    # A record needs these (TelemetryRecord): a map without them could never make one.
    for name in ("soc", "speed_kmh"):
        if name not in fields:
            raise InputError("required: a record needs it", source=path, field=f"signals.{name}")
    if ("lat" in fields) != ("lon" in fields):
        raise InputError("map both lat and lon, or neither", source=path,
                         field="signals.lon" if "lat" in fields else "signals.lat")
    if "lat" not in fields and "distance_km" not in fields:
        raise InputError("a record needs a position: map lat and lon, or distance_km", source=path,
                         field="signals.lat")
    time = data.get("time", {})
    if not isinstance(time, dict):
        raise InputError("must be a table", source=path, field="time")
    for key in time:
        if key not in ("source", "key"):
            raise InputError("unknown key ([time] takes source and, for MQTT payload times, key)", source=path,
                             field=f"time.{key}")
    choices = _TIME_SOURCES[kind]
    source = time.get("source", choices[0])
    if source not in choices:
        raise InputError(f"must be one of {', '.join(repr(c) for c in choices)}, not {source!r}", source=path,
                         field="time.source")
    time_key = time.get("key", "time")
    if not isinstance(time_key, str) or not time_key:
        raise InputError(f"must be a non-empty string, not {time_key!r}", source=path, field="time.key")
    record = data.get("record", {})
    if not isinstance(record, dict):
        raise InputError("must be a table", source=path, field="record")
    for key in record:
        if key not in ("period_s", "max_age_s"):
            raise InputError("unknown key ([record] takes period_s and max_age_s)", source=path, field=f"record.{key}")
    period_s = _number(record.get("period_s", 1.0), "record.period_s", path)
    max_age_s = _number(record.get("max_age_s", 5.0), "record.max_age_s", path)
    if period_s <= 0 or max_age_s <= 0:
        raise InputError("must be > 0", source=path, field="record.period_s" if period_s <= 0 else "record.max_age_s")
    return BridgeMap(fields=fields, time_source=source, time_key=time_key, period_s=period_s, max_age_s=max_age_s,
                     path=path)
