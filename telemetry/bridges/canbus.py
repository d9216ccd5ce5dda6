"""CAN frames to telemetry: the team's DBC (cantools) and map decide which signals become
which field. Frames come from :mod:`telemetry.bridges.canlog` (log files, a live bus).

Only frames of the messages the map names are decoded; the rest are counted as unmapped
and go no further (a race car's bus carries cell voltages, temperatures and IMU data the
strategist has no field for). A frame that does not decode, or a value outside the DBC's
range or the telemetry field's, is tallied and logged, never fatal. A map naming a
message or signal the DBC lacks is an :class:`~strategist.errors.InputError` at start.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable

import cantools

from strategist.errors import InputError

from ..schemas import TelemetryRecord
from .mapping import BridgeMap
from .records import RecordAssembler, Tally

__all__ = ["EXTENDED", "CanDecoder", "load_dbc"]

EXTENDED = 1 << 29
"""Added to a 29-bit identifier in a frame key (bit 29 is free in both id widths), so an
11-bit 0x123 and an extended 0x123 are different messages, as on the bus."""

_DECODE_ERRORS = (cantools.database.DecodeError, ValueError, KeyError, IndexError, TypeError)


def load_dbc(path: str | Path) -> cantools.database.can.Database:
    """A DBC (or other cantools CAN database: KCD, SYM, ARXML), or an InputError naming the file."""
    try:
        db = cantools.database.load_file(str(path), strict=True)
    except FileNotFoundError:
        raise InputError("file not found", source=str(path)) from None
    except Exception as exc:
        raise InputError(f"not a CAN database cantools can read ({type(exc).__name__}: {exc})",
                         source=str(path)) from None
    if not isinstance(db, cantools.database.can.Database):
        raise InputError("not a CAN database (a diagnostics database?)", source=str(path))
    return db


@dataclass
class _Mapped:
    """A message the map uses: how to decode it and which sources it feeds."""

    name: str
    decode: Callable[..., Any]
    length: int
    signals: list[tuple[int, str, float, float]]
    """(source index, signal name, DBC minimum, DBC maximum), the range widened by rounding's room."""
    declared: dict[str, str]
    """Signal name -> its DBC range as written (for messages)."""
    last_data: bytes | None = None
    last_values: dict | None = None
    last_error: str = ""


def _dbc_range(signal) -> tuple[float, float]:
    """The signal's declared [min|max] (DBC's [0|0] means none), with room for rounding."""
    lo, hi = signal.minimum, signal.maximum
    if lo is None or hi is None or lo == hi == 0:
        return float("-inf"), float("inf")
    slack = 1e-9 * max(abs(lo), abs(hi), 1.0)
    return lo - slack, hi + slack


class CanDecoder:
    """Decodes frames into the map's telemetry fields and makes the records.

    Parameters
    ----------
    db : cantools Database
    bmap : BridgeMap
        Read with ``kind="can"``; every message and signal it names must be in ``db``.
    tally : Tally
    dbc_path : str
        For messages.
    """

    def __init__(self, db, bmap: BridgeMap, tally: Tally, dbc_path: str = "DBC"):
        self.tally = tally
        self.assembler = RecordAssembler(bmap, tally)
        self.frames = 0
        self.unmapped = 0
        self.decoded = 0
        self._now = time.time if bmap.time_source == "now" else None
        by_name = {m.name: m for m in db.messages}
        self._by_key: dict[int, _Mapped] = {}
        for i, source in enumerate(self.assembler.sources):
            where = f"signals.{source.field}"
            message = by_name.get(source.message)
            if message is None:
                raise InputError(f"names message {source.message!r}, which {dbc_path} does not define "
                                 f"(its messages: {', '.join(sorted(by_name)) or 'none'})", source=bmap.path,
                                 field=where)
            signal = next((s for s in message.signals if s.name == source.signal), None)
            if signal is None:
                raise InputError(f"names signal {source.signal!r} of {source.message}, which {dbc_path} does not "
                                 f"define there (its signals: {', '.join(s.name for s in message.signals)})",
                                 source=bmap.path, field=where)
            key = message.frame_id | (EXTENDED if message.is_extended_frame else 0)
            entry = self._by_key.get(key)
            if entry is None:
                # decode_simple skips the multiplexer logic; a multiplexed message needs decode.
                decode = message.decode if message.is_multiplexed() else message.decode_simple
                entry = self._by_key[key] = _Mapped(message.name, decode, message.length, [], {})
            entry.signals.append((i, signal.name, *_dbc_range(signal)))
            entry.declared[signal.name] = f"[{signal.minimum}|{signal.maximum}]"

    def feed(self, t_s: float, key: int, data: bytes) -> TelemetryRecord | None:
        """One frame (``key``: the id, plus :data:`EXTENDED` for a 29-bit one; ``t_s``: its
        Unix time); returns the record it completes, if one is due."""
        self.frames += 1
        entry = self._by_key.get(key)
        if entry is None:
            self.unmapped += 1
            return None
        if data == entry.last_data:  # the same bytes decode the same: a slow signal repeated
            values = entry.last_values
        else:
            try:
                values = entry.decode(data, decode_choices=False)
            except _DECODE_ERRORS as exc:
                values = None
                entry.last_error = str(exc)
            entry.last_data, entry.last_values = data, values
        if values is None:
            self.tally.note("undecodable", entry.name, f"{entry.name} frame {data.hex()} ({len(data)} bytes, "
                                                       f"DBC: {entry.length}): {entry.last_error}")
            return None
        self.decoded += 1
        if self._now is not None:
            t_s = self._now()
        put = self.assembler.put
        for i, name, lo, hi in entry.signals:
            raw = values.get(name)
            if raw is None:  # another multiplexer value's signal
                continue
            if not lo <= raw <= hi:
                self.tally.note("out_of_range", f"{entry.name}.{name}",
                                f"{entry.name}.{name} = {raw!r} outside the DBC's {entry.declared[name]}")
                continue
            put(i, t_s, raw)
        if self.assembler.due(t_s):
            return self.assembler.emit(t_s)
        return None

    @property
    def wanted(self) -> frozenset[int]:
        """The frame keys the map uses (a log reader may skip the others unparsed)."""
        return frozenset(self._by_key)

    def counts(self) -> dict[str, int]:
        """What the decoder saw: frames, decoded, unmapped (with those a reader skipped),
        records, and the tally's kinds."""
        out = {k: v for k, v in self.tally.counts.items() if k != "skipped"}
        skipped = self.tally.counts["skipped"]
        return {**out, "frames": self.frames + skipped, "decoded": self.decoded, "unmapped": self.unmapped + skipped,
                "records": self.assembler.records}
