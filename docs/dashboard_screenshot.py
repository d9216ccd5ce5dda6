"""Screenshot the chase-car dashboard in the middle of a simulated race day (docs/dashboard.png).

    strategist simulate --log race.mcap --replan stops --seed 3
    python docs/dashboard_screenshot.py race.mcap --at 2025-08-25T13:40+09:30 --out docs/dashboard.png

The flight log is cut at ``--at`` into a fresh log directory; a service on it (restored
from that log, its clock standing at ``--at``) is served on a loopback port and the page
is shot in headless Chromium (Debian's /usr/bin/chromium through Playwright).
"""

from __future__ import annotations

import argparse
import datetime as dt
import os
import shutil
import socket
import tempfile
import threading
import time
from pathlib import Path

CHROMIUM_ARGS = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
                 "--disable-background-networking", "--disable-component-update", "--disable-sync"]


def cut_log(src: Path, at: dt.datetime, log_dir: Path) -> int:
    """Copy the messages of ``src`` logged up to ``at`` into a recorder log in ``log_dir``."""
    from telemetry import FlightRecorder, read_log

    n = 0
    with FlightRecorder(log_dir, file_name=f"strategist-{at:%Y%m%d}-000000000000.mcap", fsync=False) as rec:
        for m in read_log(src):
            if m.log_time > at:
                break
            rec.append(m.topic, m.message, m.log_time)
            n += 1
    return n


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("log", type=Path, help="flight log of a simulated race (strategist simulate --log)")
    ap.add_argument("--at", required=True, type=dt.datetime.fromisoformat, help="the moment to show (ISO 8601)")
    ap.add_argument("--out", type=Path, default=Path("docs/dashboard.png"))
    ap.add_argument("--size", default="1280x800", help="viewport, e.g. 1280x800 (a 10-inch tablet)")
    ap.add_argument("--step-km", type=float, default=3.0, help="the simulation's planning grid")
    ap.add_argument("--chromium", default="/usr/bin/chromium")
    args = ap.parse_args()

    import uvicorn
    from playwright.sync_api import sync_playwright

    from service import ServiceSettings, create_app
    from service.runtime import ServiceRuntime

    at = args.at.astimezone(dt.timezone.utc)
    tmp = Path(tempfile.mkdtemp(prefix="dashboard-shot-"))
    print(f"{cut_log(args.log, at, tmp / 'logs')} messages up to {at.isoformat()}")
    read, write = "r-" + os.urandom(8).hex(), "w-" + os.urandom(8).hex()
    settings = ServiceSettings(read_token=read, write_token=write, log_dir=tmp / "logs", step_km=args.step_km,
                               replan_on_start=False)
    t0 = time.monotonic()
    runtime = ServiceRuntime(settings, clock=lambda: at + dt.timedelta(seconds=time.monotonic() - t0))
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    server = uvicorn.Server(uvicorn.Config(create_app(runtime=runtime), host="127.0.0.1", port=port,
                                           log_level="warning"))
    thread = threading.Thread(target=server.run, daemon=True)
    thread.start()
    while not server.started:
        time.sleep(0.1)
    w, h = (int(x) for x in args.size.split("x"))
    try:
        with sync_playwright() as p:
            browser = p.chromium.launch(executable_path=args.chromium, args=CHROMIUM_ARGS)
            page = browser.new_page(viewport={"width": w, "height": h})
            page.goto(f"http://127.0.0.1:{port}/#token={read}")
            page.wait_for_selector("#speed-chart path.plan-line", timeout=30_000)
            page.wait_for_function("document.querySelector('#conn').textContent === 'live'", timeout=30_000)
            page.wait_for_timeout(1500)
            args.out.parent.mkdir(parents=True, exist_ok=True)
            page.screenshot(path=str(args.out))
            browser.close()
    finally:
        server.should_exit = True
        thread.join(timeout=70)
        shutil.rmtree(tmp, ignore_errors=True)
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
