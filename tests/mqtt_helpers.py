"""A real Mosquitto broker for tests (Debian's ``mosquitto``, which .ci/run installs): on a
free port, its store in the test's directory so a restart keeps sessions and retained
messages; and a paho client that records what it receives and which of its publishes the
broker acknowledged. Tests skip with the reason where mosquitto is not installed."""

from __future__ import annotations

import json
import os
import shutil
import signal
import socket
import subprocess
import threading
import time
from pathlib import Path

import paho.mqtt.client as mqtt
import pytest
from service_helpers import _free_port

MOSQUITTO = shutil.which("mosquitto", path=os.environ.get("PATH", "") + ":/usr/sbin:/usr/local/sbin")


def need_mosquitto() -> str:
    if MOSQUITTO is None:
        pytest.skip("mosquitto is not installed (Debian package mosquitto; .ci/run installs it)")
    return MOSQUITTO


class Broker:
    """``mosquitto -c`` on 127.0.0.1:``port`` with persistence in ``directory``."""

    def __init__(self, directory: Path, extra: str = "", *, anonymous: bool = True):
        self.binary = need_mosquitto()
        self.dir = directory
        self.dir.mkdir(parents=True, exist_ok=True)
        self.port = _free_port()
        self.conf = self.dir / "mosquitto.conf"
        self.conf.write_text(f"listener {self.port} 127.0.0.1\nallow_anonymous {'true' if anonymous else 'false'}\n"
                             f"persistence true\npersistence_location {self.dir}/\nmax_queued_messages 100000\n"
                             f"log_dest file {self.dir}/mosquitto.log\n{extra}"
                             # as root mosquitto drops to user mosquitto, who cannot write the test's directory
                             "user root\n")
        self.proc: subprocess.Popen | None = None
        self.start()

    def start(self, timeout_s: float = 10) -> None:
        self.proc = subprocess.Popen([self.binary, "-c", str(self.conf)], stdout=subprocess.DEVNULL,
                                     stderr=subprocess.DEVNULL)
        deadline = time.time() + timeout_s
        while time.time() < deadline:
            try:
                with socket.create_connection(("127.0.0.1", self.port), timeout=0.2):
                    return
            except OSError:
                if self.proc.poll() is not None:
                    break
                time.sleep(0.05)
        raise RuntimeError("mosquitto did not start: " + (self.dir / "mosquitto.log").read_text()[-1000:])

    def stop(self, sig: int = signal.SIGTERM) -> None:
        """SIGTERM: mosquitto saves its store and exits (as a broker restarted mid-race)."""
        if self.proc is not None and self.proc.poll() is None:
            self.proc.send_signal(sig)
            self.proc.wait(timeout=10)

    @property
    def address(self) -> str:
        return f"127.0.0.1:{self.port}"


class Client:
    """A paho client (MQTT 5): ``published`` are the mids the broker acknowledged,
    ``received`` topic -> payloads (text)."""

    def __init__(self, broker: Broker, client_id: str, *, subscribe: tuple[str, ...] = ()):
        self.acked: set[int] = set()
        self.received: dict[str, list[str]] = {}
        self.lock = threading.Lock()
        self.topics = subscribe
        self.client = mqtt.Client(callback_api_version=mqtt.CallbackAPIVersion.VERSION2, client_id=client_id,
                                  protocol=mqtt.MQTTv5)
        self.client.reconnect_delay_set(1, 2)
        self.client.on_connect = lambda c, u, f, rc, p: [c.subscribe(t, qos=1) for t in self.topics]
        self.client.on_publish = self._on_publish
        self.client.on_message = self._on_message
        self.client.connect("127.0.0.1", broker.port)
        self.client.loop_start()

    def _on_publish(self, client, userdata, mid, reason_code, properties) -> None:
        with self.lock:
            self.acked.add(mid)

    def _on_message(self, client, userdata, msg) -> None:
        with self.lock:
            self.received.setdefault(msg.topic, []).append(msg.payload.decode())

    def publish(self, topic: str, payload) -> int:
        text = payload if isinstance(payload, str) else json.dumps(payload)
        return self.client.publish(topic, text, qos=1).mid

    def last(self, topic: str, timeout_s: float = 30, where=lambda text: True) -> str:
        """The newest payload on ``topic`` that satisfies ``where`` (waiting for one)."""
        deadline = time.time() + timeout_s
        while time.time() < deadline:
            with self.lock:
                hits = [p for p in self.received.get(topic, []) if where(p)]
            if hits:
                return hits[-1]
            time.sleep(0.05)
        raise AssertionError(f"nothing on {topic} within {timeout_s} s (got {list(self.received)})")

    def close(self) -> None:
        self.client.disconnect()
        self.client.loop_stop()
