"""Forecast uploads read off the request path, and bounded.

Reading a forecast is JSON, the provider's parser and the sun's geometry at every site
and step: 0.4-0.7 s of Python for a week of hours at 7 sites, 25 s for the 7 MB of six
years of hours that issue 26 sent. In the API's process that stalls every request, so the
service reads uploads in a worker process (:class:`ForecastReader`), in two steps:

1. :meth:`check` (answered before the upload is): the body as UTF-8 JSON, within the
   upload's schema (:mod:`service.forecast_schema`: at most 2000 steps a series), parsed
   by the provider's reader (each error naming its field), and the flight log's record
   of it, encoded there;
2. :meth:`weather`: the planner's weather of it (the sun's geometry), which the re-plan
   worker waits for before the next solve.

The API process gets the sites (to check they are near the route), the encoded record
and, later, the weather: none of the body's parsing or serialising holds its GIL.
"""

from __future__ import annotations

import datetime as dt
import json
from dataclasses import dataclass
from typing import Any

from strategist.errors import StrategistError
from telemetry import ForecastMessage

from .body import parse_json
from .errors import BadRecord
from .forecast_schema import FORECAST_SCHEMA, MAX_SITES
from .worker import WorkerProcess

__all__ = ["ForecastReader", "CheckedForecast", "READ_DEADLINE_S", "check_upload", "forecast_weather", "body_bytes"]

READ_DEADLINE_S = 20.0
"""A forecast read (either step) that takes longer is refused (422) and its reader restarted."""


@dataclass
class CheckedForecast:
    provider: str
    sites: list[tuple[float, float]]
    """(latitude, longitude) of each site."""
    data: Any
    """The parsed ForecastData (for the weather step)."""
    record: bytes
    """The flight log's /forecast message, encoded (ForecastMessage JSON)."""


_BRANCHES = FORECAST_SCHEMA["anyOf"]  # Solcast site, Solcast sites, Open-Meteo location, Open-Meteo list, members


def _schema_errors(body: Any) -> list[tuple[list, str]]:
    """Where the body breaks the upload's schema, each place named: checked against the
    alternative its shape is (a refusal of them all would name none)."""
    import jsonschema_rs

    if isinstance(body, list):
        schema = _BRANCHES[3]
    elif "members" in body:
        schema = _BRANCHES[4]
    elif "sites" in body:
        schema = _BRANCHES[1]
    elif "hourly" in body or "minutely_15" in body:
        schema = _BRANCHES[2]
    elif "forecasts" in body or "estimated_actuals" in body:
        schema = _BRANCHES[0]
    else:
        schema = FORECAST_SCHEMA
    out = []
    for e in jsonschema_rs.validator_for(schema).iter_errors(body):
        where = list(e.instance_path)
        out.append((["body", *where], f"{'.'.join(map(str, where)) or 'body'}: {e.message[:300]}"))
        if len(out) >= 10:
            break
    return out


def check_upload(raw: bytes, forecast_id: str, received_at: dt.datetime, scenario: str = "p50") -> CheckedForecast:
    """Step 1 of reading an upload (raises BadRecord naming the field)."""
    from strategist.iotools.forecast_files import load_forecast_data

    body = parse_json(raw)
    if not isinstance(body, (dict, list)):
        # load_forecast_data would take a string for a file name: never from the network.
        raise BadRecord([(["body"], "body: a forecast is a JSON object (Solcast, one Open-Meteo location) "
                                    "or a list (Open-Meteo locations, Solcast periods)")])
    errors = _schema_errors(body)
    if errors:
        raise BadRecord(errors)
    try:
        data = load_forecast_data(body)
    except StrategistError as exc:
        field = getattr(exc, "field", None)
        raise BadRecord([(["body"] + ([field] if field else []), str(exc))]) from None
    except (ValueError, TypeError, KeyError, IndexError, OverflowError, AttributeError) as exc:
        # A reader that should have named the field but did not: still the sender's bad
        # input, never a 500.
        raise BadRecord([(["body"], f"body: not a forecast this service can read ({type(exc).__name__}: "
                                    f"{str(exc)[:200]})")]) from None
    if len(data.sites) > MAX_SITES:
        raise BadRecord([(["body"], f"body: {len(data.sites)} sites, more than {MAX_SITES}")])
    if scenario != "p50":
        need = "ghi10" if scenario == "p10" else "ghi90"
        missing = [s for s in data.sites if getattr(s, need, None) is None]
        if missing:
            raise BadRecord([(["body", need], f"{need}: the service plans on the {scenario} sun, and "
                                              f"{missing[0].label} has no {need}")])
    provider = getattr(data, "provider", "forecast")
    record = ForecastMessage(forecast_id=forecast_id, received_at=received_at, format=provider, body=body,
                             sites=len(data.sites)).model_dump_json().encode()
    return CheckedForecast(provider, [(s.latitude, s.longitude) for s in data.sites], data, record)


def forecast_weather(data: Any, scenario: str = "p50"):
    """Step 2: the planner's weather of checked forecast data."""
    from strategist.model.forecast import ForecastWeather

    return ForecastWeather(data, scenario=scenario)


class _Reader:
    """The child's side (errors go back as values: a BadRecord's fields are its answer)."""

    def __init__(self) -> None:
        # Imported as the child starts, not at the first upload: a cold import of the
        # readers (pandas, pvlib, the schema validator) took 2.5 s on a loaded machine,
        # more than a forecast POST may take.
        import jsonschema_rs  # noqa: F401

        import strategist.iotools.forecast_files  # noqa: F401
        import strategist.model.forecast  # noqa: F401

    def check(self, raw: bytes, forecast_id: str, received_at: dt.datetime, scenario: str):
        try:
            return check_upload(raw, forecast_id, received_at, scenario)
        except BadRecord as exc:
            return exc.errors

    def weather(self, data: Any, scenario: str):
        return forecast_weather(data, scenario)


class ForecastReader:
    """Reads uploads in a worker process (``process=True``, the service) or in the
    caller's thread (the library's closed loop, where nothing waits on an API)."""

    def __init__(self, scenario: str = "p50", *, process: bool = True):
        self.scenario = scenario
        self.worker = WorkerProcess("forecast-reader", _Reader) if process else None

    def start(self) -> None:
        """Start the reader's process and wait for its readers' imports (seconds on a loaded
        machine): the service's first forecast upload then answers at once."""
        if self.worker is not None:
            self.worker.wait_ready()

    def close(self) -> None:
        if self.worker is not None:
            self.worker.close()

    def _call(self, method: str, *args):
        from .worker import WorkerFailed

        assert self.worker is not None  # (the callers read in-process without one)
        try:
            return self.worker.call(method, *args, deadline_s=READ_DEADLINE_S)
        except WorkerFailed as exc:
            raise BadRecord([(["body"], f"body: the forecast could not be read ({exc}): too large?")]) from None

    def check(self, raw: bytes, forecast_id: str, received_at: dt.datetime) -> CheckedForecast:
        """Step 1 (BadRecord naming the field if the forecast is bad)."""
        if self.worker is None:
            return check_upload(raw, forecast_id, received_at, self.scenario)
        out = self._call("check", raw, forecast_id, received_at, self.scenario)
        if isinstance(out, list):
            raise BadRecord(out)
        return out

    def weather(self, checked: CheckedForecast):
        """Step 2 (BadRecord if it fails)."""
        if self.worker is None:
            return forecast_weather(checked.data, self.scenario)
        return self._call("weather", checked.data, self.scenario)


def body_bytes(body: Any) -> bytes:
    """A forecast given as a parsed object (a start-up file), as the bytes of an upload."""
    return json.dumps(body).encode()
