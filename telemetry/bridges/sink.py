"""Records to the service, in batches, from a thread of their own.

The service's ``POST /v1/telemetry`` is all or nothing and idempotent (a record sent
twice counts once), so the delivery retries a batch, with backoff, until the service
takes it, and a record the service refuses (a GPS fix off the route, a time in the
future: a 422 naming the record) is tallied and dropped while the rest of its batch is
sent again. Whoever put records in is told, in order, once they are on the service's
disk: the MQTT bridge acknowledges its broker's messages only then.
"""

from __future__ import annotations

import json
import logging
import threading
import time
from collections import deque
from dataclasses import dataclass
from typing import Callable, Protocol, TextIO

import httpx

from strategist.errors import InputError

from ..schemas import TelemetryRecord
from .records import Tally

__all__ = ["Sink", "Refused", "Unavailable", "TooLarge", "HttpSink", "JsonLinesSink", "Delivery", "dumps_counts"]

log = logging.getLogger("strategist.bridge")


class Refused(Exception):
    """The service refused records of a batch (and kept none of it): ``(index, reason)``."""

    def __init__(self, errors: list[tuple[int | None, str]]):
        super().__init__("; ".join(m for _, m in errors))
        self.errors = errors


class Unavailable(Exception):
    """The service cannot take the batch now (down, restarting, overloaded): retry."""


class TooLarge(Exception):
    """The batch is larger than the service takes in one request (413): send it in parts."""


class Sink(Protocol):
    def send(self, records: list[TelemetryRecord]) -> dict:
        """Deliver the batch durably; returns the service's answer (``accepted``,
        ``duplicates``); raises Refused, Unavailable, TooLarge or InputError (not retried)."""


def _body(records: list[TelemetryRecord]) -> str:
    return "[" + ",".join(r.model_dump_json(exclude_none=True) for r in records) + "]"


class HttpSink:
    """``POST /v1/telemetry`` of a running ``strategist serve`` at ``url``, write token ``token``."""

    def __init__(self, url: str, token: str, timeout_s: float = 30.0):
        self.url = url.rstrip("/")
        self._client = httpx.Client(base_url=self.url, timeout=timeout_s,
                                    headers={"Authorization": f"Bearer {token}", "content-type": "application/json"})

    def send(self, records: list[TelemetryRecord]) -> dict:
        try:
            r = self._client.post("/v1/telemetry", content=_body(records))
        except httpx.TransportError as exc:
            raise Unavailable(f"{self.url}: {type(exc).__name__}: {exc}") from None
        if r.status_code == 200:
            return r.json()
        if r.status_code in (401, 403):
            raise InputError(f"the service at {self.url} refused the write token (HTTP {r.status_code}): give it "
                             "with --token or STRATEGIST_WRITE_TOKEN", field="token")
        if r.status_code == 413:
            raise TooLarge(f"{len(records)} records are more than {self.url} takes in one request")
        if r.status_code == 422:
            errors = []
            for item in r.json().get("detail", []):
                loc = item.get("loc", [])
                index = loc[1] if len(loc) > 1 and isinstance(loc[1], int) else None
                errors.append((index, item.get("msg", "refused")))
            raise Refused(errors)
        raise Unavailable(f"{self.url}: HTTP {r.status_code}: {r.text[:200]}")

    def close(self) -> None:
        self._client.close()


class JsonLinesSink:
    """Records as JSON lines (the body of ``POST /v1/telemetry`` each), e.g. to check a map."""

    def __init__(self, stream: TextIO):
        self.stream = stream

    def send(self, records: list[TelemetryRecord]) -> dict:
        self.stream.write("".join(r.model_dump_json(exclude_none=True) + "\n" for r in records))
        self.stream.flush()
        return {"accepted": len(records), "duplicates": 0}


@dataclass
class _Entry:
    records: list[TelemetryRecord]
    ack: Callable[[], None] | None


class Delivery:
    """Batches records to a :class:`Sink` from a worker thread.

    Parameters
    ----------
    sink : Sink
    tally : Tally
        Refused records are tallied as ``refused``.
    batch_records : int
        The most records in one request.
    flush_s : float
        The longest a record waits for its batch to fill.
    backoff_s : (float, float)
        First and longest wait between retries while the service is unavailable (doubling).
    """

    def __init__(self, sink: Sink, tally: Tally, *, batch_records: int = 500, flush_s: float = 1.0,
                 backoff_s: tuple[float, float] = (0.5, 30.0)):
        self.sink, self.tally = sink, tally
        self.batch_records, self.flush_s, self.backoff_s = batch_records, flush_s, backoff_s
        self.accepted = self.duplicates = self.retries = 0
        self.error: Exception | None = None
        """A fatal error of the worker (a refused token): the bridge stops with it."""
        self._queue: deque[_Entry] = deque()
        self._queued_records = 0
        self._oldest: float | None = None
        self._cond = threading.Condition()
        self._closing = self._abandon = False
        self._busy = False
        self._thread = threading.Thread(target=self._work, name="bridge-delivery", daemon=True)
        self._thread.start()

    def put(self, records: list[TelemetryRecord], ack: Callable[[], None] | None = None) -> None:
        """Queue records (maybe none); ``ack`` is called once they, and all put before them,
        are delivered. Raises the worker's fatal error, if it had one."""
        if self.error is not None:
            raise self.error
        with self._cond:
            self._queue.append(_Entry(records, ack))
            self._queued_records += len(records)
            if records and self._oldest is None:
                self._oldest = time.monotonic()
            self._cond.notify_all()

    @property
    def pending(self) -> int:
        """Records queued or being sent."""
        return self._queued_records

    def close(self, drain: bool = True, timeout_s: float | None = None) -> None:
        """Stop the worker: with ``drain``, after it delivered everything queued (waiting up
        to ``timeout_s``); without, at once (what is queued stays undelivered, unacknowledged)."""
        with self._cond:
            self._closing = True
            self._abandon = not drain
            self._cond.notify_all()
        self._thread.join(timeout_s)
        if self._thread.is_alive():  # still retrying: give up on what is left
            with self._cond:
                self._abandon = True
                self._cond.notify_all()
        if self.error is not None:
            raise self.error

    # ------------------------------------------------------------------ worker
    def _take(self) -> list[_Entry] | None:
        """The next batch: up to ``batch_records`` records, with the record-less entries
        before its last record (an MQTT message whose value waits for the next record is
        acknowledged with that record, not before). None: stop."""
        with self._cond:
            while True:
                if self._abandon:
                    return None
                if self._queued_records:
                    assert self._oldest is not None  # (set with the first record queued)
                    elapsed = time.monotonic() - self._oldest
                    if self._queued_records >= self.batch_records or elapsed >= self.flush_s or self._closing:
                        break
                    timeout = self.flush_s - elapsed
                elif self._closing:
                    return None  # what is left waits for a record that will not come: not acknowledged
                else:
                    timeout = None
                self._cond.wait(timeout)
            batch: list[_Entry] = []
            n = last = 0
            for entry in self._queue:
                if entry.records and n and n + len(entry.records) > self.batch_records:
                    break
                batch.append(entry)
                n += len(entry.records)
                if entry.records:
                    last = len(batch)
                if n >= self.batch_records:
                    break
            batch = batch[:last]
            for _ in batch:
                self._queue.popleft()
            self._oldest = time.monotonic() if any(e.records for e in self._queue) else None
            return batch

    def _work(self) -> None:
        while True:
            batch = self._take()
            if batch is None:
                return
            records = [r for e in batch for r in e.records]
            try:
                if records and not self._deliver(records):
                    return  # abandoned while the service was away: nothing acknowledged
            except InputError as exc:
                self.error = exc
                log.error("%s", exc)
                return
            with self._cond:
                self._queued_records -= len(records)
            for entry in batch:
                if entry.ack is not None:
                    entry.ack()

    def _deliver(self, records: list[TelemetryRecord]) -> bool:
        """Send until the service has every record it will take; False if abandoned."""
        wait_s = self.backoff_s[0]
        while records:
            try:
                answer = self.sink.send(records)
            except Refused as exc:
                bad = {i for i, _ in exc.errors if i is not None and 0 <= i < len(records)}
                if not bad:  # nothing names a record: the whole batch is refused
                    bad = set(range(len(records)))
                for i, reason in exc.errors:
                    self.tally.note("refused", "service", f"the service refused record {i}: {reason}")
                records = [r for i, r in enumerate(records) if i not in bad]
                continue
            except TooLarge:
                if len(records) == 1:
                    self.tally.note("refused", "service", "the service refused a record as too large")
                    return True
                half = len(records) // 2
                return self._deliver(records[:half]) and self._deliver(records[half:])
            except Unavailable as exc:
                self.retries += 1
                log.warning("service unavailable (%s); retrying in %.1f s", exc, wait_s)
                with self._cond:
                    if self._cond.wait_for(lambda: self._abandon, timeout=wait_s):
                        return False
                wait_s = min(2 * wait_s, self.backoff_s[1])
                continue
            self.accepted += int(answer.get("accepted", 0))
            self.duplicates += int(answer.get("duplicates", 0))
            return True
        return True

    def counts(self) -> dict[str, int]:
        return {"accepted": self.accepted, "duplicates": self.duplicates, "retries": self.retries,
                "undelivered": self._queued_records}


def dumps_counts(*parts: dict[str, int]) -> str:
    """One JSON line of a bridge's counts (the summary the CLI prints)."""
    out: dict[str, int] = {}
    for p in parts:
        out.update(p)
    return json.dumps(out, sort_keys=True)
