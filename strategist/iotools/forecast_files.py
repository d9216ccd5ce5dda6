"""Forecast files: which format a forecast is in, and its reading into :class:`ForecastData`.

Solcast JSON (``forecasts``, ``estimated_actuals`` or ``sites``), Solcast CSV and
Open-Meteo JSON, and the ensembles: Open-Meteo Ensemble JSON (``*_memberNN`` keys) and a
table of members (CSV with a ``member`` column, or JSON ``{"members": [...]}``), from a
path, text or an already-parsed request body.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

from ..errors import InputError
from . import read_text_file
from .forecast_data import ForecastData
from .member_table import is_member_json, looks_like_member_csv, parse_member_csv, parse_member_json
from .openmeteo import parse_openmeteo
from .openmeteo_ensemble import is_openmeteo_ensemble, parse_openmeteo_ensemble
from .solcast import looks_like_solcast_csv, parse_solcast, parse_solcast_csv

__all__ = ["detect_format", "forecast_body", "load_forecast_data", "read_solcast", "read_openmeteo"]


def detect_format(obj) -> str:
    """'solcast', 'solcast-csv', 'open-meteo', 'open-meteo-ensemble', 'member-table',
    'member-csv' or 'unknown', from a parsed JSON object or CSV text."""
    if isinstance(obj, str):
        head = next((ln for ln in obj.splitlines() if ln.strip() and not ln.lstrip().startswith("#")), "")
        if not looks_like_solcast_csv(head):
            return "unknown"
        return "member-csv" if looks_like_member_csv(head) else "solcast-csv"
    if is_member_json(obj):
        return "member-table"
    if is_openmeteo_ensemble(obj):
        return "open-meteo-ensemble"
    if isinstance(obj, dict):
        if "sites" in obj or "forecasts" in obj or "estimated_actuals" in obj:
            return "solcast"
        if "hourly" in obj or "minutely_15" in obj or ("error" in obj and "reason" in obj):
            return "open-meteo"
        return "unknown"
    if isinstance(obj, list) and obj and all(isinstance(x, dict) for x in obj):
        if all("hourly" in x or "minutely_15" in x or ("error" in x and "reason" in x) for x in obj):
            return "open-meteo"
        if all("period_end" in x for x in obj):
            return "solcast"
    return "unknown"


def _load(source) -> tuple[Any, str]:
    """The parsed content (JSON object or CSV text) and a name for messages."""
    if isinstance(source, bytes):
        source = source.decode("utf-8", errors="replace")
    if isinstance(source, str) and (source.lstrip()[:1] in ("{", "[") or "\n" in source):
        text, name = source, "forecast"
    elif isinstance(source, (str, Path)):
        name = str(source)
        text = read_text_file(source, "a Solcast or Open-Meteo forecast (JSON or CSV)")
    else:
        return source, "forecast"
    stripped = text.lstrip()
    if stripped[:1] in ("{", "["):
        try:
            return json.loads(stripped), name
        except json.JSONDecodeError as exc:
            raise InputError(f"not valid JSON: {exc.msg} at line {exc.lineno} column {exc.colno}",
                             source=name) from None
    return text, name


def forecast_body(source) -> Any:
    """A forecast file's content as the service receives it: the parsed JSON object, or
    the text of a CSV (an InputError naming the file if it cannot be read)."""
    return _load(source)[0]


def load_forecast_data(source, *, latitude: float | None = None, longitude: float | None = None,
                       source_name: str | None = None) -> ForecastData:
    """Parse a forecast into :class:`ForecastData`, detecting the format from the content.

    ``source`` is a file path, JSON or CSV text, an already-parsed JSON object (dict or
    list, as an HTTP request body), or ForecastData. ``latitude``/``longitude`` place a
    single-site Solcast response, which carries no location of its own.
    """
    if isinstance(source, ForecastData):
        return source
    obj, name = _load(source)
    name = source_name or name
    fmt = detect_format(obj)
    if fmt == "solcast":
        return parse_solcast(obj, source=name, latitude=latitude, longitude=longitude)
    if fmt == "solcast-csv":
        return parse_solcast_csv(obj, source=name, latitude=latitude, longitude=longitude)
    if fmt == "open-meteo":
        return parse_openmeteo(obj, source=name)
    if fmt == "open-meteo-ensemble":
        return parse_openmeteo_ensemble(obj, source=name)
    if fmt == "member-table":
        return parse_member_json(obj, source=name, latitude=latitude, longitude=longitude)
    if fmt == "member-csv":
        return parse_member_csv(obj, source=name, latitude=latitude, longitude=longitude)
    what = type(obj).__name__
    if isinstance(obj, dict):
        what = "a JSON object with keys " + ", ".join(repr(k) for k in list(obj)[:8])
    elif isinstance(obj, str):
        what = "text that is neither JSON nor a CSV with a period_end column"
    raise InputError(f"unknown forecast format ({what}); expected Solcast JSON ('forecasts', 'estimated_actuals' "
                     "or 'sites'), Solcast CSV (period_end, period, ghi, ...), Open-Meteo JSON ('hourly' or "
                     "'minutely_15', or a list of such responses; an Ensemble API response with *_memberNN keys) "
                     "or a table of members (CSV with a member column, or {\"members\": [...]})", source=name)


def read_solcast(path, *, latitude: float | None = None, longitude: float | None = None) -> ForecastData:
    """A Solcast JSON or CSV file (detected from the content)."""
    data = load_forecast_data(path, latitude=latitude, longitude=longitude)
    if data.provider != "Solcast":
        raise InputError(f"not a Solcast file (it reads as {data.provider})", source=str(path))
    return data


def read_openmeteo(path) -> ForecastData:
    """An Open-Meteo JSON file."""
    data = load_forecast_data(path)
    if data.provider != "Open-Meteo":
        raise InputError(f"not an Open-Meteo file (it reads as {data.provider})", source=str(path))
    return data
