"""``strategist ingest can|mqtt``: the team's CAN bus or MQTT broker to the service.

The records go to a running service (``--url``, write token from ``--token`` or
``STRATEGIST_WRITE_TOKEN``), to JSON lines (``--out``: check a map without a service), or,
with neither, to the service's runtime in this process (its flight log in ``--log-dir``,
settings from ``--config``, as ``strategist serve`` would record them). Docs: docs/CAN.md,
docs/MQTT.md. On exit a JSON line of counts goes to stderr.
"""

from __future__ import annotations

import logging
import os
import signal
import sys
import threading
from pathlib import Path

from strategist.errors import InputError

log = logging.getLogger("strategist.bridge")

DRAIN_S = 10.0
"""How long a live bridge, asked to stop, goes on delivering what it has queued."""


def add_parser(sub) -> None:
    p = sub.add_parser("ingest", help="bridge the team's CAN bus or MQTT broker into the service",
                       description="Decode the team's telemetry (CAN frames with a DBC, MQTT messages) into "
                                   "telemetry records and send them to the service.")
    kinds = p.add_subparsers(dest="bridge", required=True, metavar="BRIDGE")
    can = kinds.add_parser("can", help="CAN frames (live SocketCAN or logs: candump .log, ASC, BLF) with a DBC",
                           description="Decode CAN frames with a DBC; the map TOML says which signals are which "
                                       "telemetry fields (docs/CAN.md).")
    can.add_argument("--dbc", type=Path, required=True, help="the car's CAN database (DBC; KCD, SYM, ARXML too)")
    can.add_argument("--map", type=Path, required=True, help="map TOML: [signals] field = { message, signal, scale }")
    src = can.add_mutually_exclusive_group(required=True)
    src.add_argument("--channel", help="a live bus, e.g. can0 or vcan0")
    src.add_argument("--log", type=Path, nargs="+", metavar="FILE", help="recorded frames: candump -L .log, .asc, "
                                                                          ".blf (and what python-can reads)")
    can.add_argument("--interface", default="socketcan", help="python-can interface of --channel (default socketcan)")
    _add_destination(can)
    can.set_defaults(run=run_can)

    mq = kinds.add_parser("mqtt", help="MQTT messages (paho-mqtt): PREFIX/telemetry, or the topics of a map",
                          description="Subscribe to the team's broker (QoS 1, persistent session); acknowledge a "
                                      "message once the service has its records (docs/MQTT.md).")
    mq.add_argument("--broker", required=True, metavar="HOST:PORT", help="the team's broker (port 1883, 8883 with TLS)")
    mq.add_argument("--map", type=Path, help="map TOML: [signals] field = { topic, key, scale } (default: PREFIX/"
                                             "telemetry carries POST /v1/telemetry bodies)")
    mq.add_argument("--prefix", default="solar", help="topic prefix without a map (default solar)")
    mq.add_argument("--client-id", default="strategist-ingest",
                    help="MQTT client id: the broker keeps this bridge's session under it (default strategist-ingest)")
    mq.add_argument("--username", help="broker user name")
    mq.add_argument("--password", help="broker password (default: STRATEGIST_MQTT_PASSWORD)")
    mq.add_argument("--tls", action="store_true", help="connect with TLS (implied by --cafile/--certfile)")
    mq.add_argument("--cafile", type=Path, help="CA certificate(s) the broker's certificate is checked against")
    mq.add_argument("--certfile", type=Path, help="client certificate (with --keyfile)")
    mq.add_argument("--keyfile", type=Path, help="client key")
    mq.add_argument("--insecure", action="store_true", help="TLS without checking the broker's certificate")
    _add_destination(mq)
    mq.set_defaults(run=run_mqtt)


def _add_destination(p) -> None:
    p.add_argument("--url", help="a running service, e.g. http://127.0.0.1:8000")
    p.add_argument("--token", help="its write token (default: STRATEGIST_WRITE_TOKEN)")
    p.add_argument("--out", type=Path, help="write the records as JSON lines here instead ('-': stdout)")
    p.add_argument("--config", type=Path, help="in process (no --url, --out): service TOML")
    p.add_argument("--log-dir", type=Path, help="in process: flight-recorder directory")
    p.add_argument("--batch", type=int, default=500, help="most records in one request (default 500)")
    p.add_argument("--flush-s", type=float, default=1.0, help="longest a record waits for its batch (default 1 s)")
    p.add_argument("--log-level", default="info", choices=("error", "warning", "info", "debug"))


class _RuntimeSink:
    """The service's runtime in this process, as a sink (what POST /v1/telemetry calls)."""

    def __init__(self, runtime):
        self.runtime = runtime

    def send(self, records: list) -> dict:
        from service.runtime import BadRecord
        from telemetry.bridges import Refused

        try:
            return self.runtime.ingest(records).to_json()
        except BadRecord as exc:
            raise Refused([(loc[0] if loc and isinstance(loc[0], int) else None, msg)
                           for loc, msg in exc.errors]) from None


def _open_sink(args):
    """(sink, closer) for the destination the arguments name."""
    from telemetry.bridges import HttpSink, JsonLinesSink

    if args.url and args.out:
        raise InputError("give --url or --out, not both", field="url")
    if args.url:
        token = args.token or os.environ.get("STRATEGIST_WRITE_TOKEN")
        if not token:
            raise InputError("--url needs the service's write token: --token or STRATEGIST_WRITE_TOKEN",
                             field="token")
        sink = HttpSink(args.url, token)
        return sink, sink.close
    if args.out:
        stream = sys.stdout if str(args.out) == "-" else open(args.out, "w")
        return JsonLinesSink(stream), (lambda: None) if stream is sys.stdout else stream.close
    from service import load_settings
    from service.runtime import ServiceRuntime

    runtime = ServiceRuntime(load_settings(args.config, log_dir=args.log_dir), require_tokens=False)
    runtime.start()
    return _RuntimeSink(runtime), runtime.close


def _stop_on_signals(stop: threading.Event) -> None:
    def handler(signum, frame):
        stop.set()

    try:
        signal.signal(signal.SIGTERM, handler)
        signal.signal(signal.SIGINT, handler)
    except ValueError:  # not the main thread (a test calling main): the caller stops it
        pass


def _setup(args, tally):
    """(delivery, closer of its sink); call once the inputs are checked (it may start a runtime)."""
    from telemetry.bridges import Delivery

    if args.batch < 1 or not args.flush_s > 0:
        raise InputError("--batch must be >= 1 and --flush-s > 0", field="batch" if args.batch < 1 else "flush_s")
    sink, close_sink = _open_sink(args)
    return Delivery(sink, tally, batch_records=args.batch, flush_s=args.flush_s), close_sink


def _logging(args) -> None:
    logging.basicConfig(level=args.log_level.upper(), stream=sys.stderr,
                        format="%(asctime)s %(levelname)s %(name)s: %(message)s")


def _finish(delivery, close_sink, *counts: dict, drain: bool = True, timeout_s: float | None = None) -> None:
    """Stop delivering (with ``drain``: what is queued first, up to ``timeout_s``), close the
    sink, print the counts."""
    from telemetry.bridges import dumps_counts

    try:
        delivery.close(drain=drain, timeout_s=timeout_s)
    finally:
        close_sink()
        print(dumps_counts(*counts, delivery.counts()), file=sys.stderr)


def run_can(args) -> int:
    from telemetry.bridges import Tally, read_map
    from telemetry.bridges.canbus import CanDecoder, load_dbc
    from telemetry.bridges.canlog import frames_from_bus, frames_from_log

    _logging(args)
    tally = Tally()
    decoder = CanDecoder(load_dbc(args.dbc), read_map(args.map, "can"), tally, dbc_path=str(args.dbc))
    delivery, close_sink = _setup(args, tally)
    stop = threading.Event()
    drain = True
    try:
        if args.log:
            for path in args.log:
                for t_s, key, data in frames_from_log(path, tally, decoder.wanted):
                    rec = decoder.feed(t_s, key, data)
                    if rec is not None:
                        delivery.put([rec])
        else:
            import can

            _stop_on_signals(stop)
            try:
                bus = can.Bus(interface=args.interface, channel=args.channel)
            except (can.CanError, OSError, ValueError, ImportError) as exc:
                raise InputError(f"cannot open {args.interface} channel {args.channel!r}: {exc}",
                                 field="channel") from None
            log.info("reading %s %s", args.interface, args.channel)
            try:
                for t_s, key, data in frames_from_bus(bus, tally, stop):
                    rec = decoder.feed(t_s, key, data)
                    if rec is not None:
                        delivery.put([rec])
            finally:
                bus.shutdown()
    except BaseException:
        drain = False
        raise
    finally:
        # A log is imported whole; a live bus stops within DRAIN_S even if the service is away.
        _finish(delivery, close_sink, decoder.counts(), drain=drain, timeout_s=None if args.log else DRAIN_S)
    return 0


def run_mqtt(args) -> int:
    from telemetry.bridges import Tally, read_map
    from telemetry.bridges.broker import BrokerOptions
    from telemetry.bridges.mqtt_in import MqttBridge

    _logging(args)
    bmap = read_map(args.map, "mqtt") if args.map else None
    opts = BrokerOptions.parse(args.broker, username=args.username,
                               password=args.password or os.environ.get("STRATEGIST_MQTT_PASSWORD"), tls=args.tls,
                               cafile=args.cafile, certfile=args.certfile, keyfile=args.keyfile,
                               insecure=args.insecure)
    tally = Tally()
    delivery, close_sink = _setup(args, tally)
    stop = threading.Event()
    _stop_on_signals(stop)
    try:
        bridge = MqttBridge(opts, delivery, tally, bmap=bmap, prefix=args.prefix, client_id=args.client_id)
    except BaseException:
        _finish(delivery, close_sink, {}, drain=False)
        raise
    bridge.start()
    try:
        while not stop.wait(0.2):
            if bridge.error is not None:
                raise bridge.error
            if delivery.error is not None:
                raise delivery.error
    finally:
        counts = {"messages": bridge.messages, "connections": bridge.connections, **tally.counts}
        if bridge.assembler is not None:
            counts["records"] = bridge.assembler.records
        try:
            # Deliver (and acknowledge, on this connection) what is queued; what is not
            # delivered by then stays unacknowledged: the broker sends it to the next run.
            _finish(delivery, close_sink, counts, drain=True, timeout_s=DRAIN_S)
        finally:
            bridge.stop()
    return 0
