"""The service's advice and plans out to the team's MQTT broker, for displays that already
read it (a driver display, Grafana's MQTT data source, Node-RED): no code of ours there.

Topics (``[service] mqtt_prefix``, default ``solar``; each can be renamed):

- ``PREFIX/advice``: the body of ``GET /v1/advice``, retained, QoS 1, published when a
  plan is served and every ``mqtt_advice_period_s`` (the target speed changes with the
  car's place);
- ``PREFIX/plan``: the served plan (id, status, totals, control stops, camps, and speed
  and SoC by km), retained, QoS 1, published when a plan is served;
- ``PREFIX/status``: ``online``, or ``offline`` (retained; the broker publishes it as the
  will if the service dies).

Retained messages are what a display that connects later gets at once. After a lost
connection the client reconnects with backoff and publishes the current ones again.
"""

from __future__ import annotations

import json
import logging
import threading
import uuid
from typing import Any

from fastapi.encoders import jsonable_encoder

from telemetry import PlanRecord
from telemetry.bridges.broker import BrokerOptions, make_client

__all__ = ["MqttPublisher", "plan_message"]

log = logging.getLogger("strategist.service")

_PLAN_NODE_FIELDS = ("distance_km", "speed_kmh", "soc", "wall_time")
"""What a display draws of a plan's nodes (the full plan is GET /v1/plan)."""


def plan_message(rec: PlanRecord) -> dict[str, Any]:
    """The ``PREFIX/plan`` payload of a served plan record."""
    plan = rec.plan or {}
    nodes = plan.get("nodes") or {}
    return {"plan_id": rec.plan_id, "created_at": rec.created_at.isoformat(), "status": rec.status,
            "message": rec.message, "totals": plan.get("totals") or {}, "control_stops": plan.get("control_stops", []),
            "camps": plan.get("camps", []), "nodes": {k: nodes.get(k, []) for k in _PLAN_NODE_FIELDS}}


class MqttPublisher:
    """Publishes a :class:`~service.runtime.ServiceRuntime`'s advice and plans (its settings'
    ``mqtt*`` fields). ``start`` after the runtime, ``close`` before it."""

    def __init__(self, runtime):
        s = runtime.settings
        self.runtime = runtime
        self.opts = BrokerOptions.parse(s.mqtt, username=s.mqtt_username,
                                        password=s.mqtt_password.get_secret_value() if s.mqtt_password else None,
                                        cafile=s.mqtt_cafile)
        prefix = s.mqtt_prefix.rstrip("/")
        self.advice_topic = s.mqtt_advice_topic or f"{prefix}/advice"
        self.plan_topic = s.mqtt_plan_topic or f"{prefix}/plan"
        self.status_topic = f"{prefix}/status"
        self.period_s = s.mqtt_advice_period_s
        self.client = make_client(self.opts, f"strategist-service-{uuid.uuid4().hex[:8]}")
        self.client.will_set(self.status_topic, "offline", qos=1, retain=True)
        self.client.on_connect = self._on_connect
        self._wake = threading.Event()
        self._stop = threading.Event()
        self._plan_due = True
        self._thread = threading.Thread(target=self._run, name="mqtt-publisher", daemon=True)
        runtime.plan_listeners.append(self._plan_served)

    def start(self) -> None:
        self.client.connect_async(self.opts.host, self.opts.port, self.opts.keepalive_s)
        self.client.loop_start()
        self._thread.start()

    def close(self, timeout_s: float = 2.0) -> None:
        self._stop.set()
        self._wake.set()
        self._thread.join(timeout_s)
        if self.client.is_connected():  # a clean stop says so (the will is for a crash)
            self.client.publish(self.status_topic, "offline", qos=1, retain=True).wait_for_publish(timeout_s)
        self.client.disconnect()
        self.client.loop_stop()

    def _on_connect(self, client, userdata, flags, reason_code, properties) -> None:
        if reason_code.is_failure:
            log.warning("MQTT broker %s:%d refused the connection: %s", self.opts.host, self.opts.port, reason_code)
            return
        log.info("publishing advice to %s, plans to %s on %s:%d", self.advice_topic, self.plan_topic,
                 self.opts.host, self.opts.port)
        client.publish(self.status_topic, "online", qos=1, retain=True)
        self._plan_due = True  # a new broker (or one restarted without its store) has none
        self._wake.set()

    def _plan_served(self, rec: PlanRecord) -> None:
        self._plan_due = True
        self._wake.set()

    def _run(self) -> None:
        while not self._stop.is_set():
            self._wake.wait(self.period_s)
            self._wake.clear()
            if self._stop.is_set() or not self.client.is_connected():
                continue
            try:
                self._publish()
            except Exception:
                log.exception("MQTT publish failed")

    def _publish(self) -> None:
        if self._plan_due:
            rec = self.runtime.plan
            if rec is not None:
                self._plan_due = False
                self.client.publish(self.plan_topic, json.dumps(plan_message(rec)), qos=1, retain=True)
        try:
            advice = self.runtime.advice()
        except LookupError:  # no plan yet
            return
        self.client.publish(self.advice_topic, json.dumps(jsonable_encoder(advice)), qos=1, retain=True)
