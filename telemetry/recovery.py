"""Finishing flight logs a crash left torn (what ``mcap recover`` does, in Python).

The recorder writes unchunked and fsyncs each append, so after kill -9 or a power cut a
log holds every acknowledged message, but no summary and no footer: a seeking reader
(``mcap.reader.make_reader``) refuses it, and a non-seeking one in log-time order (its
default) raises at the torn end before yielding anything. :func:`finalise_torn_logs`
rewrites each such file with its index, summary and footer, keeping every complete
message (the partial record at the tail, never acknowledged, is dropped), so every MCAP
reader and Foxglove open it.

The rewrite goes to a temporary file beside the original, is fsynced, and then replaces
the original in one ``os.replace``: until that moment the original bytes are untouched,
so a crash during recovery loses nothing (the next start recovers again).
"""

from __future__ import annotations

import logging
import os
import struct
from dataclasses import dataclass
from pathlib import Path

from mcap.records import Attachment, Channel, Header, Message, Metadata, Schema
from mcap.stream_reader import StreamReader
from mcap.writer import CompressionType, Writer

from .recorder import LOG_PATTERN

__all__ = ["Recovered", "finalise_torn_logs", "finalise_torn_log", "is_finished"]

log = logging.getLogger("strategist.telemetry")

_MAGIC = struct.pack("<8B", 137, 77, 67, 65, 80, 48, 13, 10)
_FOOTER_OPCODE, _FOOTER_LENGTH = 0x02, 20  # summary_start u64, summary_offset_start u64, summary_crc u32
_TAIL = 1 + 8 + _FOOTER_LENGTH + len(_MAGIC)
_TMP_SUFFIX = ".recovering"  # not matched by LOG_PATTERN: a half-written rewrite is never read as a log


@dataclass(frozen=True)
class Recovered:
    """One torn log rewritten."""

    path: Path
    messages: int
    """Complete messages kept (all of them)."""
    dropped_bytes: int
    """Bytes of the torn tail that held no complete record."""
    reason: str
    """Where reading stopped (the reader's error at the torn end)."""


def is_finished(path: str | Path) -> bool:
    """Whether an MCAP file ends with a footer and the closing magic (a finished file)."""
    path = Path(path)
    size = path.stat().st_size
    if size < len(_MAGIC) + _TAIL:
        return False
    with open(path, "rb") as fh:
        fh.seek(-_TAIL, os.SEEK_END)
        tail = fh.read(_TAIL)
    opcode, length = tail[0], struct.unpack("<Q", tail[1:9])[0]
    return opcode == _FOOTER_OPCODE and length == _FOOTER_LENGTH and tail[-len(_MAGIC):] == _MAGIC


def finalise_torn_log(path: str | Path) -> Recovered | None:
    """Rewrite one torn file in place (atomically); None if it was finished already."""
    path = Path(path)
    if is_finished(path):
        return None
    tmp = path.with_name(path.name + _TMP_SUFFIX)
    kept, consumed, reason = 0, 0, "end of file"
    schema_ids: dict[int, int] = {0: 0}
    channel_ids: dict[int, int] = {}
    with open(path, "rb") as src, open(tmp, "wb") as dst:
        writer = Writer(dst, use_chunking=True, compression=CompressionType.NONE)
        started = False
        try:
            for rec in StreamReader(src, validate_crcs=True).records:
                if isinstance(rec, Header):
                    writer.start(profile=rec.profile, library=rec.library)
                    started = True
                elif isinstance(rec, Schema):
                    schema_ids[rec.id] = writer.register_schema(rec.name, rec.encoding, rec.data)
                elif isinstance(rec, Channel):
                    channel_ids[rec.id] = writer.register_channel(rec.topic, rec.message_encoding,
                                                                  schema_ids.get(rec.schema_id, 0), rec.metadata)
                elif isinstance(rec, Message):
                    writer.add_message(channel_ids[rec.channel_id], log_time=rec.log_time, data=rec.data,
                                       publish_time=rec.publish_time, sequence=rec.sequence)
                    kept += 1
                elif isinstance(rec, Metadata):
                    writer.add_metadata(rec.name, rec.metadata)
                elif isinstance(rec, Attachment):
                    writer.add_attachment(rec.create_time, rec.log_time, rec.name, rec.media_type, rec.data)
                # Indexes, statistics, data end and footer are rebuilt by the writer.
                consumed = src.tell()
        except Exception as exc:  # the torn tail: every record before it was complete
            reason = f"{type(exc).__name__}: {exc}"
        if not started:  # not even a header survived: an empty, valid log
            writer.start(profile="", library="solar-strategist (recovered)")
        writer.finish()
        dst.flush()
        os.fsync(dst.fileno())
        size = os.fstat(src.fileno()).st_size
    os.replace(tmp, path)
    _fsync_dir(path.parent)
    out = Recovered(path, kept, max(0, size - consumed), reason)
    log.warning("flight log %s was not finished (a crash?): rewritten with its index, %d messages kept (%s)",
                path, kept, reason)
    return out


def finalise_torn_logs(log_dir: str | Path) -> list[Recovered]:
    """Finish every torn recorder log in ``log_dir`` (see the module's docstring)."""
    log_dir = Path(log_dir)
    if not log_dir.is_dir():
        return []
    for stale in log_dir.glob(LOG_PATTERN + _TMP_SUFFIX):
        stale.unlink()  # a rewrite a crash interrupted: its original is still in place
    return [r for p in sorted(log_dir.glob(LOG_PATTERN)) if (r := finalise_torn_log(p)) is not None]


def _fsync_dir(directory: Path) -> None:
    try:
        fd = os.open(directory, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:  # some filesystems cannot fsync a directory
        pass
    finally:
        os.close(fd)
