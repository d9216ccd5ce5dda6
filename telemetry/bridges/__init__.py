"""Bridges from the team's own data flows to the service: the car's CAN bus (a DBC and a
map) and the team's MQTT broker. One module per job: ``mapping`` (the map TOML),
``records`` (signals to records), ``canbus`` (frames to signals), ``canlog`` (frames from
logs and buses), ``broker`` (the MQTT connection), ``mqtt_in`` (messages to records),
``sink`` (records to the service). Docs: docs/CAN.md, docs/MQTT.md."""

from .mapping import BridgeMap, Source, parse_map, read_map
from .records import RecordAssembler, Tally
from .sink import Delivery, HttpSink, JsonLinesSink, Refused, Unavailable, dumps_counts

__all__ = ["BridgeMap", "Source", "parse_map", "read_map", "RecordAssembler", "Tally", "Delivery", "HttpSink",
           "JsonLinesSink", "Refused", "Unavailable", "dumps_counts"]
