"""A plain table of ensemble members: Solcast's columns and a ``member`` column.

CSV, one row per member, site and period::

    member,latitude,longitude,period_end,period,ghi[,dni,dhi,air_temp,wind_speed_10m,wind_direction_10m]
    m01,-12.4634,130.8456,2025-08-24T00:30:00Z,PT30M,412
    ...

(``latitude``/``longitude`` may be left out for a single site given to the reader), or
the same as JSON, a Solcast multi-site object per member::

    {"members": [{"member": "m01", "sites": [{"latitude": .., "longitude": .., "forecasts": [records]}]}, ...]}

Each member is read as a Solcast forecast (:mod:`strategist.iotools.solcast`: its
columns, units and checks; an error names the member and the file's row), and the
members make one ensemble (:func:`strategist.iotools.ensemble_data.ensemble_data`).
"""

from __future__ import annotations

from ..errors import InputError
from .ensemble_data import ensemble_data
from .forecast_data import ForecastData
from .solcast import _squash, parse_solcast, parse_solcast_frame, read_csv_text

__all__ = ["looks_like_member_csv", "is_member_json", "parse_member_csv", "parse_member_json"]

MEMBER_COLUMN = "member"


def looks_like_member_csv(header_line: str) -> bool:
    """Whether a CSV header has a member column (and so is a table of members)."""
    return any(_squash(c) == MEMBER_COLUMN for c in header_line.split(","))


def is_member_json(obj) -> bool:
    return isinstance(obj, dict) and "members" in obj


def _named(exc: InputError, member: str) -> InputError:
    return InputError(f"member {member!r}: {exc.reason}", source=exc.source, field=exc.field)


def parse_member_csv(text: str, *, source: str = "forecast", latitude: float | None = None,
                     longitude: float | None = None) -> ForecastData:
    """A CSV table of members (see the module docstring)."""
    df = read_csv_text(text, source)
    col = next(c for c in df.columns if _squash(c) == MEMBER_COLUMN)
    names = df[col].str.strip()
    empty = names == ""
    if empty.any():
        raise InputError(f"row {int(empty.to_numpy().argmax()) + 2}: the member is empty", source=source,
                         field=MEMBER_COLUMN)
    members, order = [], list(dict.fromkeys(names))
    for name in order:
        rows = df[names == name].drop(columns=[col])
        try:
            members.append(parse_solcast_frame(rows, source=source, latitude=latitude, longitude=longitude))
        except InputError as exc:
            raise _named(exc, name) from None
    return ensemble_data(members, order, source=source, provider="member table")


def parse_member_json(obj: dict, *, source: str = "forecast", latitude: float | None = None,
                      longitude: float | None = None) -> ForecastData:
    """The JSON table of members (see the module docstring)."""
    items = obj.get("members")
    if not isinstance(items, list) or not items:
        raise InputError("'members' must be a non-empty list of {member, sites}", source=source, field="members")
    members, names = [], []
    for j, item in enumerate(items):
        if not isinstance(item, dict):
            raise InputError(f"members[{j}] is not an object", source=source, field="members")
        name = str(item.get("member", item.get("name", j)))
        body = {k: v for k, v in item.items() if k not in ("member", "name")}
        try:
            members.append(parse_solcast(body, source=source, latitude=latitude, longitude=longitude))
        except InputError as exc:
            raise _named(exc, name) from None
        names.append(name)
    return ensemble_data(members, names, source=source, provider="member table")
