"""Schemathesis against the real service (uvicorn in a subprocess), every check on: the
OpenAPI document is the contract, and no input makes a 5xx, an undocumented status or
content type, or an answer that does not match its schema.

Bounded for a loaded 2-core machine: a time budget for the whole run (``FUZZ_TIME_S``,
fuzzing repeats until it is spent) and a fixed seed (``STRATEGIST_FUZZ_SEED`` to vary it).
One worker: the server is the bottleneck, and schemathesis' coverage phase hit a CPython
3.11 thread-safety error (``AST constructor recursion depth mismatch``) with two.
"""

from __future__ import annotations

import os
import re
import shutil
import subprocess
import sys
import time
from pathlib import Path

import pytest

from service_helpers import WRITE, Server

FUZZ_TIME_S = int(os.environ.get("STRATEGIST_FUZZ_TIME_S", 40))
SEED = os.environ.get("STRATEGIST_FUZZ_SEED", "12")
REQUEST_TIMEOUT_S = 90  # above the server's own wait=true budget (3 x 5 s + 60 s), so it answers 504 first

# One choice per line, with why:
CONFIG = """
[[operations]]
# Records and forecasts can be valid by the schema and still refused with a 422 for what
# no schema can say: a position off the route, a time in the future, a forecast's sites far
# from the route. Everything else that is not 2xx/401/403 is still a failure here.
include-path = ["/v1/telemetry", "/v1/forecast"]
checks.positive_data_acceptance.expected-statuses = ["2xx", "401", "403", "422"]

[[operations]]
# wait=true waits for a whole solve (up to 3 x solve_time_limit_s + 60 s, then 504): not
# the 10 s the response-time check assumes of an API call.
include-path = "/v1/replan"
checks.max_response_time = 90

[[operations]]
# A server-sent-event stream answers for a minute per request (tests/test_dashboard.py
# reads it); fuzzing it would spend the whole budget waiting.
include-path = "/v1/stream"
enabled = false
"""


def _schemathesis() -> list[str]:
    exe = shutil.which("schemathesis", path=str(Path(sys.executable).parent)) or shutil.which("schemathesis")
    if exe is None:
        pytest.skip("schemathesis is not installed (the 'test' extra has it)")
    return [exe]


def test_schemathesis_all_checks_no_failures(tmp_path):
    cmd = _schemathesis()
    # A small, nominal NLP with a short time limit: the fuzzer's POST /v1/replan?wait=true
    # waits for whole re-plans (its forecasts make them cold), and this tests the HTTP
    # contract, not the planner.
    srv = Server(tmp_path, tmp_path / "logs", {"step_km": 20.0, "solve_time_limit_s": 5, "risk_confidence": 0.0,
                                               "max_body_bytes": 100000})
    try:
        srv.wait_plan(timeout=120)  # fuzz the service as it races: with a plan to serve
        config = tmp_path / "schemathesis.toml"
        config.write_text(CONFIG)
        t0 = time.perf_counter()
        run = subprocess.run(
            [*cmd, "--no-color", "--config-file", str(config), "run", srv.url + "/openapi.json",
             "-H", f"Authorization: Bearer {WRITE}", "--checks", "all", "--max-time", str(FUZZ_TIME_S),
             "--seed", SEED, "--workers", "1", "--request-timeout", str(REQUEST_TIMEOUT_S), "--generation-database", "none",
             "--max-examples", "40"],
            cwd=tmp_path, capture_output=True, text=True, timeout=FUZZ_TIME_S + 2 * REQUEST_TIMEOUT_S)
        took = time.perf_counter() - t0
    finally:
        srv.stop()
    out = run.stdout + run.stderr
    report = out[-6000:]
    assert run.returncode == 0, report
    # It tested every route (not a run that skipped everything): the server's access log
    # has each, the main one also on its success path; and it found nothing.
    assert re.search(r"Tested:\s+10\b", out), report
    log = srv.log_text()
    for op in ("POST /v1/telemetry", "POST /v1/forecast", "POST /v1/replan", "GET /v1/plan", "GET /v1/advice",
               "GET /v1/state", "GET /metrics", "GET /healthz", "GET /v1/route", "GET /v1/trace"):
        assert f'"{op}' in log, op
    assert '"POST /v1/telemetry HTTP/1.1" 200' in log and '"POST /v1/telemetry HTTP/1.1" 422' in log
    assert not re.search(r'HTTP/1.1" 5\d\d', log) and "Traceback" not in log
    assert took < FUZZ_TIME_S + REQUEST_TIMEOUT_S, took
