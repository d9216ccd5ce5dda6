"""Issue 26 against a real uvicorn server: the requests the fuzzer failed at (the corpus),
hostile inputs answered 4xx naming the field, auth before any body byte, tokens out of the
access log wherever they are in the URL, wait=true bounded, offline docs with a CSP, a
real road's GPS on the approximate route, and the solver in a worker process that SIGTERM
ends. The request deadline's middleware is checked on its own (a handler that overruns)."""

from __future__ import annotations

import asyncio
import datetime as dt
import json
import os
import re
import socket
import time
from pathlib import Path

import httpx
import numpy as np
import pytest

from service_helpers import READ, START_UTC, WRITE, Server, open_meteo_forecast
from strategist.model.route import load_route

CORPUS = Path(__file__).with_name("fuzz_corpus")
SURVEY = Path(__file__).resolve().parents[2] / "shared" / "data" / "bwsc-route-2017.csv"
CONFIG = {"step_km": 20.0, "solve_time_limit_s": 5, "risk_confidence": 0.0, "max_body_bytes": 300000}


@pytest.fixture(scope="module")
def route():
    return load_route()


@pytest.fixture(scope="module")
def server(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("contract")
    srv = Server(tmp, tmp / "logs", CONFIG)
    try:
        srv.wait_plan(timeout=180)
        yield srv
    finally:  # also when no plan came: never leave the server running
        srv.stop()


def test_the_corpus_of_fuzzer_failures_is_answered_as_the_contract_says(server):
    with server.client() as c:
        for case in json.loads((CORPUS / "requests.json").read_text()):
            r = c.request(case["method"], case["path"], json=case["json"])
            assert r.status_code == case["status"], (case["why"], r.text)
            assert case["text"] in r.text, (case["why"], r.text)


def _solcast(lat, lon, period_end="2025-08-24T00:30:00.0000000Z"):
    return {"latitude": lat, "longitude": lon,
            "forecasts": [{"period_end": period_end, "period": "PT30M", "ghi": 400, "dni": 700, "dhi": 100}]}


def test_hostile_forecasts_are_422_naming_the_field_and_bounded(server, route):
    lat, lon = (float(x) for x in route.position_at(100e3))
    six_weeks = open_meteo_forecast(route, kms=(0,))[0]
    hours = [f"2025-{m:02d}-{d:02d}T{h:02d}:00" for m in (7, 8, 9) for d in range(1, 29) for h in range(24)]
    six_weeks["hourly"] = {"time": hours, "shortwave_radiation": [0.0] * len(hours),
                           "direct_normal_irradiance": [0.0] * len(hours)}
    cases = [
        ("latitude as text", {"sites": [{**_solcast(lat, lon), "latitude": "abc"}]}, "latitude"),
        ("period_end in year 1", {"sites": [_solcast(lat, lon, "0001-01-01T00:30:00Z")]}, "period_end"),
        ("every site far away", {"sites": [_solcast(51.5, -0.1), _solcast(35.7, 139.7)]}, "latitude"),
        ("more steps than a forecast may hold", six_weeks, "hourly.time"),
    ]
    with server.client() as c:
        for name, body, field in cases:
            t0 = time.perf_counter()
            r = c.post("/v1/forecast", json=body)
            assert r.status_code == 422, (name, r.text)
            assert field in json.dumps(r.json()["detail"]), (name, r.text)
            assert time.perf_counter() - t0 < 5, name
        ok = c.post("/v1/forecast", json={"sites": [_solcast(lat, lon)]})
        assert ok.status_code == 200, ok.text
    assert "Traceback" not in server.log_text()


def test_auth_comes_before_any_body_byte(server):
    host, port = server.url.removeprefix("http://").split(":")
    with socket.create_connection((host, int(port)), timeout=10) as s:
        s.sendall(b"POST /v1/telemetry HTTP/1.1\r\nHost: x\r\nContent-Type: application/json\r\n"
                  b"Transfer-Encoding: chunked\r\n\r\n")
        head = s.recv(4096)  # before a byte of the body
        assert head.startswith(b"HTTP/1.1 401"), head
        sent = 0
        try:  # the 9 MiB that follow are not read: the server closes the connection
            chunk = b"%x\r\n%s\r\n" % (1 << 20, b" " * (1 << 20))
            for _ in range(9):
                s.sendall(chunk)
                sent += 1
        except OSError:
            pass
    assert httpx.get(server.url + "/healthz").status_code == 200


def test_a_token_anywhere_in_the_url_is_redacted(server):
    with server.client() as c:
        c.get(f"/v1/plan/{WRITE}")
        c.get(f"/v1/{READ}/state")
        c.get("/v1/state", params={"x": READ})
    time.sleep(0.5)
    log = server.log_text()
    assert "/v1/plan/[redacted]" in log and "/v1/[redacted]/state" in log
    assert WRITE not in log and READ not in log


def test_replan_wait_is_bounded_then_202_with_where_to_look(server, route):
    with server.client() as c:
        assert c.post("/v1/forecast", json=open_meteo_forecast(route, sun=0.7)).status_code == 200
        t0 = time.perf_counter()
        r = c.post("/v1/replan", params={"wait": "true"})  # a new forecast: tables and a cold solve
        took = time.perf_counter() - t0
        assert took < CONFIG["solve_time_limit_s"] + 2 + 2, took
        assert r.status_code in (200, 202), r.text
        rid = r.json()["request_id"]
        if r.status_code == 202:
            assert r.headers["location"] == r.json()["poll"] == f"/v1/replans/{rid}"
        deadline = time.time() + 180
        while (st := c.get(f"/v1/replans/{rid}").json())["status"] != "done" and time.time() < deadline:
            time.sleep(0.5)
        assert st["status"] == "done" and st["plan_id"] and st["plan_status"], st
        if st["accepted"]:  # the outcome says whether it is served, as /v1/plan does
            assert c.get("/v1/plan").json()["plan_id"] == st["plan_id"]
        assert c.get("/v1/replans/nosuchrequest").status_code == 404


def test_docs_are_served_offline_with_a_csp(server):
    for page in ("/docs", "/redoc"):
        r = httpx.get(server.url + page)
        assert r.status_code == 200 and "script-src 'self'" in r.headers["content-security-policy"]
        srcs = re.findall(r'(?:src|href)="([^"]+)"', r.text)
        assert srcs and all(s.startswith("/docs/assets/") for s in srcs), srcs
        for s in srcs:
            assert httpx.get(server.url + s).status_code == 200, s


@pytest.mark.skipif(not SURVEY.is_file(), reason="the 2017 survey (../shared/data) is not here")
def test_a_real_roads_gps_on_the_approximate_route_is_placed_not_refused(server, route):
    """Fixes on the real road (the 2017 survey) against the embedded route: those within its
    accuracy (15 km) are placed on it and flagged, the rest refused, each on its own."""
    from strategist.model.matching import route_index

    real = load_route(SURVEY)
    s = np.arange(50e3, 650e3, 5e3)
    lat, lon = real.position_at(s)
    index = route_index(route)
    off = np.array([index.nearest(a, b).offset_m for a, b in zip(lat, lon)])
    t0 = START_UTC + dt.timedelta(days=1, hours=1)
    batch = [{"time": (t0 + dt.timedelta(seconds=200 * k)).isoformat(), "lat": float(a), "lon": float(b),
              "speed_kmh": 90.0, "soc": 0.8} for k, (a, b) in enumerate(zip(lat, lon))]
    with server.client() as c:
        r = c.post("/v1/telemetry", json=batch)
    assert r.status_code == 200, r.text
    results = r.json()["results"]
    for res, o in zip(results, off):
        assert res["status"] == ("accepted" if o <= 15e3 else "refused"), (res, o)
    flagged = [res for res in results if res.get("note")]
    assert flagged and all(res["status"] == "accepted" and "placed on the route" in res["note"] for res in flagged)
    # Both kinds occur on the real road: the embedded route (great circles between towns)
    # cuts corners by up to 42 km between Katherine and Daly Waters (km 350-550), where
    # a real fix is refused as off the route (docs/LIMITATIONS.md); elsewhere it is placed.
    assert 0.3 < (off <= 15e3).mean() < 1.0


def _children(pid: int) -> list[int]:
    out = []
    for d in Path("/proc").iterdir():
        if d.name.isdigit():
            try:
                if int((d / "stat").read_text().rsplit(")", 1)[1].split()[1]) == pid:
                    out.append(int(d.name))
            except (OSError, ValueError, IndexError):
                pass
    return out


@pytest.mark.skipif(not Path("/proc/self/stat").exists(), reason="needs /proc")
def test_the_solver_runs_in_a_worker_process_that_sigterm_ends(server):
    children = _children(server.proc.pid)
    assert len(children) >= 2, children  # the solver and the forecast reader
    took = server.stop()
    assert took < 10, took
    time.sleep(0.5)
    assert not any(os.path.exists(f"/proc/{c}") and "Z" not in Path(f"/proc/{c}/stat").read_text().split()[2]
                   for c in children)


def test_the_request_deadline_answers_503_in_time():
    from service.limits import RequestDeadline

    async def app(scope, receive, send):
        if scope["path"] == "/slow":
            await asyncio.sleep(5)
        await send({"type": "http.response.start", "status": 200, "headers": []})
        if scope["path"] == "/stream":
            await asyncio.sleep(1.0)  # begun before the deadline: left to its own bound
        await send({"type": "http.response.body", "body": b"ok"})

    async def run():
        transport = httpx.ASGITransport(app=RequestDeadline(app, deadline_s=0.5))
        async with httpx.AsyncClient(transport=transport, base_url="http://t") as c:
            t0 = time.perf_counter()
            slow = await c.get("/slow")
            took = time.perf_counter() - t0
            return slow, took, await c.get("/fast"), await c.get("/stream")

    slow, took, fast, stream = asyncio.run(run())
    assert slow.status_code == 503 and slow.headers["retry-after"] and took < 1.5
    assert "request deadline" in slow.json()["detail"]
    assert fast.status_code == 200 and stream.status_code == 200 and stream.text == "ok"
