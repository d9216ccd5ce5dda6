"""The team's MQTT broker to the service: subscribe (paho-mqtt, MQTT 5, QoS 1), turn messages
into telemetry records, deliver them, and only then acknowledge the messages.

Two shapes of traffic:

- no map: ``PREFIX/telemetry`` carries the body of ``POST /v1/telemetry`` (one record or
  a list), forwarded as it is;
- a map (:mod:`telemetry.bridges.mapping`, ``kind="mqtt"``): one signal per topic (the
  payload a plain number) or several per message (a JSON object, each signal's ``key`` a
  dotted path into it), assembled into records as the CAN bridge does. With
  ``[time] source = "payload"`` the JSON messages' own time is the records' clock, and a
  plain value is timed on that clock at its arrival.

Nothing acknowledged is lost: the session is persistent (the broker keeps it a week), and
a message is acknowledged only when the records it went into are on the service's disk
(:class:`telemetry.bridges.sink.Delivery`), so after a broker restart, a bridge restart or
a service outage the broker sends again whatever was not. The records sent twice are
counted once by the service. A message that is not telemetry is tallied and acknowledged
(sending it again would not mend it).
"""

from __future__ import annotations

import datetime as dt
import json
import logging
import threading
import time
from functools import partial
from typing import Any

from paho.mqtt.subscribeoptions import SubscribeOptions
from pydantic import ValidationError

from strategist.errors import InputError

from ..schemas import TelemetryRecord
from .broker import BrokerOptions, make_client, session_properties
from .mapping import BridgeMap
from .records import RecordAssembler, Tally
from .sink import Delivery

__all__ = ["MqttBridge"]

log = logging.getLogger("strategist.bridge")

_REFUSED_LOGIN = ("Bad user name or password", "Not authorized")


def _path(payload: Any, key: str) -> Any:
    for part in key.split("."):
        if not isinstance(payload, dict) or part not in payload:
            return None
        payload = payload[part]
    return payload


def _number(value: Any) -> float | None:
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        return None
    return float(value)


def _unix_time(value: Any) -> float | None:
    """A payload's time: ISO 8601 with an offset, or Unix seconds."""
    if isinstance(value, str):
        try:
            t = dt.datetime.fromisoformat(value)
        except ValueError:
            return None
        return t.timestamp() if t.tzinfo is not None else None
    return _number(value)


class MqttBridge:
    """Subscribes to the map's topics (or ``PREFIX/telemetry``) and feeds ``delivery``.

    Call :meth:`start`, then :meth:`stop`; :attr:`error` is set when the broker refuses
    the login (the CLI stops with it: exit 2).
    """

    def __init__(self, opts: BrokerOptions, delivery: Delivery, tally: Tally, *, bmap: BridgeMap | None = None,
                 prefix: str = "solar", client_id: str = "strategist-ingest"):
        self.opts, self.delivery, self.tally, self.map = opts, delivery, tally, bmap
        self.assembler = RecordAssembler(bmap, tally) if bmap is not None else None
        self.routes: dict[str, list[tuple[int, str | None]]] = {}
        """Topic -> (source index, key path or None: the payload is the value)."""
        if bmap is None or self.assembler is None:
            self.routes[f"{prefix}/telemetry"] = []
        else:
            for i, source in enumerate(self.assembler.sources):
                topic = source.topic
                assert topic is not None  # (an MQTT map's sources name topics: read_map checks)
                if any(c in topic for c in "+#"):
                    raise InputError(f"topic {topic!r}: name one topic, not a wildcard", source=bmap.path,
                                     field=f"signals.{source.field}")
                self.routes.setdefault(topic, []).append((i, source.key))
        self.messages = 0
        self.connections = 0
        self.connected = threading.Event()
        self.error: InputError | None = None
        self._generation = 0
        self._payload_offset_s = 0.0
        """Payload clock minus ours, from the newest message that carried its time."""
        self.client = make_client(opts, client_id, manual_ack=True)
        self.client.on_connect = self._on_connect
        self.client.on_disconnect = self._on_disconnect
        self.client.on_message = self._on_message

    def start(self) -> None:
        self.client.connect_async(self.opts.host, self.opts.port, self.opts.keepalive_s, clean_start=False,
                                  properties=session_properties())
        self.client.loop_start()

    def stop(self) -> None:
        self.client.disconnect()
        self.client.loop_stop()

    # ------------------------------------------------------------------ paho callbacks (its thread)
    def _on_connect(self, client, userdata, flags, reason_code, properties) -> None:
        if reason_code.is_failure:
            log.warning("broker %s:%d refused the connection: %s", self.opts.host, self.opts.port, reason_code)
            if str(reason_code) in _REFUSED_LOGIN:
                self.error = InputError(f"the broker {self.opts.host}:{self.opts.port} refused the login: "
                                        f"{reason_code}", field="username")
            return
        # Acknowledgements owed on an earlier connection are not sent on this one: their
        # packet ids belong to that connection (the broker sends those messages again).
        self._generation += 1
        self.connections += 1
        client.subscribe([(topic, SubscribeOptions(qos=1)) for topic in self.routes])
        log.info("connected to %s:%d (session %s), subscribed to %s", self.opts.host, self.opts.port,
                 "resumed" if flags.session_present else "new", ", ".join(self.routes))
        self.connected.set()

    def _on_disconnect(self, client, userdata, flags, reason_code, properties) -> None:
        self.connected.clear()
        if reason_code.is_failure:
            log.warning("lost the broker %s:%d (%s); reconnecting with backoff", self.opts.host, self.opts.port,
                        reason_code)

    def _on_message(self, client, userdata, msg) -> None:
        self.messages += 1
        ack = partial(self._ack, self._generation, msg.mid) if msg.qos > 0 else None
        try:
            payload = msg.payload.decode("utf-8")
        except UnicodeDecodeError:
            payload = None
        if self.assembler is None:
            records = self._records(msg.topic, payload)
        else:
            records = self._assemble(msg.topic, payload)
        self.delivery.put(records, ack)

    def _ack(self, generation: int, mid: int) -> None:
        if generation == self._generation:
            self.client.ack(mid, 1)

    # ------------------------------------------------------------------ payloads
    def _records(self, topic: str, payload: str | None) -> list[TelemetryRecord]:
        """``PREFIX/telemetry``: the body of POST /v1/telemetry; bad records are tallied."""
        try:
            body = json.loads(payload) if payload is not None else None
        except ValueError:
            body = None
        if not isinstance(body, (dict, list)):
            self.tally.note("undecodable", topic, f"{topic}: not a JSON record or list: {str(payload)[:80]!r}")
            return []
        out = []
        for i, item in enumerate(body if isinstance(body, list) else [body]):
            try:
                # As the service reads its body: strictly ("12.5" is no number).
                out.append(TelemetryRecord.model_validate_json(json.dumps(item), strict=True))
            except ValidationError as exc:
                err = exc.errors()[0]
                where = ".".join(map(str, err["loc"])) or "record"
                self.tally.note("undecodable", topic, f"{topic}: record {i}: {where}: {err['msg']}")
        return out

    def _assemble(self, topic: str, payload: str | None) -> list[TelemetryRecord]:
        assert self.map is not None and self.assembler is not None  # (called with a map only)
        routes = self.routes.get(topic, ())
        parsed: Any = None
        if payload is not None and any(key is not None for _, key in routes) or self.map.time_source == "payload":
            try:
                parsed = json.loads(payload) if payload is not None else None
            except ValueError:
                parsed = None
        t_s = time.time() + self._payload_offset_s
        stamped = None
        if self.map.time_source == "payload" and isinstance(parsed, dict) and self.map.time_key in parsed:
            stamped = _unix_time(parsed[self.map.time_key])
            if stamped is None:
                self.tally.note("undecodable", topic, f"{topic}: {self.map.time_key} = {parsed[self.map.time_key]!r}"
                                                      " is no time (ISO 8601 with offset, or Unix seconds)")
                return []
            # Messages without a time (plain values) are put on the payloads' clock.
            self._payload_offset_s = stamped - time.time()
            t_s = stamped
        for i, key in routes:
            if key is None:
                try:
                    raw = float(payload) if payload is not None else None
                except ValueError:
                    raw = None
            else:
                raw = _number(_path(parsed, key))
            if raw is None:
                self.tally.note("undecodable", f"{topic} {key or ''}",
                                f"{topic}{f' [{key}]' if key else ''}: no number in {str(payload)[:80]!r}")
                continue
            self.assembler.put(i, t_s, raw)
        # On the payloads' clock, only a message carrying its time may complete a record.
        if self.map.time_source == "payload" and stamped is None:
            return []
        # A tenth of a period as slack: messages once a period, a little early, each make one.
        if self.assembler.due(t_s + 0.1 * self.map.period_s):
            rec = self.assembler.emit(t_s)
            return [] if rec is None else [rec]
        return []
