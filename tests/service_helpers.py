"""Starting the real service for tests: ``strategist serve`` under uvicorn in a
subprocess, its tokens, and telemetry and forecasts to post to it. test_service*.py and
test_dashboard.py share these rather than each starting a server its own way."""

from __future__ import annotations

import datetime as dt
import math
import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import httpx

WRITE, READ = "w-" + "x" * 30, "r-" + "y" * 30
START_UTC = dt.datetime(2025, 8, 23, 23, 0, tzinfo=dt.timezone.utc)  # 08:30 ACST, the race start
DEFAULT_CONFIG = {"step_km": 6.0, "solve_time_limit_s": 120, "max_body_bytes": 200000}


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _toml(value) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, (int, float)):
        return repr(value)
    return '"' + str(value).replace("\\", "\\\\").replace('"', '\\"') + '"'


class Server:
    """``strategist serve`` on a free port with ``config`` as its [service] table (default:
    DEFAULT_CONFIG), unbuffered output in ``log_path``; waits until /healthz answers."""

    def __init__(self, tmp: Path, log_dir: Path, config: dict | None = None, *, env: dict | None = None,
                 name: str = "service", start_timeout_s: float = 90):
        self.port = _free_port()
        self.url = f"http://127.0.0.1:{self.port}"
        self.log_dir = log_dir
        cfg = tmp / f"{name}-{self.port}.toml"
        cfg.write_text("[service]\n" + "".join(f"{k} = {_toml(v)}\n" for k, v in (config or DEFAULT_CONFIG).items()))
        env = {**os.environ, "STRATEGIST_WRITE_TOKEN": WRITE, "STRATEGIST_READ_TOKEN": READ, "PYTHONUNBUFFERED": "1",
               **(env or {})}
        self.log_path = tmp / f"server-{self.port}.log"
        self.stderr = open(self.log_path, "w")
        self.proc = subprocess.Popen([sys.executable, "-m", "strategist.cli", "serve", "--port", str(self.port),
                                      "--config", str(cfg), "--log-dir", str(log_dir)],
                                     stdout=self.stderr, stderr=subprocess.STDOUT, env=env)
        deadline = time.time() + start_timeout_s
        while time.time() < deadline:
            if self.proc.poll() is not None:
                break
            try:
                if httpx.get(self.url + "/healthz", timeout=1).status_code == 200:
                    return
            except httpx.HTTPError:
                time.sleep(0.2)
        self.stop()
        raise RuntimeError("server did not start: " + self.log_path.read_text()[-2000:])

    def log_text(self) -> str:
        return self.log_path.read_text()

    def client(self, token: str | None = WRITE, timeout: float = 600) -> httpx.Client:
        headers = {"Authorization": f"Bearer {token}"} if token else {}
        return httpx.Client(base_url=self.url, headers=headers, timeout=timeout)

    def wait_plan(self, timeout=240, differs_from: str | None = None):
        """The served plan, once there is one (other than ``differs_from``)."""
        with self.client(READ) as c:
            deadline = time.time() + timeout
            while time.time() < deadline:
                r = c.get("/v1/plan")
                if r.status_code == 200 and r.json()["plan_id"] != differs_from:
                    return r.json()
                time.sleep(0.5)
        raise AssertionError("no plan")

    def kill9(self):
        self.proc.send_signal(signal.SIGKILL)
        self.proc.wait(timeout=10)

    def stop(self, timeout_s: float = 30) -> float:
        """SIGTERM, then SIGKILL after ``timeout_s``; returns how long it took to exit."""
        t0 = time.perf_counter()
        if self.proc.poll() is None:
            self.proc.terminate()
            try:
                self.proc.wait(timeout=timeout_s)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(timeout=10)
        if not self.stderr.closed:
            self.stderr.close()
        return time.perf_counter() - t0


def drive(route, start_s: float, seconds: int, speed_kmh: float = 60.0, t0=START_UTC, soc0=0.95, every_s=5):
    """Telemetry of the car driving at constant speed from start_s (route metres). Its
    readings agree with each other as a car's would (the service learns the car from
    them): the SoC falls 2e-5 a second, 216 W out of the seed car's 10.8 MJ pack, while the
    array gives 700 W (the motor and the standing load draw 916 W at 60 km/h)."""
    out = []
    v = speed_kmh / 3.6
    for k in range(0, seconds, every_s):
        s = start_s + v * k
        lat, lon = route.position_at(s)
        out.append({"time": (t0 + dt.timedelta(seconds=k)).isoformat(), "lat": round(float(lat), 6),
                    "lon": round(float(lon), 6), "speed_kmh": speed_kmh, "soc": round(soc0 - 2e-5 * k, 5),
                    "battery_power_w": 216.0, "array_power_w": 700.0})
    return out


def open_meteo_forecast(route, kms=(0, 500, 1000, 1500, 2000, 2500, 3000), sun=0.5, at=None):
    """An Open-Meteo-shaped multi-location forecast along the route (or at the (lat, lon)
    pairs ``at``): hourly, local time, a clear sky dimmed to ``sun`` (what a cloudy day
    would send)."""
    sites = []
    places = at if at is not None else [route.position_at(km * 1000.0) for km in kms]
    for lat, lon in places:
        times = [f"2025-08-{d:02d}T{h:02d}:00" for d in range(23, 32) for h in range(24)]
        sw = [sun * max(0.0, 900 * math.sin(math.pi * (h - 6.5) / 12)) for d in range(23, 32) for h in range(24)]
        sites.append({
            "latitude": float(lat), "longitude": float(lon), "utc_offset_seconds": 34200,
            "timezone": "Australia/Darwin", "timezone_abbreviation": "ACST",
            "hourly_units": {"time": "iso8601", "shortwave_radiation": "W/m²", "direct_normal_irradiance": "W/m²",
                             "diffuse_radiation": "W/m²", "temperature_2m": "°C", "wind_speed_10m": "km/h",
                             "wind_direction_10m": "°"},
            "hourly": {"time": times, "shortwave_radiation": sw, "direct_normal_irradiance": [1.1 * x for x in sw],
                       "diffuse_radiation": [0.2 * x for x in sw], "temperature_2m": [25.0] * len(times),
                       "wind_speed_10m": [10.0] * len(times), "wind_direction_10m": [135.0] * len(times)},
        })
    return sites


def replan_and_wait(client: httpx.Client, timeout_s: float = 600.0) -> dict:
    """POST /v1/replan?wait=true and, when the bounded wait ends first (202, a loaded
    machine), poll the request's status until it is done: the outcome as the 200 answer
    gives it (request_id, plan_id, status, message, accepted, current_plan_id)."""
    r = client.post("/v1/replan", params={"wait": "true"})
    if r.status_code == 200:
        return r.json()
    assert r.status_code == 202, r.text
    poll, deadline = r.json()["poll"], time.time() + timeout_s
    while time.time() < deadline:
        st = client.get(poll)
        assert st.status_code == 200, st.text
        out = st.json()
        if out["status"] == "done":
            return {"request_id": out["request_id"], "plan_id": out["plan_id"], "status": out["plan_status"],
                    "message": out["message"], "accepted": out["accepted"], "current_plan_id": out["current_plan_id"]}
        time.sleep(0.5)
    raise AssertionError(f"re-plan {poll} not done in {timeout_s} s")
