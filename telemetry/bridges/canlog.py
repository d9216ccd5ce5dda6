"""CAN frames as ``(unix_time_s, key, data)``: from log files and from a live bus.

candump ``.log`` files (``candump -L``) are read here, line by line: python-can's
``CanutilsLogReader`` builds a ``can.Message`` per frame and costs about 19 us a frame on
this machine, which alone would hold a 2000 frame/s bus to some 26x real time (the goal is
50x, ``benchmarks/can_ingest_bench.py``); this reader yields the same frames
(``tests/test_bridges_can.py`` compares the two on a recorded file) in a fifth of that.
Every other format (ASC, BLF, TRC, CSV, MF4) goes through ``can.LogReader``. Error and
remote frames carry no signal values and are counted, not yielded.
"""

from __future__ import annotations

import threading
from binascii import unhexlify
from pathlib import Path
from typing import Collection, Iterator

import can

from strategist.errors import InputError

from .canbus import EXTENDED
from .records import Tally

__all__ = ["Frame", "read_candump", "frames_from_log", "frames_from_bus"]

Frame = tuple[float, int, bytes]
"""(Unix time of the frame in s, id plus EXTENDED for 29-bit ids, data bytes)."""

_CAN_ERR_FLAG = 0x20000000  # linux/can.h: an error frame's id
_ID_MASK = 0x1FFFFFFF
_ERROR = -1  # the frame key of an error frame
_UNSEEN = -2  # not (yet) a frame key


def _ident_key(ident: bytes) -> int:
    """The frame key of an id as candump writes it (ValueError if it is not hex)."""
    key = int(ident, 16)
    if len(ident) > 3:  # candump writes 29-bit ids with 8 digits
        return _ERROR if key & _CAN_ERR_FLAG else (key & _ID_MASK) | EXTENDED
    return key


def read_candump(path: str | Path, tally: Tally, wanted: Collection[int] | None = None) -> Iterator[Frame]:
    """Frames of a candump ``-L`` log: ``(1724454000.123456) can0 123#DEADBEEF`` (also
    ``12345678#...`` extended ids, ``123##1...`` CAN FD, ``123#R`` remote frames and a
    trailing ``R``/``T`` direction). A line that is not a frame is tallied as
    ``undecodable`` with its line number. With ``wanted`` (frame keys), other frames are
    only counted (``tally.counts["skipped"]``): their time and data are never parsed,
    which more than halves the cost of the frames a map does not use."""
    keys: dict[bytes, int | None] = {}
    """The id as written -> its frame key (None: not wanted), parsed once per id."""
    skipped = 0
    with open(path, "rb") as f:
        for number, line in enumerate(f, 1):
            head, sep, tail = line.partition(b"#")
            ident = head[head.rfind(b" ") + 1:]
            key = keys.get(ident, _UNSEEN)
            if key is _UNSEEN:
                try:
                    key = _ident_key(ident) if sep else _UNSEEN
                except ValueError:
                    key = _UNSEEN
                if key is _UNSEEN:
                    if line.strip():
                        text = line.decode("ascii", "replace").strip()[:80]
                        tally.note("undecodable", "log line", f"{path}:{number}: not a candump frame: {text!r}")
                    continue
                if wanted is not None and key not in wanted and key != _ERROR:
                    key = None
                keys[ident] = key
            if key is None:
                skipped += 1
                continue
            if key == _ERROR:
                tally.note("error_frames", "bus", f"{path}:{number}: an error frame ({ident.decode()})")
                continue
            first = tail[:1]
            if first in (b"R", b"r"):
                tally.counts["remote_frames"] += 1
                continue
            try:
                t_s = float(head[1:head.index(b")")])
                if first == b"#":  # CAN FD: a flags digit, then the data
                    tail = tail[2:]
                payload = b"" if first in (b" ", b"\n", b"\r", b"") else unhexlify(tail.split()[0])
            except (IndexError, ValueError):  # binascii.Error is a ValueError
                text = line.decode("ascii", "replace").strip()[:80]
                tally.note("undecodable", "log line", f"{path}:{number}: not a candump frame: {text!r}")
                continue
            yield t_s, key, payload
    tally.counts["skipped"] += skipped


def _message_frame(msg: can.Message, tally: Tally) -> Frame | None:
    if msg.is_error_frame:
        tally.note("error_frames", "bus", f"an error frame at {msg.timestamp:.6f}")
        return None
    if msg.is_remote_frame:
        tally.counts["remote_frames"] += 1
        return None
    return msg.timestamp, msg.arbitration_id | (EXTENDED if msg.is_extended_id else 0), bytes(msg.data)


def frames_from_log(path: str | Path, tally: Tally, wanted: Collection[int] | None = None) -> Iterator[Frame]:
    """Frames of a log file, by its suffix: ``.log`` candump, else whatever
    ``can.LogReader`` reads (``.asc``, ``.blf``, ``.trc``, ``.csv``, ``.mf4``);
    ``wanted``: see :func:`read_candump` (a candump log's shortcut only)."""
    path = Path(path)
    if not path.is_file():
        raise InputError("file not found", source=str(path))
    if path.suffix.lower() == ".log":
        yield from read_candump(path, tally, wanted)
        return
    # ASC timestamps count from the file's start unless asked for: we want wall-clock ones.
    kwargs = {"relative_timestamp": False} if path.suffix.lower() == ".asc" else {}
    try:
        reader = can.LogReader(path, **kwargs)
    except ValueError as exc:
        raise InputError(f"not a CAN log python-can reads ({exc})", source=str(path)) from None
    with reader:
        for msg in reader:
            frame = _message_frame(msg, tally)
            if frame is not None:
                yield frame


def frames_from_bus(bus: can.BusABC, tally: Tally, stop: threading.Event, poll_s: float = 0.2) -> Iterator[Frame]:
    """Frames received on a live bus (SocketCAN, python-can's virtual bus, ...) until
    ``stop`` is set; the frame's time is its receive timestamp."""
    while not stop.is_set():
        msg = bus.recv(timeout=poll_s)
        if msg is None:
            continue
        frame = _message_frame(msg, tally)
        if frame is not None:
            yield frame
