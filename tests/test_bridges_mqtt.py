"""The MQTT bridge against a real Mosquitto broker: a map's topics (plain values and JSON
messages) assembled into records, a message that is not telemetry counted, a refused
login an error at start. (The service end to end, and the broker and bridge killed
mid-race: tests/test_bridges_service.py.)"""

from __future__ import annotations

import datetime as dt
import shutil
import subprocess
import sys
import time

import pytest
from mqtt_helpers import Broker, Client, need_mosquitto

from strategist.model.route import load_route
from telemetry.bridges import Delivery, Tally, parse_map
from telemetry.bridges.broker import BrokerOptions
from telemetry.bridges.mqtt_in import MqttBridge

MAP = {
    "time": {"source": "payload", "key": "time"},
    "record": {"period_s": 1.0},
    "signals": {
        "soc": {"topic": "car/bms/soc_pct", "scale": 0.01},
        "battery_current_a": {"topic": "car/bms/current_a"},
        "battery_voltage_v": {"topic": "car/bms/voltage_v"},
        "speed_kmh": {"topic": "car/gps", "key": "speed_ms", "scale": 3.6},
        "lat": {"topic": "car/gps", "key": "position.lat"},
        "lon": {"topic": "car/gps", "key": "position.lon"},
    },
}


class ListSink:
    def __init__(self):
        self.records = []

    def send(self, records):
        self.records.extend(records)
        return {"accepted": len(records), "duplicates": 0}


def _wait(predicate, timeout_s=15):
    deadline = time.time() + timeout_s
    while time.time() < deadline:
        if predicate():
            return True
        time.sleep(0.05)
    return False


def test_map_topics_to_records(broker):
    """Plain numbers on per-signal topics and a JSON message with the GPS: one record a
    period of the payload's time, values scaled into our fields' units."""
    route = load_route()
    sink, tally = ListSink(), Tally()
    delivery = Delivery(sink, tally, flush_s=0.1)
    bridge = MqttBridge(BrokerOptions.parse(broker.address), delivery, tally, bmap=parse_map(MAP, "mqtt"),
                        client_id="test-map")
    bridge.start()
    pub = Client(broker, "test-map-pub")
    try:
        assert bridge.connected.wait(10)
        time.sleep(0.3)  # the subscription is in place
        t0 = dt.datetime(2025, 8, 23, 23, 0, tzinfo=dt.timezone.utc)
        for k in range(6):
            lat, lon = route.position_at(1000.0 + 20.0 * k)
            pub.publish("car/bms/soc_pct", str(90.0 - k))
            pub.publish("car/bms/current_a", "7.5")
            pub.publish("car/bms/voltage_v", "121.0")
            pub.publish("car/gps", {"time": (t0 + dt.timedelta(seconds=k)).isoformat(), "speed_ms": 20.0,
                                    "position": {"lat": float(lat), "lon": float(lon)}})
            time.sleep(0.05)
        pub.publish("car/bms/soc_pct", "not a number")
        pub.publish("car/gps", {"time": "yesterday", "speed_ms": 20.0})
        assert _wait(lambda: len(sink.records) >= 5 and tally.counts["undecodable"] >= 2)
    finally:
        pub.close()
        bridge.stop()
        delivery.close(drain=False)
    recs = sink.records
    # The GPS message carries the time: records at t0+1 s ... t0+5 s (the first a period in).
    assert [r.time for r in recs] == [t0 + dt.timedelta(seconds=k) for k in range(1, 6)]
    for k, r in enumerate(recs, 1):
        assert r.speed_kmh == pytest.approx(72.0)
        assert r.soc == pytest.approx((90.0 - k) / 100)  # the SoC published just before that GPS message
        assert r.battery_power_w == pytest.approx(7.5 * 121.0)
        lat, lon = route.position_at(1000.0 + 20.0 * k)
        assert (r.lat, r.lon) == (pytest.approx(float(lat)), pytest.approx(float(lon)))
    assert tally.counts["undecodable"] == 2


def test_no_map_prefix_topic(broker):
    """Without a map PREFIX/telemetry carries POST /v1/telemetry bodies: one record or a
    list; a record the service would refuse is counted, the rest go on."""
    sink, tally = ListSink(), Tally()
    delivery = Delivery(sink, tally, flush_s=0.1)
    bridge = MqttBridge(BrokerOptions.parse(broker.address), delivery, tally, prefix="team7", client_id="test-nomap")
    bridge.start()
    pub = Client(broker, "test-nomap-pub")
    rec = {"time": "2025-08-23T23:00:00Z", "distance_km": 1.0, "speed_kmh": 60.0, "soc": 0.9}
    try:
        assert bridge.connected.wait(10)
        time.sleep(0.3)
        pub.publish("team7/telemetry", rec)
        pub.publish("team7/telemetry", [{**rec, "time": "2025-08-23T23:00:01Z"}, {**rec, "soc": "0.9"},
                                        {**rec, "time": "2025-08-23T23:00:02Z"}])
        pub.publish("solar/telemetry", rec)  # another prefix: not ours
        assert _wait(lambda: len(sink.records) >= 3 and tally.counts["undecodable"] >= 1)
        time.sleep(0.3)
    finally:
        pub.close()
        bridge.stop()
        delivery.close(drain=False)
    assert [r.time.second for r in sink.records] == [0, 1, 2]
    assert tally.counts["undecodable"] == 1  # "0.9" is no number, as the service says


def test_refused_login_is_exit_2(tmp_path):
    need_mosquitto()
    passwords = tmp_path / "passwd"
    subprocess.run(["mosquitto_passwd", "-b", "-c", str(passwords), "crew", "s3cret"], check=True)
    broker = Broker(tmp_path / "broker", extra=f"password_file {passwords}\n", anonymous=False)
    try:
        base = [sys.executable, "-m", "strategist.cli", "ingest", "mqtt", "--broker", broker.address,
                "--username", "crew", "--out", "-"]
        bad = subprocess.run(base + ["--password", "wrong"], capture_output=True, text=True, timeout=60)
        assert bad.returncode == 2, bad.stderr
        assert "refused the login" in bad.stderr and "Traceback" not in bad.stderr
        log = tmp_path / "good.log"
        good = subprocess.Popen(base + ["--password", "s3cret"], stderr=open(log, "w"))
        try:
            assert _wait(lambda: "subscribed to" in log.read_text(), timeout_s=60), log.read_text()
            assert good.poll() is None  # logged in and running
        finally:
            good.terminate()
            good.wait(30)
        assert good.returncode == 0 and '"connections": 1' in log.read_text()
    finally:
        broker.stop()


def test_tls(tmp_path):
    """A TLS listener (a CA and a server certificate made by openssl): the bridge connects
    with --cafile's CA, and not with the system's CAs (the broker's is not among them)."""
    need_mosquitto()
    openssl = shutil.which("openssl")
    if openssl is None:
        pytest.skip("openssl is not installed (to make the test's certificates)")

    def run(*args):
        subprocess.run([openssl, *args], check=True, capture_output=True, cwd=tmp_path)

    run("req", "-x509", "-newkey", "rsa:2048", "-nodes", "-keyout", "ca.key", "-out", "ca.crt", "-days", "1",
        "-subj", "/CN=test CA")
    run("req", "-newkey", "rsa:2048", "-nodes", "-keyout", "server.key", "-out", "server.csr", "-subj", "/CN=broker")
    (tmp_path / "san.ext").write_text("subjectAltName=IP:127.0.0.1\n")
    run("x509", "-req", "-in", "server.csr", "-CA", "ca.crt", "-CAkey", "ca.key", "-CAcreateserial", "-out",
        "server.crt", "-days", "1", "-extfile", "san.ext")
    broker = Broker(tmp_path / "broker", extra=f"cafile {tmp_path}/ca.crt\ncertfile {tmp_path}/server.crt\n"
                                              f"keyfile {tmp_path}/server.key\n")
    bridges = []
    try:
        for name, kwargs in (("trusted", {"cafile": tmp_path / "ca.crt"}), ("untrusted", {"tls": True})):
            tally = Tally()
            bridge = MqttBridge(BrokerOptions.parse(broker.address, **kwargs), Delivery(ListSink(), tally), tally,
                                client_id=f"tls-{name}")
            bridge.start()
            bridges.append(bridge)
        assert bridges[0].connected.wait(15)
        assert not bridges[1].connected.wait(2)  # its certificate check fails: no connection
    finally:
        for b in bridges:
            b.stop()
        broker.stop()
