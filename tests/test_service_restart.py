"""Restarts against real uvicorn servers: after kill -9 the service serves the plan it was
serving (not a re-plan it refused), and finishes the torn flight log so every MCAP
reader opens it with every complete message."""

from __future__ import annotations

import datetime as dt
import json

import pytest
from mcap.reader import NonSeekingReader, make_reader

from service_helpers import READ, START_UTC, Server, drive, replan_and_wait
from strategist.model.route import load_route
from telemetry import read_log
from telemetry.recovery import finalise_torn_logs, is_finished

FAST = {"step_km": 20.0, "solve_time_limit_s": 60}


@pytest.fixture(scope="module")
def route():
    return load_route()


def _messages(path) -> tuple[list, list]:
    """(topic, log_time, data) of a file by the seeking reader and by the non-seeking
    reader in log-time order (the two defaults most tools use)."""
    with open(path, "rb") as fh:
        seeking = [(c.topic, m.log_time, m.data) for _, c, m in make_reader(fh).iter_messages(log_time_order=True)]
    with open(path, "rb") as fh:
        streamed = [(c.topic, m.log_time, m.data) for _, c, m in NonSeekingReader(fh).iter_messages()]
    return seeking, streamed


def test_restart_after_a_refused_replan_serves_the_served_plan(tmp_path, route):
    logs = tmp_path / "logs"
    srv = Server(tmp_path, logs, FAST)
    try:
        good = srv.wait_plan()
        assert good["status"] == "optimal" and good["served"] is True and not good["stale"]
        with srv.client() as c:
            # A bad measurement: the pack reads 2 % (below the 15 % floor) 50 km in.
            bad = drive(route, 50e3, 5, t0=START_UTC + dt.timedelta(hours=1), soc0=0.02)
            assert c.post("/v1/telemetry", json=bad).status_code == 200
            refused = replan_and_wait(c)
            # One low reading is no reason to leave a good plan: the recovery it sets off is refused.
            assert refused["status"] == "recovery" and refused["accepted"] is False
            assert refused["current_plan_id"] == good["plan_id"]
        with srv.client(READ) as c:
            plan, advice = c.get("/v1/plan").json(), c.get("/v1/advice").json()
        # The good plan is still served, and both answers say the newest re-plan was refused.
        assert plan["plan_id"] == good["plan_id"] and plan["status"] == "optimal" and plan["stale"] is True
        assert plan["last_replan"] == {**plan["last_replan"], "plan_id": refused["plan_id"], "status": "recovery",
                                       "served": False}
        assert any("was not served" in w and "recovery" in w for w in plan["warnings"])
        assert advice["plan_id"] == good["plan_id"] and advice["status"] == "optimal" and advice["stale"] is True
        assert advice["warnings"] == plan["warnings"]
        srv.kill9()
    finally:
        srv.stop()
    recorded = [m.message for m in read_log(logs, topics=["/plan"])]
    served = [p.served for p in recorded]  # the log says which plan was served (the SoC deviation
    assert served[0] is True and served[1:] and not any(served[1:])  # may have re-planned too)
    srv2 = Server(tmp_path, logs, FAST)
    try:
        with srv2.client(READ) as c:
            plan = c.get("/v1/plan").json()
            health = c.get("/healthz").json()
        assert plan["plan_id"] == good["plan_id"] and plan["stale"] is True
        assert plan["last_replan"]["plan_id"] == refused["plan_id"]
        assert health["last_failure"].startswith("recovery")
    finally:
        srv2.stop()


def test_kill_9_leaves_a_log_every_reader_opens_after_restart(tmp_path, route):
    logs = tmp_path / "logs"
    srv = Server(tmp_path, logs, {**FAST, "replan_on_start": False})
    acked = []
    try:
        with srv.client() as c:
            records = drive(route, 100e3, 600, t0=START_UTC + dt.timedelta(hours=2), every_s=2)
            for i in range(0, len(records), 20):
                assert c.post("/v1/telemetry", json=records[i:i + 20]).status_code == 200
                acked.extend(records[i:i + 20])
        srv.kill9()  # the MCAP file is never finished
    finally:
        srv.stop()
    (torn,) = sorted(logs.glob("strategist-*.mcap"))
    assert not is_finished(torn)
    with pytest.raises(Exception):
        with open(torn, "rb") as fh:
            list(make_reader(fh).iter_messages())
    before = [m for m in read_log(torn)]  # the recorder's own torn-tolerant reader
    raw = torn.read_bytes()
    srv2 = Server(tmp_path, logs, {**FAST, "replan_on_start": False})
    try:
        with srv2.client(READ) as c:
            assert c.get("/v1/state").json()["telemetry_count"] == len(acked)
    finally:
        srv2.stop()
    assert is_finished(torn) and "was not finished" in srv2.log_text()
    seeking, streamed = _messages(torn)
    assert seeking == streamed and len(seeking) == len(before)
    times = {dt.datetime.fromisoformat(json.loads(d)["time"]) for t, _, d in seeking if t == "/telemetry"}
    assert times == {dt.datetime.fromisoformat(r["time"]) for r in acked}  # every acknowledged record kept
    assert raw[:8] == torn.read_bytes()[:8]  # the same file (magic), now with its summary


def test_recovery_keeps_every_complete_message_of_a_file_cut_mid_record(tmp_path, route):
    """A real flight log cut at every kind of place: inside a record's opcode/length, inside
    its payload, right after a record. Recovery keeps exactly the complete messages."""
    from telemetry import FlightRecorder, TelemetryRecord

    src = tmp_path / "src"
    rec = FlightRecorder(src)
    t = START_UTC
    for k, r in enumerate(drive(route, 0.0, 200, every_s=2)):
        rec.append("/telemetry", TelemetryRecord.model_validate(r), t + dt.timedelta(seconds=k))
    path = rec.path
    rec._fh.flush()
    whole = path.read_bytes()
    rec.close()
    n_all = len(list(read_log(path)))
    for cut in (len(whole) - 3, len(whole) - 40, len(whole) - 200, len(whole) // 2):
        case = tmp_path / f"cut-{cut}"
        case.mkdir()
        torn = case / path.name
        torn.write_bytes(whole[:cut])
        expected = [m.message for m in read_log(torn)]  # what the torn-tolerant reader sees
        assert 0 < len(expected) < n_all + 1
        (result,) = finalise_torn_logs(case)
        assert result.messages == len(expected) and result.dropped_bytes > 0
        seeking, streamed = _messages(torn)
        assert len(seeking) == len(streamed) == len(expected)
        assert [json.loads(d) for _, _, d in seeking] == [m.model_dump(mode="json") for m in expected]
        assert list(case.iterdir()) == [torn]  # no temporary file left
        assert finalise_torn_logs(case) == []  # a finished file is left alone
