"""Schemathesis against the real service (uvicorn in a subprocess), every check on and
every phase (examples, coverage, fuzzing, stateful: POST /v1/replan's links to GET
/v1/replans/{request_id}), at several seeds: the OpenAPI document is the contract, both
ways, and no input makes a 5xx, an undocumented status or content type, an answer that
does not match its schema (event-stream events included), a refusal of a request the
schema allows, or an acceptance of one it does not.

Bounded for a loaded 2-core machine: a time budget per seed (``FUZZ_TIME_S``; fuzzing
repeats until it is spent), the seeds in ``tests/fuzz_corpus/seeds.txt`` (the suite's own
and those a run outside it failed at; ``STRATEGIST_FUZZ_SEEDS`` to vary them). One
worker: the server is the bottleneck, and schemathesis' coverage phase hit a CPython
3.11 thread-safety error (``AST constructor recursion depth mismatch``) with two. The
requests those failures were made of are replayed in tests/test_service_contract.py.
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

CORPUS = Path(__file__).with_name("fuzz_corpus")
SEEDS = os.environ.get("STRATEGIST_FUZZ_SEEDS", " ".join(
    ln.split("#")[0].strip() for ln in (CORPUS / "seeds.txt").read_text().splitlines() if ln.split("#")[0].strip()
)).split()
FUZZ_TIME_S = int(os.environ.get("STRATEGIST_FUZZ_TIME_S", 30))  # the coverage phase alone took 15 s loaded
REQUEST_TIMEOUT_S = 10  # schemathesis' default: the service answers within it (wait=true: 5 s + 2 s)

# One choice per line, with why:
CONFIG = """
[[operations]]
# A forecast can be valid by the schema and still be refused with a 422 for what no schema
# can say: series of unequal lengths, unsorted times, no site near the route. Telemetry
# has no such exception: what its schema allows is answered 200, per record.
# And a body within the schema's item bounds can still pass max_body_bytes (413, documented
# on the route): a size in bytes is no JSON Schema bound.
include-path = "/v1/forecast"
checks.positive_data_acceptance.expected-statuses = ["2xx", "401", "403", "413", "422"]
# A schema-violating body beyond max_body_bytes is refused by its size (413) before its
# content is read: a rejection, which schemathesis's default list (no 413) calls acceptance.
checks.negative_data_rejection.expected-statuses = ["400", "401", "403", "404", "405", "406", "409", "413", "415",
                                                    "422", "428", "429", "5xx"]
"""
def _schemathesis() -> list[str]:
    exe = shutil.which("schemathesis", path=str(Path(sys.executable).parent)) or shutil.which("schemathesis")
    if exe is None:
        pytest.skip("schemathesis is not installed (the 'test' extra has it)")
    return [exe]


def test_schemathesis_all_checks_all_phases_several_seeds_no_failures(tmp_path):
    cmd = _schemathesis()
    # A small, nominal NLP with a short time limit (wait=true answers within 5 + 2 s), a
    # short event stream (it is fuzzed too, its events checked): this tests the HTTP
    # contract, not the planner.
    srv = Server(tmp_path, tmp_path / "logs", {"step_km": 20.0, "solve_time_limit_s": 5, "risk_confidence": 0.0,
                                               "max_body_bytes": 100000, "stream_lifetime_s": 2.0})
    reports = []
    try:
        srv.wait_plan(timeout=120)  # fuzz the service as it races: with a plan to serve
        config = tmp_path / "schemathesis.toml"
        config.write_text(CONFIG)
        for seed in SEEDS:
            t0 = time.perf_counter()
            run = subprocess.run(
                [*cmd, "--no-color", "--config-file", str(config), "run", srv.url + "/openapi.json",
                 "-H", f"Authorization: Bearer {WRITE}", "--checks", "all", "--max-time", str(FUZZ_TIME_S),
                 "--seed", seed, "--workers", "1", "--request-timeout", str(REQUEST_TIMEOUT_S),
                 "--generation-database", "none", "--max-examples", "25"],
                cwd=tmp_path, capture_output=True, text=True, timeout=FUZZ_TIME_S + 6 * REQUEST_TIMEOUT_S + 30)
            reports.append((seed, run.returncode, run.stdout + run.stderr, time.perf_counter() - t0))
    finally:
        srv.stop()
    for seed, code, out, took in reports:
        report = f"seed {seed}:\n" + out[-6000:]
        assert code == 0, report
        # It tested every route (not a run that skipped everything), the stateful phase too.
        assert re.search(r"Tested:\s+12\b", out), report
        assert re.search(r"Stateful", out), report
        assert took < FUZZ_TIME_S + 4 * REQUEST_TIMEOUT_S, (seed, took)
    log = srv.log_text()
    for op in ("POST /v1/telemetry", "POST /v1/forecast", "POST /v1/replan", "GET /v1/plan", "GET /v1/advice",
               "GET /v1/state", "GET /metrics", "GET /healthz", "GET /v1/route", "GET /v1/trace", "GET /v1/stream",
               "GET /v1/replans/"):
        assert f'"{op}' in log, op
    assert '"POST /v1/telemetry HTTP/1.1" 200' in log and '"POST /v1/telemetry HTTP/1.1" 422' in log
    assert not re.search(r'HTTP/1.1" 5\d\d', log) and "Traceback" not in log
