"""The schema of a forecast upload, as far as JSON Schema can say it.

The OpenAPI document states it and the service checks each upload against it before the
provider's reader sees the body (:mod:`service.forecast_reader`): a forecast outside it
is a 422 naming the place, one inside it is read, and what no schema can say is still
refused naming the field (series of unequal lengths, unsorted or uneven times, no site
within 100 km of the route).
"""

from __future__ import annotations

__all__ = ["FORECAST_SCHEMA", "MAX_STEPS", "MAX_SITES", "MAX_MEMBERS"]

MAX_STEPS = 2000
"""Items an array of a forecast may hold: time steps of one series (20 days of hours, 16 of
15 minutes), Solcast periods."""
MAX_SITES = 200
"""Sites (Solcast sites, Open-Meteo locations) a forecast may have."""
MAX_MEMBERS = 200
"""Members a table of ensemble members may have."""

_LAT = {"type": "number", "minimum": -90, "maximum": 90}
_LON = {"type": "number", "minimum": -180, "maximum": 180}
_IRRADIANCE = {"type": "number", "minimum": 0, "maximum": 1500}
_FORECAST_TIME = {"type": "string",  # a real month, day and hour (a schema-valid time the reader can take)
                  "pattern": r"^(19[7-9][0-9]|20[0-9][0-9])-(0[1-9]|1[0-2])-(0[1-9]|[12][0-9]|3[01])"
                             r"T([01][0-9]|2[0-3]):[0-5][0-9]"}
_SOLCAST_PERIOD = {
    "type": "object", "required": ["period_end", "period", "ghi"],
    "anyOf": [{"required": ["dni"]}, {"required": ["dhi"]}],
    "properties": {"period_end": {**_FORECAST_TIME, "description": "ISO 8601, UTC (e.g. 2025-08-24T00:30:00.0000000Z)"},
                   "period": {"type": "string", "pattern": "^PT[1-9][0-9]?M$"},
                   **{k: _IRRADIANCE for k in ("ghi", "dni", "dhi", "ghi10", "ghi90", "dni10", "dni90")},
                   "air_temp": {"type": "number", "minimum": -60, "maximum": 60},
                   "wind_speed_10m": {"type": "number", "minimum": 0, "maximum": 80},
                   "wind_direction_10m": {"type": "number", "minimum": 0, "maximum": 360}}}
_PERIODS = {"type": "array", "minItems": 1, "maxItems": MAX_STEPS, "items": _SOLCAST_PERIOD}
_SOLCAST_SITE = {"type": "object", "required": ["latitude", "longitude"],
                 "anyOf": [{"required": ["forecasts"]}, {"required": ["estimated_actuals"]}],
                 "properties": {"latitude": _LAT, "longitude": _LON, "name": {"type": "string"},
                                "forecasts": _PERIODS, "estimated_actuals": _PERIODS}}
_SERIES = {"type": "array", "minItems": 1, "maxItems": MAX_STEPS, "items": {"type": ["number", "null"]}}
# Shortwave alone is read (split into beam and diffuse by a decomposition model): what
# ensemble models publish; an ensemble's members are further ``<variable>_memberNN`` series.
_BLOCK = {"type": "object", "required": ["time", "shortwave_radiation"],
          "properties": {"time": {"type": "array", "minItems": 1, "maxItems": MAX_STEPS,
                                  "items": {**_FORECAST_TIME,
                                            "description": "ISO 8601 local time (utc_offset_seconds)"}},
                         **{k: _SERIES for k in ("shortwave_radiation", "direct_normal_irradiance", "diffuse_radiation",
                                                 "direct_radiation", "temperature_2m", "wind_speed_10m",
                                                 "wind_direction_10m")}}}
_OPEN_METEO = {"type": "object", "required": ["latitude", "longitude"],
               "anyOf": [{"required": ["hourly"]}, {"required": ["minutely_15"]}],
               "properties": {"latitude": _LAT, "longitude": _LON, "utc_offset_seconds": {"type": "integer"},
                              "timezone": {"type": "string"}, "hourly": _BLOCK, "minutely_15": _BLOCK}}
FORECAST_SCHEMA: dict = {
    "description": f"A Solcast- or Open-Meteo-shaped forecast, an Open-Meteo Ensemble response or a table of "
                   f"members (format detected from the content); every array at most {MAX_STEPS} items (20 days of "
                   f"hours), at most {MAX_SITES} sites, within max_body_bytes",
    "anyOf": [
        {**_SOLCAST_SITE, "title": "Solcast, one site"},
        {"type": "object", "required": ["sites"], "title": "Solcast, several sites",
         "properties": {"sites": {"type": "array", "minItems": 1, "maxItems": MAX_SITES, "items": _SOLCAST_SITE}}},
        {**_OPEN_METEO, "title": "Open-Meteo, one location"},
        {"type": "array", "minItems": 1, "maxItems": MAX_SITES, "items": _OPEN_METEO, "title": "Open-Meteo locations"},
        {"type": "object", "required": ["members"], "title": "A table of ensemble members (Solcast-shaped each)",
         "properties": {"members": {"type": "array", "minItems": 1, "maxItems": MAX_MEMBERS, "items": {
             "type": "object", "anyOf": [{"required": ["sites"]}, {"required": ["forecasts"]}],
             "properties": {"member": {"type": ["string", "integer"]}, "name": {"type": ["string", "integer"]},
                            "sites": {"type": "array", "minItems": 1, "maxItems": MAX_SITES, "items": _SOLCAST_SITE},
                            "forecasts": _PERIODS}}}}},
    ]}
"""The forecast upload's schema (POST /v1/forecast): the OpenAPI document's, and what the
service checks an upload against before its reader sees it, so the two never disagree."""

