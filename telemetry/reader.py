"""Reading flight-recorder logs back as typed messages, also torn (crashed) files.

``read_log`` iterates one or several MCAP files in order and yields
:class:`LogMessage` items whose ``message`` is the pydantic model of the topic. A file
that was never finished (the process was killed) is read with MCAP's non-seeking reader
up to its last complete record; the torn tail is reported in ``LogReport``, not raised.
"""

from __future__ import annotations

import datetime as dt
import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Iterable, Iterator

from mcap.reader import NonSeekingReader

from .recorder import LOG_PATTERN
from .schemas import TOPICS

__all__ = ["LogMessage", "LogReport", "read_log", "log_files", "to_dataframe"]


@dataclass(frozen=True)
class LogMessage:
    topic: str
    log_time: dt.datetime
    message: Any  # the topic's pydantic model (TOPICS), or its JSON payload when not decoded
    file: Path


@dataclass
class LogReport:
    """What reading found: counts per topic and files cut short."""

    files: list[Path] = field(default_factory=list)
    counts: dict[str, int] = field(default_factory=dict)
    torn: list[tuple[Path, str]] = field(default_factory=list)
    undecodable: int = 0


def log_files(paths: Iterable[str | Path] | str | Path) -> list[Path]:
    """MCAP files named by ``paths`` (files, or directories holding recorder logs), sorted."""
    if isinstance(paths, (str, Path)):
        paths = [paths]
    out: list[Path] = []
    for p in map(Path, paths):
        if p.is_dir():
            out.extend(sorted(p.glob(LOG_PATTERN)))
        elif p.exists() or p.suffix == ".mcap":
            out.append(p)  # a missing .mcap file is an error when read; a missing directory is empty
    return out


def read_log(paths, topics: Iterable[str] | None = None, report: LogReport | None = None,
             decode: Iterable[str] | None = None) -> Iterator[LogMessage]:
    """Messages of the logs, file by file in order of writing.

    ``decode``: topics whose payload is parsed into its model (default: all); the
    others come with ``message=None`` (cheap, e.g. to count records).
    """
    decode = None if decode is None else set(decode)
    wanted = set(topics) if topics is not None else None
    report = report if report is not None else LogReport()
    for path in log_files(paths):
        report.files.append(path)
        with open(path, "rb") as fh:
            it = NonSeekingReader(fh, validate_crcs=True).iter_messages(log_time_order=False)
            while True:
                try:
                    schema, channel, msg = next(it)
                except StopIteration:
                    break
                except Exception as exc:  # a torn tail: everything before it was complete
                    report.torn.append((path, f"{type(exc).__name__}: {exc}"))
                    break
                topic = channel.topic
                if wanted is not None and topic not in wanted:
                    continue
                model = TOPICS.get(topic, (None, None))[1]
                obj = None
                if decode is None or topic in decode:
                    try:
                        payload = json.loads(msg.data)
                        obj = model.model_validate(payload) if model is not None else payload
                    except Exception:
                        report.undecodable += 1
                        continue
                report.counts[topic] = report.counts.get(topic, 0) + 1
                yield LogMessage(topic, dt.datetime.fromtimestamp(msg.log_time / 1e9, dt.timezone.utc), obj, path)


def to_dataframe(paths, topic: str = "/telemetry"):
    """One topic of the logs as a pandas DataFrame (one row per message, fields as columns)."""
    import pandas as pd

    rows = []
    for m in read_log(paths, topics=[topic]):
        d = m.message.model_dump(mode="json") if hasattr(m.message, "model_dump") else dict(m.message)
        d["log_time"] = m.log_time
        rows.append(d)
    df = pd.DataFrame(rows)
    for col in ("time", "log_time", "received_at", "requested_at", "created_at"):
        if col in df:
            df[col] = pd.to_datetime(df[col], utc=True, format="ISO8601")
    return df
