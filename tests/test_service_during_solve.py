"""While a re-plan solves, against a real uvicorn server: a forecast is answered within a
second (and used by the next re-plan: nothing lost), and SIGTERM stops the service within
seconds, abandoning the solve, releasing a request waiting for it, finishing the log."""

from __future__ import annotations

import re
import threading
import time

import httpx

from service_helpers import READ, Server, open_meteo_forecast
from strategist.model.route import load_route
from telemetry import read_log
from telemetry.recovery import is_finished

SLOW = {"step_km": 6.0, "solve_time_limit_s": 120}  # a cold solve of many seconds: time to post during it
FORECAST_DEADLINE_S = 1.0
STOP_DEADLINE_S = 8.0  # "a few seconds" on a loaded 2-core machine; it was 40 s


def solving(client: httpx.Client) -> bool:
    m = re.search(r"^strategist_replan_running (\S+)$", client.get("/metrics").text, re.M)
    return m is not None and float(m.group(1)) == 1.0


def wait_until_solving(client: httpx.Client, timeout_s: float = 60) -> None:
    deadline = time.time() + timeout_s
    while not solving(client):
        assert time.time() < deadline, "no re-plan started"
        time.sleep(0.05)


def test_forecast_answered_during_a_solve_and_prompt_stop(tmp_path):
    route = load_route()
    logs = tmp_path / "logs"
    srv = Server(tmp_path, logs, SLOW)
    fids, latencies = [], []
    waiter: dict = {}
    try:
        with srv.client(READ) as reader, srv.client() as writer:
            wait_until_solving(reader)  # the start-up plan, cold
            for sun in (0.6, 0.7, 0.8):
                t0 = time.perf_counter()
                r = writer.post("/v1/forecast", json=open_meteo_forecast(route, sun=sun))
                latencies.append(time.perf_counter() - t0)
                assert r.status_code == 200, r.text
                assert r.json()["applies"] == "after the running re-plan"
                fids.append(r.json()["forecast_id"])
            assert solving(reader), "the solve ended before the posts: the test proved nothing"
            assert max(latencies) < FORECAST_DEADLINE_S, latencies

            # A client waiting for a re-plan must not hold the shutdown either.
            def wait_for_replan():
                try:
                    waiter["status"] = httpx.post(srv.url + "/v1/replan", params={"wait": "true"}, timeout=120,
                                                  headers={"Authorization": writer.headers["Authorization"]}).status_code
                except httpx.HTTPError as exc:
                    waiter["status"] = type(exc).__name__

            t = threading.Thread(target=wait_for_replan)
            t.start()
            time.sleep(0.5)
            wait_until_solving(reader, timeout_s=5)  # the start-up solve, or the forecast's after it
        took = srv.stop(timeout_s=60)  # SIGTERM mid-solve
        t.join(timeout=10)
    finally:
        srv.stop()
    print(f"forecast posts during the solve: {[round(x, 3) for x in latencies]} s; SIGTERM to exit: {took:.1f} s")
    assert srv.proc.returncode is not None and took < STOP_DEADLINE_S, f"stopped in {took:.1f} s"
    assert waiter.get("status") in (503, "RemoteProtocolError", "ReadError"), waiter
    (log_file,) = logs.glob("strategist-*.mcap")
    assert is_finished(log_file)  # closed cleanly, though the solve was abandoned
    assert [m.message.forecast_id for m in read_log(logs, topics=["/forecast"])] == fids  # nothing lost

    # After the restart the newest forecast is the one planned with.
    srv2 = Server(tmp_path, logs, SLOW)
    try:
        plan = srv2.wait_plan(timeout=400)
        assert plan["forecast_id"] == fids[-1]
    finally:
        srv2.stop()
