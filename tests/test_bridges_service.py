"""The bridges end to end with a real ``strategist serve`` (uvicorn) and a real Mosquitto:
the service's advice and plan on the broker, a recorded CAN log into the running service,
the MQTT bridge through a broker restart and its own kill -9 with nothing acknowledged
lost, and the metrics the Grafana dashboard reads."""

from __future__ import annotations

import datetime as dt
import json
import os
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import httpx
import pytest
from can_fixtures import CAN_MAP, DBC, Drive, drive_frames, write_log
from mqtt_helpers import Client
from service_helpers import DEFAULT_CONFIG, READ, START_UTC, WRITE, Server, drive

from strategist.model.route import load_route
from telemetry import read_log

ROOT = Path(__file__).resolve().parents[1]
DASHBOARD = ROOT / "configs" / "grafana" / "strategist.json"


@pytest.fixture(scope="module")
def route():
    return load_route()


@pytest.fixture(scope="module")
def server(tmp_path_factory, broker):
    tmp = tmp_path_factory.mktemp("svc")
    # The nominal plan, unchecked: these tests need a plan to publish, not its quality (a faster start).
    srv = Server(tmp, tmp / "logs", {**DEFAULT_CONFIG, "mqtt": broker.address, "mqtt_advice_period_s": 1.0,
                                     "risk_confidence": 0.0, "check_plans": False})
    yield srv
    srv.stop()


def _bridge(args: list[str], log: Path) -> subprocess.Popen:
    env = {**os.environ, "STRATEGIST_WRITE_TOKEN": WRITE, "PYTHONUNBUFFERED": "1"}
    return subprocess.Popen([sys.executable, "-m", "strategist.cli", "ingest", *args], env=env,
                            stderr=open(log, "w"), stdout=subprocess.DEVNULL)


def _wait_for(path: Path, text: str, proc: subprocess.Popen, times: int = 1, timeout_s: float = 60) -> None:
    """Until ``text`` is in the log ``path`` ``times`` times."""
    deadline = time.time() + timeout_s
    while time.time() < deadline and proc.poll() is None:
        if path.exists() and path.read_text().count(text) >= times:
            return
        time.sleep(0.1)
    raise AssertionError(f"{text!r} not {times}x in {path}: {path.read_text() if path.exists() else ''}")


def _plan(server: Server) -> dict:
    """The served plan; a poll that meets a keep-alive connection closing under load is retried."""
    for _ in range(3):
        try:
            return server.wait_plan()
        except httpx.TransportError:
            time.sleep(1)
    return server.wait_plan()


def _logged_times(server: Server) -> set[dt.datetime]:
    return {m.message.time for m in read_log(server.log_dir) if m.topic == "/telemetry"}


def test_advice_and_plan_published(server, broker):
    plan = _plan(server)
    sub = Client(broker, "display", subscribe=("solar/advice", "solar/plan", "solar/status"))
    try:
        # Retained: a display connecting now gets the current ones at once.
        advice = json.loads(sub.last("solar/advice", where=lambda p: json.loads(p)["plan_id"] == plan["plan_id"]))
        published = json.loads(sub.last("solar/plan"))
        assert sub.last("solar/status") == "online"
    finally:
        sub.close()
    with server.client(READ) as c:
        served = c.get("/v1/advice").json()
    assert advice["plan_id"] == served["plan_id"] and advice["status"] == plan["status"]
    assert advice["target_speed_kmh"] == pytest.approx(served["target_speed_kmh"])
    assert published["plan_id"] == plan["plan_id"]
    assert published["nodes"]["speed_kmh"] == plan["plan"]["nodes"]["speed_kmh"]
    assert len(published["nodes"]["distance_km"]) == len(plan["plan"]["nodes"]["distance_km"]) > 10


def test_can_log_into_running_service(server, route, tmp_path):
    """``strategist ingest can --log --url``: the records land in the service's flight log."""
    _plan(server)
    frames = drive_frames(Drive(route, START_UTC), 12)
    log = write_log(frames, tmp_path / "drive.log")
    before = _logged_times(server)
    out = subprocess.run([sys.executable, "-m", "strategist.cli", "ingest", "can", "--dbc", str(DBC), "--map",
                          str(CAN_MAP), "--log", str(log), "--url", server.url, "--token", WRITE],
                         capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    counts = json.loads(out.stderr.strip().splitlines()[-1])
    assert counts["records"] == counts["accepted"] >= 10 and counts.get("refused", 0) == 0
    new = _logged_times(server) - before
    assert len(new) == counts["accepted"]
    assert min(new) == START_UTC + dt.timedelta(seconds=1)
    with server.client(READ) as c:
        state = c.get("/v1/state").json()
    assert dt.datetime.fromisoformat(state["time"]) == max(new)
    # A wrong token: exit 2 naming it, nothing sent.
    bad = subprocess.run([sys.executable, "-m", "strategist.cli", "ingest", "can", "--dbc", str(DBC), "--map",
                          str(CAN_MAP), "--log", str(log), "--url", server.url, "--token", "nope"],
                         capture_output=True, text=True, timeout=120)
    assert bad.returncode == 2 and "write token" in bad.stderr and "Traceback" not in bad.stderr


def test_mqtt_bridge_through_broker_restart_and_its_own_kill(server, broker, route, tmp_path):
    """Records published QoS 1 on solar/telemetry while (1) the broker is stopped and
    restarted and (2) the bridge is killed -9 holding records it has not delivered: every
    record the broker acknowledged to the publisher reaches the service, and the bridge
    resumes each time."""
    _plan(server)
    records = drive(route, 1000.0, 90, t0=START_UTC + dt.timedelta(seconds=60), every_s=1)
    # A 2 s flush: the bridge holds records a while before it delivers them (and
    # acknowledges their messages), so the kill -9 below catches some in its hands.
    args = ["mqtt", "--broker", broker.address, "--url", server.url, "--flush-s", "2", "--client-id", "e2e"]
    bridge = _bridge(args, tmp_path / "bridge-1.log")
    pub = Client(broker, "car-gateway")
    mids: dict[int, list[str]] = {}
    try:
        # Once subscribed, the broker keeps the bridge's session (and queues for it) across restarts.
        _wait_for(tmp_path / "bridge-1.log", "subscribed to", bridge)

        def publish(chunk):
            mids[pub.publish("solar/telemetry", chunk if len(chunk) > 1 else chunk[0])] = [r["time"] for r in chunk]

        for i in range(0, 30, 3):  # lists of three
            publish(records[i:i + 3])
        broker.stop()  # mid-stream: the store is saved, the connections drop
        for i in range(30, 45):  # while it is down: the publisher queues them
            publish(records[i:i + 1])
        time.sleep(1)
        broker.start()
        _wait_for(tmp_path / "bridge-1.log", "subscribed to", bridge, times=2)  # it resumed
        for i in range(45, 60):
            publish(records[i:i + 1])
            time.sleep(0.05)
        time.sleep(0.5)
        bridge.send_signal(signal.SIGKILL)  # holding up to 2 s of records, unacknowledged
        bridge.wait(10)
        for i in range(60, 90):
            publish(records[i:i + 1])
        bridge = _bridge(args, tmp_path / "bridge-2.log")  # same client id: the broker's session resumes
        wanted = {dt.datetime.fromisoformat(r["time"]) for r in records}
        deadline = time.time() + 60
        while time.time() < deadline and not wanted <= _logged_times(server):
            time.sleep(0.5)
    finally:
        pub.close()
        bridge.send_signal(signal.SIGTERM)
        bridge.wait(30)
    acked = {dt.datetime.fromisoformat(t) for mid in pub.acked for t in mids.get(mid, [])}
    assert len(acked) == len(records)  # the publisher's paho resent what the broker had not acknowledged
    missing = acked - _logged_times(server)
    assert not missing, f"{len(missing)} acknowledged records lost: {sorted(missing)[:5]}"
    first = (tmp_path / "bridge-1.log").read_text()
    assert "lost the broker" in first and "(session resumed)" in first  # the broker's restart, and back
    assert "(session resumed)" in (tmp_path / "bridge-2.log").read_text()  # after the kill -9


def test_metrics_for_grafana(server, route):
    _plan(server)
    with server.client(WRITE) as c:  # the car somewhere after the records above
        assert c.post("/v1/telemetry", json=drive(route, 3500.0, 5, t0=START_UTC + dt.timedelta(seconds=200),
                                                  every_s=1)).status_code == 200
    with server.client(READ) as c:
        text = c.get("/metrics").text
        advice = c.get("/v1/advice").json()
        state = c.get("/v1/state").json()

    def value(name: str, labels: str = "") -> float:
        m = re.search(rf"^{name}{re.escape(labels)} (\S+)$", text, re.M)
        assert m, f"{name}{labels} not in /metrics"
        return float(m.group(1))

    assert value("strategist_target_speed_meters_per_second") * 3.6 == pytest.approx(advice["target_speed_kmh"])
    assert value("strategist_plan_soc_ratio") == pytest.approx(advice["planned_soc"], abs=1e-3)
    assert value("strategist_soc_ratio") == pytest.approx(state["soc"])
    assert value("strategist_plan_status", f'{{status="{advice["status"]}"}}') == 1.0
    assert 0 <= value("strategist_plan_age_seconds") < 600
    assert value("strategist_plan_driving_time_seconds") > 3600 * 20  # a race of some 40 h, in seconds
    assert value("strategist_telemetry_age_seconds") > 0
    # Every metric the dashboard queries is one the service exports.
    exported = set(re.findall(r"^(strategist_\w+?)(?:_bucket|_count|_sum)?[{ ]", text, re.M))
    exported |= set(re.findall(r"^# TYPE (strategist_\w+) ", text, re.M))  # a labelled counter before its first sample
    queries = [t["expr"] for p in json.loads(DASHBOARD.read_text())["panels"] for t in p.get("targets", [])]
    used = {n for q in queries for n in re.findall(r"strategist_\w+", q)}
    used = {re.sub(r"_(bucket|count|sum)$", "", n) for n in used}
    assert used and used <= exported | {n.removesuffix("_total") for n in exported}, used - exported
