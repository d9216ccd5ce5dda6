"""The strategist service against a real uvicorn server in a subprocess: a scripted race
morning, auth, bad input, and a kill -9 followed by a restart that loses nothing."""

from __future__ import annotations

import datetime as dt
import json
from pathlib import Path

import httpx
import pytest

from service_helpers import READ, START_UTC, WRITE, Server, _free_port, drive, open_meteo_forecast, replan_and_wait  # noqa: F401
from strategist.model.route import load_route
from telemetry import read_log
from telemetry.reader import LogReport


@pytest.fixture(scope="module")
def route():
    return load_route()


@pytest.fixture(scope="module")
def server(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("svc")
    srv = Server(tmp, tmp / "logs")
    yield srv
    srv.stop()


def test_auth(server):
    with server.client(None) as c:
        assert c.get("/v1/state").status_code == 401
        assert c.post("/v1/telemetry", json={}).status_code == 401
        assert c.get("/healthz").status_code == 200
    with server.client("wrong-token") as c:
        assert c.get("/v1/state").status_code == 403
        assert c.post("/v1/replan").status_code == 403
    with server.client(READ) as c:
        assert c.get("/v1/state").status_code == 200
        assert c.post("/v1/replan").status_code == 403  # the read token cannot write
    assert "Bearer" in httpx.get(server.url + "/v1/state").headers.get("www-authenticate", "")
    # No token ever reaches the log.
    assert WRITE not in Path(server.stderr.name).read_text() and READ not in Path(server.stderr.name).read_text()


@pytest.mark.parametrize("record, field", [
    ({"speed_kmh": float("nan")}, "speed_kmh"),
    ({"soc": 1.5}, "soc"),
    ({"soc": float("inf")}, "soc"),
    ({"time": "2025-08-24T09:30:00+23:59"}, "time"),  # an offset no zone has
    ({"colour": "red"}, "colour"),
    ({"lat": None, "lon": None}, "position"),
])
def test_a_request_outside_the_schema_is_422_naming_the_field(server, route, record, field):
    good = drive(route, 0.0, 5)[0]
    with server.client() as c:
        before = c.get("/v1/state").json()["telemetry_count"]
        body = json.dumps({**good, **record}, allow_nan=True)
        r = c.post("/v1/telemetry", content=body, headers={"content-type": "application/json"})
        assert r.status_code == 422, r.text
        assert field in json.dumps(r.json()["detail"])
        # A batch outside the schema is the sender's bug: refused whole, the bad record named.
        batch = json.dumps([good, {**good, **record}], allow_nan=True)
        r = c.post("/v1/telemetry", content=batch, headers={"content-type": "application/json"})
        assert r.status_code == 422 and r.json()["detail"][0]["loc"][:2] == ["body", 1]
        assert c.get("/v1/state").json()["telemetry_count"] == before


def test_body_size_limit(server):
    with server.client() as c:
        r = c.post("/v1/telemetry", content=b"[" + b" " * 300_000 + b"]", headers={"content-type": "application/json"})
        assert r.status_code == 413


def test_scripted_race_morning(server, route):
    first = server.wait_plan()  # the plan made at start-up, from the race start
    assert first["status"] == "optimal" and first["started_from"]["telemetry_count"] == 0
    records = drive(route, 0.0, 3600)  # the first hour of driving, a fix every 5 s
    with server.client() as c:
        # Bursts, a retried burst (duplicates) and one burst out of order.
        bursts = [records[i:i + 60] for i in range(0, len(records), 60)]
        bursts[3], bursts[4] = bursts[4], bursts[3]
        n_dup = 0
        for k, b in enumerate(bursts):
            r = c.post("/v1/telemetry", json=b)
            assert r.status_code == 200, r.text
            if k % 5 == 0:
                again = c.post("/v1/telemetry", json=b)
                assert again.status_code == 200 and again.json()["accepted"] == 0
                n_dup += len(b)
        state = c.get("/v1/state").json()
        assert state["telemetry_count"] == len(records)
        assert state["distance_km"] == pytest.approx(60.0, abs=1.0)  # an hour at 60 km/h
        assert state["soc"] == records[-1]["soc"] and not state["parked"]
        assert state["race_clock_h"] == pytest.approx(3595 / 3600, abs=1e-3)
        # A forecast with half the sun: accepted, recorded, and it triggers a re-plan.
        r = c.post("/v1/forecast", json=open_meteo_forecast(route))
        assert r.status_code == 200, r.text
        fid = r.json()["forecast_id"]
        assert c.post("/v1/forecast", json={"hello": "world"}).status_code == 422
        done = replan_and_wait(c)
        assert done["status"] == "optimal"
        plan = c.get("/v1/plan").json()
        assert plan["plan_id"] == done["plan_id"] and plan["forecast_id"] == fid
        assert plan["started_from"]["distance_km"] == pytest.approx(state["distance_km"], abs=0.01)
        assert plan["plan"]["nodes"]["distance_km"][0] == pytest.approx(state["distance_km"], abs=0.01)
        assert plan["plan"]["forward_check"]["passed"]
        # Half the sun makes the rest of the race slower than the clear-sky plan said.
        remaining_first = first["plan"]["totals"]["driving_time_h"] - 1.0
        assert plan["plan"]["totals"]["driving_time_h"] > remaining_first
        advice = c.get("/v1/advice").json()
        assert advice["plan_id"] == plan["plan_id"]
        assert 10.0 < advice["target_speed_kmh"] <= advice["speed_limit_kmh"] + 1e-6
        assert advice["next_stop"]["name"] == "Katherine" and advice["camp_today"] is not None
        # Every plan states its risk, and the advice carries it with the plan's status: the
        # service's plans hold the floor with its confidence (its setting's default).
        from service.settings import ServiceSettings

        risk = plan["plan"]["risk"]
        assert advice["status"] == "optimal" and advice["risk"] == risk
        default = ServiceSettings.model_fields["risk_confidence"].default
        assert 0.5 < default < 1.0
        # An hour of measured array power in: the back-off is the learned sun's error (issue 23).
        assert risk["confidence"] == pytest.approx(default) and risk["method"] == "learned"
        assert plan["plan"]["totals"]["min_soc"] >= plan["plan"]["totals"]["soc_min_bound"] - 1e-3
        assert 0.0 <= risk["probability_below_floor"] <= 1.0
        # A re-plan request answers at once (queued, or already running if the worker was idle).
        r = c.post("/v1/replan")
        assert r.status_code == 202 and r.json()["status"] in ("queued", "running")
        metrics = c.get("/metrics").text
        assert "strategist_telemetry_accepted_total" in metrics and "strategist_replans_total" in metrics
    assert n_dup > 0


def test_openapi_is_the_contract(server):
    spec = httpx.get(server.url + "/openapi.json").json()
    for path in ("/v1/telemetry", "/v1/forecast", "/v1/replan", "/v1/plan", "/v1/advice", "/v1/state", "/healthz"):
        assert path in spec["paths"]
    body = spec["paths"]["/v1/telemetry"]["post"]["requestBody"]["content"]["application/json"]["schema"]
    assert "TelemetryRecord" in json.dumps(body)


def test_kill_9_and_restart_lose_nothing(tmp_path, route):
    logs = tmp_path / "logs"
    srv = Server(tmp_path, logs)
    acked = []
    try:
        with srv.client() as c:
            records = drive(route, 100e3, 1800, t0=START_UTC + dt.timedelta(hours=2), every_s=2)
            for i in range(0, len(records), 25):
                r = c.post("/v1/telemetry", json=records[i:i + 25])
                assert r.status_code == 200
                acked.extend(records[i:i + 25])
            before = c.get("/v1/state").json()
        srv.kill9()  # no clean shutdown: the MCAP file is never finished
    finally:
        srv.stop()
    report = LogReport()
    logged = [m.message for m in read_log(logs, topics=["/telemetry"], report=report)]
    assert len(logged) == len(acked)
    assert {m.time.isoformat() for m in logged} == {dt.datetime.fromisoformat(r["time"]).isoformat() for r in acked}
    srv2 = Server(tmp_path, logs)
    try:
        with srv2.client(READ) as c:
            after = c.get("/v1/state").json()
        assert after == before
        with srv2.client() as c:  # and it takes more
            assert c.post("/v1/telemetry", json=drive(route, 140e3, 10, t0=START_UTC + dt.timedelta(hours=3))).status_code == 200
    finally:
        srv2.stop()
