"""The chase-car dashboard (``GET /``) in a real headless Chromium against a real uvicorn
server in a subprocess: the token from the URL fragment, values as posted, live updates
without a reload, nothing requested off loopback, no token in any log, and a stream
that ends when the server shuts down.

Needs Debian's ``chromium`` (/usr/bin/chromium) and Playwright's Python client (the
``test`` extra); skips with a reason without them. ``playwright install`` is not used.
"""

from __future__ import annotations

import datetime as dt
import os
import re
import signal
import threading
import time
from pathlib import Path
from urllib.parse import urlsplit

import httpx
import pytest

from service_helpers import READ, START_UTC, WRITE, Server, drive, replan_and_wait

CHROMIUM = os.environ.get("STRATEGIST_CHROMIUM", "/usr/bin/chromium")
CHROMIUM_ARGS = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
                 "--disable-background-networking", "--disable-component-update", "--disable-sync"]
LOOPBACK = {"127.0.0.1", "localhost", "::1"}
_has_a_segment = re.compile(r"M[-\d.]+ [-\d.]+L")  # an SVG path with at least one line


class DashboardServer(Server):
    """test_service's server, without a plan at start (the page must cope); its output is
    unbuffered, so its log holds every access line."""

    def __init__(self, tmp: Path, log_dir: Path):
        super().__init__(tmp, log_dir, {"step_km": 6.0, "solve_time_limit_s": 60, "replan_on_start": False},
                         name="dashboard")


@pytest.fixture(scope="module")
def sync_playwright():
    try:
        from playwright.sync_api import sync_playwright
    except ImportError:
        pytest.skip("playwright is not installed (pip install playwright; the 'test' extra has it)")
    if not (os.path.isfile(CHROMIUM) and os.access(CHROMIUM, os.X_OK)):
        pytest.skip(f"no chromium at {CHROMIUM} (apt-get install chromium)")
    return sync_playwright


@pytest.fixture(scope="module")
def server(tmp_path_factory, sync_playwright):
    tmp = tmp_path_factory.mktemp("dash")
    srv = DashboardServer(tmp, tmp / "logs")
    srv.log_dir = tmp / "logs"
    yield srv
    srv.stop()


@pytest.fixture(scope="module")
def browser(sync_playwright, server):
    with sync_playwright() as p:
        b = p.chromium.launch(executable_path=CHROMIUM, args=CHROMIUM_ARGS)
        yield b
        b.close()


@pytest.fixture(scope="module")
def requests_seen(sync_playwright):  # no browser, no requests to check: skipped with the browser tests
    return []


@pytest.fixture
def new_page(browser, requests_seen):
    """A page in a fresh context (its own sessionStorage) whose every request is kept."""
    contexts = []

    def make():
        ctx = browser.new_context(viewport={"width": 1280, "height": 800})
        contexts.append(ctx)
        page = ctx.new_page()
        page.on("request", lambda r: requests_seen.append(r.url))
        errors = []
        page.on("pageerror", lambda e: errors.append(str(e)))
        page.errors = errors
        return page

    yield make
    for ctx in contexts:
        ctx.close()


def record(route, k: int, soc: float, speed_kmh: float = 62.0) -> dict:
    """One telemetry record k seconds into the race, the car at 60 km/h along the route."""
    return {**drive(route, 60.0 / 3.6 * k, 1, t0=START_UTC + dt.timedelta(seconds=k))[0],
            "soc": soc, "speed_kmh": speed_kmh}


def post(server, body):
    with server.client(WRITE) as c:
        r = c.post("/v1/telemetry", json=body)
        assert r.status_code == 200, r.text


def test_without_a_token_the_page_asks_for_one(server, new_page):
    from playwright.sync_api import expect

    page = new_page()
    resp = page.goto(server.url + "/")
    assert resp.status == 200
    assert "default-src 'none'" in resp.headers["content-security-policy"]  # nothing from elsewhere
    expect(page.locator("#message")).to_be_visible(timeout=10_000)
    expect(page.locator("#message")).to_contain_text("#token=")
    expect(page.locator("#message")).to_contain_text("read token")
    assert page.locator("#board").is_hidden()
    assert not page.errors


def test_a_wrong_token_is_refused_plainly(server, new_page):
    from playwright.sync_api import expect

    page = new_page()
    page.goto(server.url + "/#token=not-the-token")
    expect(page.locator("#message")).to_contain_text("refused", timeout=10_000)
    expect(page.locator("#message")).to_contain_text("#token=")
    assert page.evaluate("sessionStorage.length") == 0  # a refused token is not kept
    # The right token in the fragment, later, in the same tab: the page takes it.
    page.evaluate(f"location.hash = 'token={READ}'")
    expect(page.locator("#board")).to_be_visible(timeout=10_000)
    assert not page.errors


def test_live_dashboard(server, new_page, route):
    from playwright.sync_api import expect

    page = new_page()
    page.goto(server.url + f"/#token={READ}")
    # The token leaves the address bar for the tab's sessionStorage.
    page.wait_for_function("sessionStorage.getItem('strategist.readToken') !== null", timeout=10_000)
    assert READ not in page.url and page.evaluate("location.hash") == ""
    # No plan yet (replan_on_start is off): said plainly, nothing broken.
    expect(page.locator("#target-speed")).to_contain_text("no plan yet", timeout=10_000)
    expect(page.locator("#plan-status")).to_contain_text("No plan yet")
    expect(page.locator("#next-stop")).to_contain_text("no plan yet")
    expect(page.locator("#soc")).to_contain_text("no telemetry")

    post(server, [record(route, 0, 0.95), record(route, 5, 0.931, speed_kmh=58.0)])
    expect(page.locator("#soc-value")).to_have_text("93.1", timeout=10_000)
    expect(page.locator("#measured-speed")).to_have_text("58")

    with server.client(WRITE) as c:
        done = replan_and_wait(c)
        assert done["status"] == "optimal", done
    with server.client(READ) as c:
        advice = c.get("/v1/advice").json()
        geometry = c.get("/v1/route").json()
    expect(page.locator("#target-speed-value")).to_have_text(re.compile(r"^\d+$"), timeout=15_000)
    assert abs(int(page.locator("#target-speed-value").inner_text()) - advice["target_speed_kmh"]) <= 0.5 + 1e-9
    expect(page.locator("#target-speed")).to_contain_text("measured 58")
    expect(page.locator("#plan-status")).to_contain_text("Plan optimal")
    expect(page.locator("#next-stop-name")).to_have_text(advice["next_stop"]["name"])
    expect(page.locator("#next-stop")).to_contain_text(f"{100 * advice['next_stop']['soc_arrival']:.1f} %")
    expect(page.locator("#next-stop")).to_contain_text("Camp today")
    expect(page.locator("#soc")).to_contain_text("plan here")

    # A new record changes the screen without a reload.
    page.evaluate("window.__sameDocument = 42")
    post(server, record(route, 60, 0.853, speed_kmh=61.0))
    expect(page.locator("#soc-value")).to_have_text("85.3", timeout=10_000)
    expect(page.locator("#measured-speed")).to_have_text("61")
    assert page.evaluate("window.__sameDocument") == 42

    # The map: the route's own coordinates, every control stop, the car.
    assert page.locator("#route-map path.route-all").count() == 1
    assert len(page.locator("#route-map path.route-all").get_attribute("d")) > 1000
    assert page.locator("#route-map circle.stop-dot").count() == len(geometry["control_stops"]) > 0
    assert page.locator("#route-map circle.car-dot").count() == 1
    # The charts: plan and the measured trace.
    for chart in ("#speed-chart", "#soc-chart"):
        assert len(page.locator(f"{chart} path.plan-line").get_attribute("d")) > 100
        expect(page.locator(f"{chart} path.meas-line")).to_have_attribute("d", _has_a_segment, timeout=5_000)

    # A reload in the same tab keeps the token (sessionStorage) and the measured trace.
    page.reload()
    expect(page.locator("#soc-value")).to_have_text("85.3", timeout=10_000)
    expect(page.locator("#speed-chart path.meas-line")).to_have_attribute("d", _has_a_segment, timeout=5_000)
    assert not page.errors


def _sse(event: str, data) -> str:
    import json

    return f"event: {event}\ndata: {json.dumps(data)}\n\n"


def _streamed_page(new_page, server, now, plan, risk, soc, last_failure):
    """A page whose /v1/stream the test writes: ``plan``, then a state 20 s before ``now``
    at km 50 with ``soc``, carrying ``risk``."""
    state = {"server_time": now.isoformat(),
             "state": {"time": (now - dt.timedelta(seconds=20)).isoformat(), "distance_km": 50.0, "soc": soc,
                       "speed_kmh": 68.0, "parked": False, "parked_reason": None, "telemetry_count": 10},
             "plan": {"plan_id": plan["plan_id"], "status": plan["status"], "message": plan["message"],
                      "created_at": plan["created_at"], "stale_after_s": 6 * 3600.0},
             "risk": risk, "last_failure": last_failure,
             "advice": {"target_speed_kmh": 70.0, "speed_limit_kmh": 100.0, "next_stop": None, "camp_today": None}}
    page = new_page()
    page.route("**/v1/stream", lambda r: r.fulfill(status=200, headers={"content-type": "text/event-stream"},
                                                  body="retry: 2000\n\n" + _sse("plan", plan) + _sse("state", state)))
    page.goto(server.url + f"/#token={READ}")
    return page


def test_a_failed_stale_plan_and_its_risk_are_plain_to_see(server, new_page):
    """The page's own rules, on a stream the test writes: a plan that failed its check,
    7 h old, the SoC off it, carrying a risk object."""
    from playwright.sync_api import expect

    now = dt.datetime(2025, 8, 24, 3, 0, tzinfo=dt.timezone.utc)
    made = (now - dt.timedelta(hours=7)).isoformat()
    risk = {"method": "error model", "p10_min_soc": 0.132, "p10_margin_soc": -0.018, "p10_margin_km": 190.0,
            "probability_below_floor": 0.14, "confidence": 0.0, "max_backoff_soc": 0.0}
    failure = "check_failed: the simulated car goes down to SoC 0.136 at km 190"
    plan = {"plan_id": "p1", "status": "check_failed", "message": failure.split(": ", 1)[1], "created_at": made,
            "timezone": "Australia/Darwin",
            "nodes": {"distance_km": [0, 100, 200], "soc": [0.9, 0.6, 0.4], "speed_kmh": [60, 70, 80]},
            "segments": {"start_km": [0, 100], "end_km": [100, 200], "mean_speed_kmh": [70, 80],
                         "speed_limit_kmh": [100, 100]},
            "control_stops": [], "camps": [], "totals": {"min_soc": 0.4, "min_soc_km": 200},
            "risk": risk, "soc_min": 0.15, "soc_max": 0.95, "soc_deviation": 0.04}
    page = _streamed_page(new_page, server, now, plan, risk, 0.70, failure)
    status = page.locator("#plan-status")
    expect(status).to_contain_text("CHECK FAILED", timeout=10_000)
    expect(status).to_have_class(re.compile(r"\bbad\b"))
    for words in ("made 7 h 00 min ago", "FAILED", "STALE", "OFF PLAN: SoC 5.0 pts below", "km 190"):
        expect(status).to_contain_text(words)
    expect(page.locator("#target-speed-value")).to_have_text("70")
    expect(page.locator("#soc-plan")).to_have_text("75.0 %")  # the plan's SoC at km 50
    expect(page.locator("#soc-margin")).to_have_text("\u22125.0 pts")
    expect(page.locator("#soc-risk")).to_contain_text("P10 sun: floor \u22121.8 pts at km 190, 14 % chance below")
    expect(page.locator("#next-stop-name")).to_have_text("no more stops")
    assert not page.errors


def test_an_ensemble_plan_shows_its_members(server, new_page):
    """A plan judged against an ensemble: its risk in members' words on the SoC tile, and
    the SoC under the members as a fan (whole spread and P10-P90) behind the plan's line."""
    from playwright.sync_api import expect

    now = dt.datetime(2025, 8, 24, 3, 0, tzinfo=dt.timezone.utc)
    km = [0.0, 100.0, 200.0, 300.0]
    members = {"members": 30, "holding": 27, "probability_below_floor": 0.1, "failing": ["m03", "m11", "m19"],
               "breach_days": [4], "breach_km_min": 2380.0, "breach_km_max": 2460.0, "worst_shortfall_kwh": 1.2,
               "fan_km": km, "fan_soc_min": [0.9, 0.5, 0.3, 0.1], "fan_soc_p10": [0.9, 0.55, 0.4, 0.2],
               "fan_soc_p50": [0.9, 0.6, 0.45, 0.3], "fan_soc_p90": [0.9, 0.65, 0.5, 0.35],
               "fan_soc_max": [0.9, 0.7, 0.6, 0.5]}
    risk = {"method": "forecast P10", "p10_min_soc": 0.2, "p10_margin_soc": 0.05, "p10_margin_km": 300.0,
            "probability_below_floor": 0.1, "confidence": 0.0, "max_backoff_soc": 0.0, "members": members}
    plan = {"plan_id": "p2", "status": "optimal", "message": "", "created_at": (now - dt.timedelta(minutes=5)).isoformat(),
            "timezone": "Australia/Darwin",
            "nodes": {"distance_km": km, "soc": [0.9, 0.6, 0.45, 0.3], "speed_kmh": [60, 70, 80, 75]},
            "segments": {"start_km": km[:-1], "end_km": km[1:], "mean_speed_kmh": [70, 80, 75],
                         "speed_limit_kmh": [100, 100, 100]},
            "control_stops": [], "camps": [], "totals": {"min_soc": 0.3, "min_soc_km": 300},
            "risk": risk, "soc_min": 0.15, "soc_max": 0.95, "soc_deviation": 0.04}
    page = _streamed_page(new_page, server, now, plan, risk, 0.75, None)
    expect(page.locator("#soc-risk")).to_contain_text(
        "floor holds in 27 of 30 members; the first fails on day 4 at km 2380", timeout=10_000)
    for band in ("fan-outer", "fan-inner"):
        expect(page.locator(f"#soc-chart path.{band}")).to_have_attribute("d", _has_a_segment, timeout=5_000)
    expect(page.locator("#fan-legend")).to_be_visible()
    assert not page.errors


def test_route_and_trace_endpoints(server):
    assert httpx.get(server.url + "/v1/route").status_code == 401
    assert httpx.get(server.url + "/v1/stream").status_code == 401
    with server.client("wrong") as c:
        assert c.get("/v1/trace").status_code == 403
    with server.client(READ) as c:
        g = c.get("/v1/route").json()
        tr = c.get("/v1/trace").json()
    assert 100 <= len(g["km"]) == len(g["lat"]) == len(g["lon"]) <= 5000
    assert g["km"][0] == 0.0 and g["km"][-1] == pytest.approx(g["length_km"], abs=0.01)
    assert all(a < b for a, b in zip(g["km"], g["km"][1:]))
    assert all(0 < s["km"] < g["finish_km"] for s in g["control_stops"])
    assert len(tr["time"]) == len(tr["distance_km"]) == len(tr["soc"]) >= 2
    spec = httpx.get(server.url + "/openapi.json").json()
    for path in ("/v1/route", "/v1/trace", "/v1/stream"):
        assert path in spec["paths"]
    assert "RouteGeometry" in spec["components"]["schemas"] and "MeasuredTrace" in spec["components"]["schemas"]


def test_no_request_leaves_loopback(requests_seen):
    assert requests_seen, "the browser made no requests?"
    for url in requests_seen:
        parts = urlsplit(url)
        if parts.scheme in ("data", "blob", "about"):
            continue
        assert parts.hostname in LOOPBACK, url
        sent = parts._replace(fragment="").geturl()  # what goes on the wire
        assert READ not in sent and WRITE not in sent, url


def test_stream_ends_on_shutdown_and_no_token_is_logged(server, new_page):
    from playwright.sync_api import expect

    page = new_page()  # a viewer holds a stream open ...
    page.goto(server.url + f"/#token={READ}")
    expect(page.locator("#conn")).to_have_text("live", timeout=10_000)
    got = []  # ... and so does a plain client

    def listen():
        try:
            with httpx.Client(timeout=30, headers={"Authorization": f"Bearer {READ}"}) as c:
                with c.stream("GET", server.url + "/v1/stream") as r:
                    for chunk in r.iter_text():
                        got.append(chunk)
        except httpx.HTTPError as exc:
            got.append(exc)

    t = threading.Thread(target=listen, daemon=True)
    t.start()
    deadline = time.time() + 10
    while not any(isinstance(c, str) and "event: state" in c for c in got) and time.time() < deadline:
        time.sleep(0.1)
    assert any(isinstance(c, str) and "event: state" in c for c in got)
    t0 = time.time()
    server.proc.send_signal(signal.SIGTERM)
    server.proc.wait(timeout=20)
    took = time.time() - t0
    t.join(timeout=5)
    assert took < 5.0, f"shutdown took {took:.1f} s with streams open"
    assert not t.is_alive()
    expect(page.locator("#conn")).not_to_have_text("live", timeout=10_000)  # the page noticed

    out = server.log_path.read_text()
    assert "GET /v1/stream" in out and "GET / " in out  # the access log is in there
    assert READ not in out and WRITE not in out
    for f in server.log_dir.rglob("*"):
        if f.is_file():
            data = f.read_bytes()
            assert READ.encode() not in data and WRITE.encode() not in data, f


@pytest.fixture(scope="module")
def route():
    from strategist.model.route import load_route

    return load_route()


def test_static_assets_are_packaged():
    """The page and its assets are package data (hatch ships every file under service/)."""
    import service

    static = Path(service.__file__).with_name("static")
    for name in ("index.html", "app.js", "app.css"):
        assert (static / name).is_file()
    html = (static / "index.html").read_text()
    for name in ("index.html", "app.js", "app.css"):
        text = (static / name).read_text()
        assert "https://" not in text and "//cdn" not in text, name  # nothing from another host
    assert "http://" not in html
