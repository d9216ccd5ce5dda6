"""Issue 12's bad inputs against a real uvicorn server: each one a clear 4xx naming what
is wrong (never a 5xx or a reset connection), auth before the body, the OpenAPI
document complete, and the embedded default route saying it is approximate."""

from __future__ import annotations

import datetime as dt
import json
import time

import httpx
import jsonschema_rs
import pytest

from service_helpers import READ, START_UTC, WRITE, Server, drive, open_meteo_forecast, replan_and_wait
from strategist.model.route import load_route

JSON = {"content-type": "application/json"}
FAST = {"step_km": 20.0, "solve_time_limit_s": 60, "max_body_bytes": 200000}  # small NLP: re-plans take seconds


@pytest.fixture(scope="module")
def route():
    return load_route()


@pytest.fixture(scope="module")
def server(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("hardening")
    srv = Server(tmp, tmp / "logs", FAST)
    try:
        srv.wait_plan()
        yield srv
    finally:  # also when no plan came: never leave the server running
        srv.stop()


def good_record(route, **change):
    return {**drive(route, 0.0, 5)[0], **change}


def _year_one(site: dict) -> dict:
    hourly = site["hourly"]
    return {**site, "hourly": {**hourly, "time": ["0001-01-01T00:00"] * len(hourly["time"])}}


# The bad inputs of issue 12 (and their neighbours): (name, how to send, status, text in the answer).
def _bad_requests(route):
    rec = good_record(route)
    far_forecast = open_meteo_forecast(route, at=[(-33.87, 151.21), (-34.0, 151.0)])  # Sydney
    return [
        ("year 1 with an offset", dict(json={**rec, "time": "0001-01-01T00:00:00+05:00"}), 422, "time"),
        ("year 9999 with an offset", dict(json={**rec, "time": "9999-12-31T23:59:59-05:00"}), 422, "time"),
        ("before 1970", dict(json={**rec, "time": "1969-12-31T23:00:00Z"}), 422, "time"),
        ("a time as a number", dict(json={**rec, "time": 1756000000}), 422, "time"),
        ("a number as a string", dict(json={**rec, "soc": "0.5"}), 422, "soc"),
        ("no position", dict(json={k: v for k, v in rec.items() if k not in ("lat", "lon")}), 422, "position"),
        ("invalid UTF-8", dict(content=b'{"time": "\xff\xfe"}', headers=JSON), 422, "UTF-8"),
        ("invalid JSON", dict(content=b'{"time": ', headers=JSON), 422, "invalid JSON"),
        ("an empty body", dict(content=b"", headers=JSON), 422, "body"),
        ("a lone surrogate in telemetry", dict(content=b'{"\\ud800": 1}', headers=JSON), 422, "surrogate"),
        ("an integer of 5000 digits", dict(content=b'{"soc": ' + b"9" * 5000 + b"}", headers=JSON), 422, "digits"),
        ("nested past the parser", dict(content=b"[" * 5000 + b"]" * 5000, headers=JSON), 422, "nested"),
    ], [
        ("a forecast in year 1", dict(json=_year_one(open_meteo_forecast(route, kms=(0,))[0])), 422, "hourly.time"),
        # A valid forecast with a key nested deeper than the flight log can serialise.
        ("a deeply nested forecast", dict(json=[{**open_meteo_forecast(route, kms=(0,))[0],
                                                 "extra": json.loads("[" * 300 + "]" * 300)}]), 422, "nested deeper"),
        ("a lone-surrogate forecast key", dict(content=b'{"hourly": {"\\udc00x": [1]}}', headers=JSON), 422,
         "surrogate"),
        ("a lone-surrogate forecast value", dict(content=b'[{"hourly": {}, "timezone": "\\ud83d"}]', headers=JSON),
         422, "surrogate"),
        ("a forecast that is a string (a file name)", dict(json="/etc/passwd"), 422, "JSON object"),
        ("an empty forecast", dict(json={}), 422, "body"),
        ("a forecast for Sydney", dict(json=far_forecast), 422, "latitude"),
    ]


def test_bad_inputs_are_4xx_naming_the_field_never_5xx(server, route):
    tele, fc = _bad_requests(route)
    statuses = {}
    with server.client() as c:
        before = c.get("/v1/state").json()["telemetry_count"]
        for path, cases in (("/v1/telemetry", tele), ("/v1/forecast", fc)):
            for name, kw, status, text in cases:
                r = c.post(path, **kw)  # a reset connection would raise here
                statuses[name] = r.status_code
                assert r.status_code == status, (name, r.text)
                assert text in json.dumps(r.json()["detail"], ensure_ascii=False), (name, r.text)
        assert c.get("/v1/state").json()["telemetry_count"] == before  # nothing of them was kept
        # ... and the recorder still takes good records (a bad one never half-wrote the log).
        r = c.post("/v1/telemetry", json=good_record(route, time=START_UTC.isoformat()))
        assert r.status_code == 200 and r.json()["accepted"] + r.json()["duplicates"] == 1
    assert all(s < 500 for s in statuses.values()), statuses
    assert "Traceback" not in server.log_text()


def test_a_far_forecast_keeps_the_one_in_use(server, route):
    with server.client() as c:
        good = c.post("/v1/forecast", json=open_meteo_forecast(route, sun=0.9))
        assert good.status_code == 200, good.text
        far = c.post("/v1/forecast", json=open_meteo_forecast(route, at=[(-33.87, 151.21)]))
        assert far.status_code == 422 and "none of the forecast's 1 site(s)" in far.text
        done = replan_and_wait(c)
        assert done["accepted"] and c.get("/v1/plan").json()["forecast_id"] == good.json()["forecast_id"]


def test_chunked_body_over_the_limit_is_413(server):
    def chunks():  # no Content-Length: the limit can only be found by counting
        for _ in range(30):
            yield b" " * 10_000

    with server.client() as c:
        r = c.post("/v1/telemetry", content=chunks(), headers=JSON)
        assert r.status_code == 413 and "larger than 200000 bytes" in r.json()["detail"]
        small = c.post("/v1/telemetry", content=iter([b"[", b"]"]), headers=JSON)  # chunked, under the limit
        assert small.status_code == 200 and small.json()["accepted"] == 0


def test_auth_comes_before_the_body(server):
    with server.client(None) as c:
        assert c.post("/v1/telemetry", content=b"{not json", headers=JSON).status_code == 401
        assert c.post("/v1/forecast", content=b"\xff", headers=JSON).status_code == 401
    with server.client("wrong") as c:
        assert c.post("/v1/telemetry", content=b"{not json", headers=JSON).status_code == 403
    # Two Authorization headers: refused, whichever comes first.
    for first, second in ((WRITE, "wrong"), ("wrong", WRITE), (WRITE, WRITE)):
        r = httpx.get(server.url + "/v1/state",
                      headers=[("Authorization", f"Bearer {first}"), ("Authorization", f"Bearer {second}")])
        assert r.status_code == 401 and "more than one Authorization header" in r.text


def test_tokens_in_a_query_string_are_not_logged(server):
    with server.client() as c:
        assert c.get("/v1/state", params={"token": WRITE, "access_token": READ, "page": "1"}).status_code == 200
        assert c.get(f"/v1/state?{READ}").status_code == 200
    time.sleep(0.5)  # the access line is written after the answer
    log = server.log_text()
    assert "/v1/state?token=[redacted]&access_token=[redacted]&page=1" in log
    assert WRITE not in log and READ not in log


def test_healthz_shows_details_only_with_a_token(server):
    anon = httpx.get(server.url + "/healthz").json()
    assert anon["status"] == "ok" and "last_failure" not in anon and "plan" not in anon
    with server.client(READ) as c:
        full = c.get("/healthz").json()
    assert full["plan"] is True
    # The embedded route says it is approximate, and how to give a surveyed one.
    for body in (anon, full):
        assert body["route"]["approximate"] is True and "STRATEGIST_ROUTE" in body["route"]["note"]


def test_default_route_places_a_near_fix_and_refuses_a_far_one(server, route):
    # Changed by issue 26 (was: 422 for a fix ~9 km off): the embedded route is only known to
    # some km, so a fix within its accuracy (15 km) is placed on it and flagged; farther
    # is refused, per record, saying the route is approximate.
    lat, lon = route.position_at(400e3)
    t = START_UTC + dt.timedelta(hours=6)
    with server.client() as c:
        near = good_record(route, lat=lat + 0.08, lon=lon + 0.02, time=t.isoformat())  # ~9 km off
        far = good_record(route, lat=lat + 0.25, lon=lon + 0.05, time=(t + dt.timedelta(seconds=5)).isoformat())
        r = c.post("/v1/telemetry", json=[near, far])
    assert r.status_code == 200, r.text
    placed, refused = r.json()["results"]
    assert placed["status"] == "accepted" and "placed on the route" in placed["note"], placed
    assert refused["status"] == "refused" and refused["field"] == "lat"
    assert "from the route" in refused["reason"] and "embedded default route" in refused["reason"]
    assert "STRATEGIST_ROUTE" in refused["reason"]
    assert "embedded default route" in server.log_text()  # said at start-up too


def test_openapi_documents_what_the_service_answers(server):
    spec = httpx.get(server.url + "/openapi.json").json()

    def refs(node):
        if isinstance(node, dict):
            if "$ref" in node:
                yield node["$ref"]
            for v in node.values():
                yield from refs(v)
        elif isinstance(node, list):
            for v in node:
                yield from refs(v)

    components = spec["components"]["schemas"]
    for ref in refs(spec):  # every reference resolves (the telemetry body's used to dangle)
        assert ref.startswith("#/components/schemas/") and ref.rsplit("/", 1)[1] in components, ref
    paths = spec["paths"]
    for path, ops in paths.items():
        for method, op in ops.items():
            if op.get("security"):
                assert {"401", "403"} <= set(op["responses"]), (method, path)
    for path in ("/v1/telemetry", "/v1/forecast"):
        op = paths[path]["post"]
        assert {"200", "413", "422"} <= set(op["responses"]), path
        assert op["requestBody"]["content"]["application/json"]["schema"] != {}, path
    # Changed by issue 26: wait=true answers 202 (and where to look) past its bound, not 504.
    assert {"200", "202", "503"} <= set(paths["/v1/replan"]["post"]["responses"])
    assert list(paths["/metrics"]["get"]["responses"]["200"]["content"]) == ["text/plain"]
    with server.client(READ) as c:
        assert c.get("/metrics").headers["content-type"].startswith("text/plain")
    # The record schema says what the service refuses: no position is invalid by the schema too.
    record = {**components["TelemetryRecord"], "components": {"schemas": components}}
    validator = jsonschema_rs.validator_for(record)
    base = {"time": "2025-08-24T00:00:00Z", "speed_kmh": 50.0, "soc": 0.8}
    assert validator.is_valid({**base, "distance_km": 10.0})
    assert validator.is_valid({**base, "lat": -12.5, "lon": 130.9})
    assert not validator.is_valid(base)
    assert not validator.is_valid({**base, "lat": -12.5})


# Moved from test_service.py (its accepted records broke the scripted morning's counts there).
# Changed by issue 26 (was: 422, the batch refused whole): what the schema allows and the
# server still cannot take is refused per record, and costs the good records nothing.
@pytest.mark.parametrize("record, field", [
    ({"lat": 30.5}, "lat"),  # far off the route
    ({"time": "2099-01-01T00:00:00Z"}, "time"),  # in the future by the server's clock
    ({"distance_km": 3500.0, "lat": None, "lon": None}, "distance_km"),  # past the route's end
])
def test_a_bad_record_is_refused_alone_naming_the_field(server, route, record, field):
    records = drive(route, 10e3, 20, t0=START_UTC + dt.timedelta(hours=1, minutes=len(field)))
    with server.client() as c:
        before = c.get("/v1/state").json()["telemetry_count"]
        r = c.post("/v1/telemetry", json=[records[0], {**records[1], **record}, records[2]])
        assert r.status_code == 200, r.text
        out = r.json()
        assert (out["accepted"], out["refused"]) == (2, 1)
        assert [x["status"] for x in out["results"]] == ["accepted", "refused", "accepted"]
        assert out["results"][1]["field"] == field and out["results"][1]["reason"]
        state = c.get("/v1/state").json()
        assert state["telemetry_count"] == before + 2 and state["refused_count"] >= 1
        assert field in state["last_refusal"]
