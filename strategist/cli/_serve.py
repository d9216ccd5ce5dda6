"""``strategist serve``: the HTTP service (FastAPI on uvicorn)."""

from __future__ import annotations

from pathlib import Path

from ._inputs import add_nowcast_arguments


def add_parser(sub) -> None:
    p = sub.add_parser("serve", help="run the strategist service (telemetry in, plans out) over HTTP",
                       description="Serve the /v1 API. Tokens come from STRATEGIST_WRITE_TOKEN and "
                                   "STRATEGIST_READ_TOKEN (or the config file).")
    p.add_argument("--host", default="127.0.0.1")
    p.add_argument("--port", type=int, default=8000)
    p.add_argument("--config", type=Path, help="service TOML (settings; inputs: event, vehicle, route, forecast...)")
    p.add_argument("--log-dir", type=Path,
                   help="flight-recorder directory (default: STRATEGIST_LOG_DIR or ./strategist-logs)")
    add_nowcast_arguments(p)
    p.add_argument("--risk-confidence", type=float, default=None,
                   help="probability with which plans keep the SoC floor under the sun's error (default 0: nominal)")
    p.add_argument("--scenario", choices=("p50", "p10", "p90"), default=None,
                   help="which sun of uploaded forecasts to plan on (default p50)")
    p.add_argument("--mqtt", metavar="HOST:PORT", help="publish advice and plans to this MQTT broker (retained, "
                                                       "QoS 1; docs/MQTT.md)")
    p.add_argument("--mqtt-prefix", help="topic prefix of --mqtt (default solar: solar/advice, solar/plan)")
    p.add_argument("--log-level", default="info", choices=("critical", "error", "warning", "info", "debug"))
    p.set_defaults(run=run)


def run(args) -> int:
    import sys

    import uvicorn

    # The re-plan worker shares the interpreter with the HTTP threads. While it runs
    # Python (plan tables, the forward check) a request waiting for the GIL waits up to
    # the switch interval, at every hand-off (event loop, thread pool, back). 5 ms by
    # default: p99 telemetry latency 29 ms during back-to-back solves; 0.1 ms: 12-16 ms,
    # solves as fast (benchmarks/service_bench.py).
    sys.setswitchinterval(1e-4)

    from service import create_app

    app = create_app(settings_from_args(args))
    uvicorn.run(app, host=args.host, port=args.port, log_level=args.log_level)
    return 0


def settings_from_args(args):
    """The service settings: flags over ``STRATEGIST_*`` variables over ``--config`` over defaults."""
    from service import load_settings

    return load_settings(args.config, log_dir=args.log_dir, nowcast_window_h=args.nowcast_window_h,
                         nowcast_decay_h=args.nowcast_decay_h, risk_confidence=args.risk_confidence,
                         forecast_scenario=args.scenario, learn=False if args.no_learning else None, mqtt=args.mqtt,
                         mqtt_prefix=args.mqtt_prefix)
