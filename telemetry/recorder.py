"""The flight recorder: every accepted message appended to MCAP files, durably.

Durability: messages are written unchunked and each append ends with ``flush`` and
``os.fsync``, so when :meth:`FlightRecorder.append` returns, the records are on disk and
a crash (kill -9, power loss) costs nothing that was acknowledged. A file cut short is
read back up to its last complete record (:mod:`telemetry.reader`). Files rotate at the
UTC day of the records' log time or when they grow beyond ``max_bytes``.

Channels carry JSON with JSON-Schema schemas generated from the pydantic models of
:mod:`telemetry.schemas`; GPS also goes to ``/gps`` as ``foxglove.LocationFix`` so the
log opens on a map in Foxglove.
"""

from __future__ import annotations

import datetime as dt
import json
import os
import threading
from pathlib import Path
from typing import BinaryIO, Iterable

from mcap.writer import CompressionType, Writer
from pydantic import BaseModel

from .schemas import TOPICS

__all__ = ["FlightRecorder", "LOG_PATTERN", "RecorderClosed"]

LOG_PATTERN = "strategist-*.mcap"


class RecorderClosed(RuntimeError):
    """An append after :meth:`FlightRecorder.close` (e.g. a re-plan abandoned at shutdown
    finishing late): refused, so a closed log is never reopened as a new file."""


def _ns(t: dt.datetime) -> int:
    return int(round(t.timestamp() * 1e9))


class FlightRecorder:
    """Append-only MCAP log in a directory.

    Parameters
    ----------
    log_dir : path
        Where the files go (created if missing).
    max_bytes : int
        Rotate when the current file grows beyond this size.
    fsync : bool
        Force each append to disk before returning (turn off only for benchmarks of
        what durability costs).
    file_name : str, optional
        Write one file of this name and never rotate (a simulation's log).
    """

    def __init__(self, log_dir: str | Path, *, max_bytes: int = 256 * 1024 * 1024, fsync: bool = True,
                 file_name: str | None = None):
        self.log_dir = Path(log_dir)
        self.file_name = file_name
        self.log_dir.mkdir(parents=True, exist_ok=True)
        self.max_bytes = int(max_bytes)
        self.fsync = fsync
        self._lock = threading.Lock()
        self._fh: BinaryIO | None = None
        self._writer: Writer | None = None
        self._day: dt.date | None = None
        self._channels: dict[str, int] = {}
        self.path: Path | None = None
        self.appended = 0
        self.closed = False

    # -------------------------------------------------------------- files
    def _open(self, day: dt.date) -> Writer:
        self._close_file()
        stamp = dt.datetime.now(dt.timezone.utc).strftime("%H%M%S%f")
        self.path = self.log_dir / (self.file_name or f"strategist-{day:%Y%m%d}-{stamp}.mcap")
        self._fh = open(self.path, "wb")
        writer = self._writer = Writer(self._fh, use_chunking=False, compression=CompressionType.NONE)
        writer.start(profile="", library="solar-strategist")
        self._channels = {}
        self._day = day
        self._sync()
        return writer

    def _channel(self, topic: str) -> int:
        if topic not in self._channels:
            assert self._writer is not None  # a file is open
            schema_name, model = TOPICS[topic]
            schema_id = self._writer.register_schema(
                name=schema_name, encoding="jsonschema", data=json.dumps(model.model_json_schema()).encode())
            self._channels[topic] = self._writer.register_channel(topic=topic, message_encoding="json",
                                                                  schema_id=schema_id)
        return self._channels[topic]

    def _sync(self) -> None:
        assert self._fh is not None  # a file is open
        self._fh.flush()
        if self.fsync:
            os.fsync(self._fh.fileno())

    def _close_file(self) -> None:
        if self._writer is not None and self._fh is not None:  # (open and closed together)
            self._writer.finish()
            self._sync()
            self._fh.close()
        self._writer = self._fh = None

    # -------------------------------------------------------------- appends
    def append(self, topic: str, message: BaseModel, log_time: dt.datetime) -> None:
        """Append one message and make it durable."""
        self.append_many([(topic, message, log_time)])

    def append_encoded(self, topic: str, data: bytes, log_time: dt.datetime) -> None:
        """Append one message already encoded as its topic's JSON (e.g. a big forecast
        encoded in a worker process, off the service's GIL), and make it durable."""
        self.append_many([(topic, data, log_time)])

    def append_many(self, items: Iterable[tuple[str, BaseModel | bytes, dt.datetime]]) -> int:
        """Append messages (models, or their JSON already encoded; one fsync for all of
        them); returns how many."""
        # Serialise everything before writing anything: a message that cannot be written
        # (raises here) leaves the log as it was, never half a batch.
        encoded = [(topic, message if isinstance(message, bytes) else message.model_dump_json().encode(), log_time)
                   for topic, message, log_time in items]
        if not encoded:
            return 0
        with self._lock:
            if self.closed:
                raise RecorderClosed(f"flight recorder in {self.log_dir} is closed")
            for topic, data, log_time in encoded:
                day = log_time.astimezone(dt.timezone.utc).date()
                writer, fh = self._writer, self._fh
                if writer is None or fh is None or (self.file_name is None and (day != self._day
                                                                                or fh.tell() > self.max_bytes)):
                    writer = self._open(day)
                t = _ns(log_time)
                writer.add_message(self._channel(topic), log_time=t, data=data, publish_time=t)
            self._sync()
            self.appended += len(encoded)
        return len(encoded)

    def close(self) -> None:
        """Finish the current file (writes its summary and footer); later appends raise
        :class:`RecorderClosed`."""
        with self._lock:
            self.closed = True
            self._close_file()

    def files(self) -> list[Path]:
        return sorted(self.log_dir.glob(LOG_PATTERN))

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()
