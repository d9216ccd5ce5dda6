"""How to reach the team's MQTT broker (address, TLS, user and password): one paho-mqtt
client setup for the bridge that subscribes and the service that publishes."""

from __future__ import annotations

import ssl
from dataclasses import dataclass
from pathlib import Path

import paho.mqtt.client as mqtt
from paho.mqtt.packettypes import PacketTypes
from paho.mqtt.properties import Properties

from strategist.errors import InputError

__all__ = ["BrokerOptions", "make_client", "session_properties"]

SESSION_EXPIRY_S = 7 * 24 * 3600
"""How long the broker keeps a bridge's session (its subscriptions and the QoS 1 messages
not yet acknowledged) while the bridge is away: longer than a race."""
RECEIVE_MAXIMUM = 1000
"""QoS 1 messages the broker may have in flight to us unacknowledged: the bridge holds its
acknowledgements until the service has the records, so this bounds a batch's messages."""


@dataclass(frozen=True)
class BrokerOptions:
    host: str
    port: int = 1883
    username: str | None = None
    password: str | None = None
    tls: bool = False
    cafile: Path | None = None
    certfile: Path | None = None
    keyfile: Path | None = None
    insecure: bool = False
    """TLS without checking the broker's certificate (a self-signed test broker only)."""
    keepalive_s: int = 15
    reconnect_s: tuple[int, int] = (1, 30)
    """First and longest wait between reconnection attempts (paho doubles it)."""

    @classmethod
    def parse(cls, address: str, **kwargs) -> "BrokerOptions":
        """``HOST:PORT`` (or ``HOST``: port 1883, 8883 with TLS); an InputError otherwise."""
        host, sep, port = address.rpartition(":")
        if not sep:
            host, port = address, ""
        tls = kwargs.get("tls") or any(kwargs.get(k) for k in ("cafile", "certfile"))
        try:
            number = int(port) if port else (8883 if tls else 1883)
        except ValueError:
            number = -1
        if not host or not 0 < number < 65536:
            raise InputError(f"{address!r} is not HOST:PORT", field="broker")
        return cls(host.strip("[]"), number, **{**kwargs, "tls": bool(tls)})


def session_properties() -> Properties:
    """MQTT 5 CONNECT properties of a session the broker keeps while we are away."""
    props = Properties(PacketTypes.CONNECT)
    props.SessionExpiryInterval = SESSION_EXPIRY_S
    props.ReceiveMaximum = RECEIVE_MAXIMUM
    return props


def make_client(opts: BrokerOptions, client_id: str, *, manual_ack: bool = False) -> mqtt.Client:
    """A paho client (MQTT 5) for ``opts``, not yet connected; reconnects with backoff
    once started (``connect_async`` + ``loop_start``)."""
    client = mqtt.Client(callback_api_version=mqtt.CallbackAPIVersion.VERSION2, client_id=client_id,
                         protocol=mqtt.MQTTv5, manual_ack=manual_ack)
    if opts.username is not None:
        client.username_pw_set(opts.username, opts.password)
    if opts.tls:
        for name in ("cafile", "certfile", "keyfile"):
            path = getattr(opts, name)
            if path is not None and not Path(path).is_file():
                raise InputError("file not found", source=str(path), field=name)
        client.tls_set(ca_certs=str(opts.cafile) if opts.cafile else None,
                       certfile=str(opts.certfile) if opts.certfile else None,
                       keyfile=str(opts.keyfile) if opts.keyfile else None,
                       cert_reqs=ssl.CERT_NONE if opts.insecure else ssl.CERT_REQUIRED)
        client.tls_insecure_set(opts.insecure)
    client.reconnect_delay_set(*opts.reconnect_s)
    return client
