"""Open-Meteo Ensemble API JSON: every member of one or several models, at one location
or several (a list of responses).

A response (``/v1/ensemble?latitude=..&longitude=..&hourly=shortwave_radiation,...&models=icon_seamless``)
is an Open-Meteo forecast response (:mod:`strategist.iotools.openmeteo`) whose blocks
carry each variable once per member: the control run under the variable's own name,
the perturbed members with ``_memberNN`` after it, and, when several models are asked
for, the model's name after that::

    "hourly": {"time": [...], "shortwave_radiation": [...], "shortwave_radiation_member01": [...], ...}
    "hourly": {"shortwave_radiation_icon_seamless": [...], "shortwave_radiation_member01_icon_seamless": [...],
               "shortwave_radiation_gfs025": [...], "shortwave_radiation_member01_gfs025": [...], ...}

Each (model, member) is read as an Open-Meteo location of its own (the same units,
times and checks; an error names the member's own key, e.g.
``hourly.shortwave_radiation_member07``), and the members make one ensemble
(:func:`strategist.iotools.ensemble_data.ensemble_data`). Ensemble models often give
shortwave radiation alone: the weather then splits it by a decomposition model.
"""

from __future__ import annotations

import re

from ..errors import InputError
from .ensemble_data import ensemble_data
from .forecast_data import ForecastData
from .openmeteo import BLOCKS, VARIABLE_MAP, parse_openmeteo_location

__all__ = ["is_openmeteo_ensemble", "member_keys", "parse_openmeteo_ensemble"]

_NAMES = tuple(sorted({n for names, _ in VARIABLE_MAP.values() for n in names}, key=len, reverse=True))
"""Open-Meteo's names of the variables used, longest first (``direct_radiation`` is not
read inside ``direct_normal_irradiance``)."""
_TAIL = re.compile(r"^(?:_member(?P<member>\d+))?(?:_(?P<model>[a-z][a-z0-9_]*))?$")
_NOT_MODELS = ("instant",)
"""Suffixes of other variables, not models (``shortwave_radiation_instant``)."""


def _split_key(key: str) -> tuple[str, str, int] | None:
    """(variable, model, member) of a block key such as ``shortwave_radiation_member07_gfs025``
    (model '' for a single model's response; member 0 the control run); None: not a
    variable used."""
    for name in _NAMES:
        if key == name or key.startswith(name + "_"):
            m = _TAIL.match(key[len(name):])
            if m is None or (m["model"] or "").startswith(_NOT_MODELS):
                return None
            return name, m["model"] or "", int(m["member"] or 0)
    return None


def member_keys(block: dict) -> dict[tuple[str, int], dict[str, str]]:
    """For each (model, member) of a block, its variables' keys: ``{Open-Meteo name: key}``."""
    out: dict[tuple[str, int], dict[str, str]] = {}
    for key in block:
        parts = _split_key(key)
        if parts is not None:
            name, model, member = parts
            out.setdefault((model, member), {})[name] = key
    return out


def is_openmeteo_ensemble(obj) -> bool:
    """Whether a parsed JSON object (a response, or a list of them) has members."""
    locs = obj if isinstance(obj, list) else [obj]
    return any(isinstance(loc, dict) and isinstance(loc.get(b), dict) and any(
        m > 0 for _, m in member_keys(loc[b])) for loc in locs for b in BLOCKS)


def _member_name(model: str, member: int) -> str:
    who = f"member {member:02d}" + (" (control)" if member == 0 else "")
    return f"{model} {who}" if model else who


def _member_location(loc: dict, keys: dict[str, dict[str, str]]) -> dict:
    """One member's response: ``loc`` with each block's member keys under the variables' names."""
    out = {k: v for k, v in loc.items() if k not in BLOCKS and not k.endswith("_units")}
    for block, names in keys.items():
        obj, units = loc[block], loc.get(f"{block}_units") or {}
        out[block] = {"time": obj.get("time"), **{name: obj[key] for name, key in names.items()}}
        if isinstance(units, dict):
            out[f"{block}_units"] = {"time": units.get("time"),
                                     **{name: units.get(key, units.get(name)) for name, key in names.items()}}
    return out


def _renamed(exc: InputError, names: dict[str, dict[str, str]], member: str) -> InputError:
    """The error of a member's location, naming the member and its own keys."""
    field, reason = exc.field or "", exc.reason
    for block, keys in names.items():
        for name, key in sorted(keys.items(), key=lambda kv: -len(kv[0])):
            if field in (f"{block}.{name}", f"{block}_units.{name}"):
                field = field.replace(name, key)
                reason = reason.replace(f"{block}.{name}", f"{block}.{key}")
    return InputError(f"{member}: {reason}", source=exc.source, field=field or None)


def parse_openmeteo_ensemble(obj, *, source: str = "forecast") -> ForecastData:
    """Open-Meteo Ensemble JSON (already parsed): a response, or a list of them, one per
    location; every location must carry the same members."""
    locs = obj if isinstance(obj, list) else [obj]
    per_member: dict[tuple[str, int], list] = {}
    for i, loc in enumerate(locs):
        where = "the response" if len(locs) == 1 else f"location {i}"
        if not isinstance(loc, dict):
            raise InputError(f"{where} is not a JSON object", source=source)
        if loc.get("error"):
            raise InputError(f"{where} is an Open-Meteo error: {loc.get('reason', 'no reason given')}",
                             source=source, field="error")
        by_block = {b: member_keys(loc[b]) for b in BLOCKS if isinstance(loc.get(b), dict)}
        found = sorted({mm for keys in by_block.values() for mm in keys})
        if i and found != sorted(per_member):
            missing = sorted(set(per_member) ^ set(found))[0]
            raise InputError(f"{where} has other members than location 0 (e.g. {_member_name(*missing)!r}); every "
                             "location must carry the same members", source=source, field="hourly")
        for model, member in found:
            keys = {b: k[(model, member)] for b, k in by_block.items() if (model, member) in k}
            name = _member_name(model, member)
            try:
                site = parse_openmeteo_location(_member_location(loc, keys), source=source,
                                                index=None if len(locs) == 1 else i)
            except InputError as exc:
                raise _renamed(exc, keys, name) from None
            per_member.setdefault((model, member), []).append(site)
    if not per_member:
        raise InputError("no ensemble members found (keys such as 'shortwave_radiation_member01')", source=source,
                         field="hourly")
    order = sorted(per_member)
    members = [ForecastData(tuple(per_member[k]), source=source, provider="Open-Meteo") for k in order]
    return ensemble_data(members, [_member_name(*k) for k in order], source=source,
                         provider="Open-Meteo ensemble")
