"""The display configs read what the service writes: every message path of the Foxglove
layout names a channel of the flight log and fields its schema has (a renamed field
breaks this test, not a team's layout on race day). The Grafana dashboard's queries are
checked against a running service's /metrics in tests/test_bridges_service.py."""

from __future__ import annotations

import dataclasses
import json
import re
import types
import typing
from pathlib import Path

from strategist.plan import Plan
from telemetry.schemas import TOPICS

LAYOUT = Path(__file__).resolve().parents[1] / "configs" / "foxglove" / "strategist-flight-log.json"


def _paths(node) -> list[str]:
    if isinstance(node, dict):
        return [p for v in node.values() for p in _paths(v)]
    if isinstance(node, list):
        return [p for v in node for p in _paths(v)]
    return [node] if isinstance(node, str) and node.startswith("/") else []


def _inner(tp):
    """The class inside Optional[...] and list[...]; a dict[...] is a dict."""
    origin = typing.get_origin(tp)
    if origin in (typing.Union, types.UnionType, list):
        return _inner(next(a for a in typing.get_args(tp) if a is not type(None)))
    return dict if origin is dict else tp


def _resolve(topic: str, fields: list[str]) -> None:
    model = TOPICS[topic][1]
    for name in fields:
        if model is dict or model is typing.Any:  # PlanRecord.plan: the plan's JSON, typed by Plan
            model = Plan
        if dataclasses.is_dataclass(model):
            hints = typing.get_type_hints(model)
        else:
            hints = {k: f.annotation for k, f in model.model_fields.items()}
        assert name in hints, f"{topic}: {model.__name__} has no field {name!r}"
        model = _inner(hints[name])


def test_foxglove_layout_paths_exist():
    layout = json.loads(LAYOUT.read_text())
    paths = [p for p in _paths(layout["configById"]) if p.count("/") == 1]
    assert len(paths) >= 10
    for p in paths:
        m = re.fullmatch(r"(/\w+)(\{[^}]*\})?((?:\.\w+(?:\[:\])?)*)", p)
        assert m, p
        topic, fields = m.group(1), [f.removesuffix("[:]") for f in m.group(3).split(".")[1:]]
        assert topic in TOPICS, f"{p}: the flight log has no channel {topic}"
        _resolve(topic, fields)
    # Every panel the layout tree places is configured, and every configured one is placed.
    placed = set(re.findall(r'"(\w+![\w-]+)"', json.dumps(layout["layout"])))
    assert placed == set(layout["configById"])
