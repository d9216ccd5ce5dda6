"""Study files: parsing, validation and expansion into cases (every combination of [vary]).

A study file (TOML)::

    mode = "plan"            # or "race": one closed-loop race per case
    [base]                   # options of `strategist plan` / `simulate`, by name
    step_km = 6.0
    event = "../events/bwsc-2025.toml"
    [vary]                   # every combination is one case
    "vehicle.battery.energy_j" = [1.08e7, 1.4e7]
    "event.start" = [2025-08-24T08:30:00, 2025-08-26T08:30:00]

Keys of [vary] are dotted paths into the event or vehicle TOML (``event.<field>``,
``vehicle.<table>.<field>``, list items by index: ``event.control_stops.2.duration_min``),
``weather.seed`` (race mode: the seed of the perturbed truth) or an option name (e.g.
``forecast``, ``truth``, ``step_km``; race mode's ``truth_member``: the member of an
ensemble ``forecast`` that is the truth while the loop plans on the ensemble, a
Monte-Carlo race study over the members). Values keep their TOML types. Everything is checked
here, before anything runs: every case's event and vehicle go through the pydantic
models, every file is read; a problem is an :class:`~strategist.errors.InputError` that
names the key (exit 2). Relative paths are relative to the study file.
"""

from __future__ import annotations

import copy
import datetime as dt
import hashlib
import itertools
import json
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from pydantic import ValidationError

from strategist.config import (
    EventConfig,
    PlannerSettings,
    VehicleConfig,
    default_config,
    format_validation_error,
    read_toml,
    resolve_vehicle_tables,
)
from strategist.controller.policy import SCHEDULE_CHOICES
from strategist.errors import InputError

__all__ = ["Study", "Case", "FileRef", "load_study", "parse_study", "MODES", "OPTIONS", "MAX_CASES"]

MODES = ("plan", "race")
MAX_CASES = 100_000
"""More combinations than this is a mistake in the study file, not a study."""

REPLAN_CHOICES = SCHEDULE_CHOICES

# option name -> (kind, modes it applies to); kinds: config and file (paths), number, int, choice
OPTIONS: dict[str, tuple[str, tuple[str, ...]]] = {
    "event": ("config", MODES),
    "vehicle": ("config", MODES),
    "route": ("file", MODES),
    "speed_limits": ("file", MODES),
    "stops": ("file", MODES),
    "forecast": ("file", MODES),
    "step_km": ("number", MODES),
    "nowcast_window_h": ("number", MODES),
    "nowcast_decay_h": ("number", MODES),
    "truth": ("file", ("race",)),
    "truth_member": ("int", ("race",)),
    "replan": ("choice", ("race",)),
    "seed": ("int", ("race",)),
    "driver_noise": ("number", ("race",)),
    "telemetry_hz": ("number", ("race",)),
}
"""The options of ``strategist plan`` / ``simulate`` a study may set, by their names."""

RACE_DEFAULTS = {"replan": "event", "seed": 0, "driver_noise": 0.0, "telemetry_hz": 1.0}
RACE_SETTINGS = ("step_km", "nowcast_window_h", "nowcast_decay_h")
"""The planner settings the closed loop takes; a plan study may set any PlannerSettings field."""


def _is_setting(name: str) -> bool:
    return name in PlannerSettings.model_fields
SEED_KEY = "weather.seed"


@dataclass(frozen=True)
class FileRef:
    """An input file by its content: what a worker on any machine needs to rebuild it."""

    name: str
    """The file's name (its suffix tells the route reader the format)."""
    sha256: str
    path: str
    """Where the client read it (for messages)."""


@dataclass(frozen=True)
class Case:
    """One plan or race of a study: its varied values and everything it runs on."""

    index: int
    case_id: str
    """Stable across runs of the same study (the hash of everything the result depends on)."""
    values: dict[str, Any]
    """Varied key -> value (TOML types)."""
    mode: str
    event: EventConfig
    vehicle: VehicleConfig
    settings: dict[str, Any]
    """PlannerSettings overrides (step_km, nowcast_*), validated."""
    files: dict[str, FileRef]
    """Option name (route, speed_limits, stops, forecast, truth) -> file; absent: the default."""
    race: dict[str, Any] = field(default_factory=dict)
    """Race mode: replan, seed, driver_noise, telemetry_hz."""
    event_source: str = "event"

    def label(self) -> str:
        return ", ".join(f"{k} = {_show(v)}" for k, v in self.values.items())


@dataclass
class Study:
    path: Path
    mode: str
    keys: tuple[str, ...]
    """The varied keys, in file order (one results column each)."""
    cases: list[Case]
    files: dict[str, Path]
    """sha256 -> path of every distinct input file the cases use."""

    @property
    def by_id(self) -> dict[str, Case]:
        return {c.case_id: c for c in self.cases}


# --------------------------------------------------------------------------- helpers
def _show(v: Any) -> str:
    if isinstance(v, (dt.datetime, dt.date, dt.time)):
        return v.isoformat()
    return repr(v) if isinstance(v, str) else str(v)


def _canonical(v: Any) -> Any:
    """A JSON-ready form that keeps the TOML type (a date is not its string)."""
    if isinstance(v, (dt.datetime, dt.date, dt.time)):
        return {type(v).__name__: v.isoformat()}
    if isinstance(v, dict):
        return {k: _canonical(x) for k, x in v.items()}
    if isinstance(v, (list, tuple)):
        return [_canonical(x) for x in v]
    if isinstance(v, FileRef):
        return {"file": v.name, "sha256": v.sha256}
    return v


def _digest(obj: Any) -> str:
    return hashlib.sha256(json.dumps(_canonical(obj), sort_keys=True, default=str).encode()).hexdigest()


def _is_number(v: Any) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(float(v))


def _type_name(v: Any) -> str:
    names = {bool: "a boolean", int: "an integer", float: "a number", str: "a string", list: "a list",
             dict: "a table", dt.datetime: "a date-time", dt.date: "a date", dt.time: "a time"}
    return names.get(type(v), type(v).__name__)


class _Context:
    """Reads each file once and says where a problem is."""

    def __init__(self, path: Path):
        self.path = path
        self.source = str(path)
        self.base_dir = path.resolve().parent
        self._files: dict[str, FileRef] = {}
        self._tomls: dict[str, dict] = {}
        self.files_by_sha: dict[str, Path] = {}

    def error(self, key: str, message: str) -> InputError:
        return InputError(message, source=self.source, field=key)

    def resolve(self, key: str, value: Any) -> Path:
        if not isinstance(value, str) or not value.strip():
            raise self.error(key, f"expected a file path (a string), got {_type_name(value)} {_show(value)}")
        p = Path(value).expanduser()
        p = p if p.is_absolute() else self.base_dir / p
        if not p.is_file():
            raise self.error(key, f"file not found: {p}" if not p.exists() else f"not a file: {p}")
        return p

    def file_ref(self, key: str, value: Any) -> FileRef:
        p = self.resolve(key, value)
        real = str(p.resolve())
        if real not in self._files:
            try:
                data = p.read_bytes()
            except OSError as exc:
                raise self.error(key, f"cannot read {p}: {exc.strerror or exc}") from None
            sha = hashlib.sha256(data).hexdigest()
            self._files[real] = FileRef(p.name, sha, str(p))
            self.files_by_sha[sha] = p
        return self._files[real]

    def toml(self, key: str, value: Any, kind: str) -> tuple[dict, str]:
        # kind: "event" or "vehicle" (a str here)
        p = default_config(kind) if value is None else self.resolve(key, value)  # type: ignore[arg-type]
        real = str(p.resolve())
        if real not in self._tomls:
            doc = read_toml(p)
            # A vehicle's tables (CSV next to its TOML) go in as data: a case's config is the car.
            self._tomls[real] = resolve_vehicle_tables(doc, p.resolve().parent) if kind == "vehicle" else doc
        return self._tomls[real], str(p)


# --------------------------------------------------------------------------- options
def _check_option(ctx: _Context, mode: str, name: str, value: Any, where: str) -> Any:
    """One option's value, checked (files as FileRef, configs as paths)."""
    if name not in OPTIONS:  # a PlannerSettings field: checked by the model, per case
        if mode == "race" and name not in RACE_SETTINGS:
            raise ctx.error(where, f"'{name}' applies to mode = \"plan\" only (the closed loop takes "
                                   f"{', '.join(RACE_SETTINGS)})")
        return value
    kind, modes = OPTIONS[name]
    if mode not in modes:
        raise ctx.error(where, f"'{name}' applies to mode = \"race\" only (this study's mode is \"{mode}\")")
    if kind == "config":
        ctx.toml(where, value, name)  # read now: a bad file stops the study before it runs
        return value
    if kind == "file":
        return ctx.file_ref(where, value)
    if kind == "number":
        if not _is_number(value):
            raise ctx.error(where, f"expected a number, got {_type_name(value)} {_show(value)}")
        if name == "telemetry_hz" and not 0 < value <= 100:
            raise ctx.error(where, f"telemetry_hz must be in (0, 100] Hz, got {value}")
        if name == "driver_noise" and not 0 <= value < 1:
            raise ctx.error(where, f"driver_noise must be in [0, 1) (a fraction of the plan), got {value}")
        return float(value)
    if kind == "int":
        if not isinstance(value, int) or isinstance(value, bool):
            raise ctx.error(where, f"expected an integer, got {_type_name(value)} {_show(value)}")
        if name == "truth_member" and value < 0:
            raise ctx.error(where, f"truth_member is a member's index (0 for the first), got {value}")
        return value
    if kind == "choice":
        if value not in REPLAN_CHOICES:
            raise ctx.error(where, f"expected one of {', '.join(REPLAN_CHOICES)}, got {_show(value)}")
        return value
    raise AssertionError(kind)


def _option_name(key: str) -> str | None:
    name = key.replace("-", "_")
    return name if name in OPTIONS or _is_setting(name) else None


def _known_keys_hint() -> str:
    return ("[vary] keys are event.<field>, vehicle.<table>.<field>, weather.seed (race mode) or an option: "
            + ", ".join(OPTIONS) + " or a planner setting (a PlannerSettings field)")


# --------------------------------------------------------------------------- configs
def _deep_set(data: dict, path: list[str], value: Any, key: str, ctx: _Context) -> None:
    node: Any = data
    for i, part in enumerate(path):
        last = i == len(path) - 1
        if isinstance(node, list):
            if not part.isdigit() or int(part) >= len(node):
                raise ctx.error(key, f"'{part}' is not an index of the list "
                                     f"'{'.'.join(path[:i]) or path[0]}' ({len(node)} items, from 0)")
            if last:
                node[int(part)] = value
            else:
                node = node[int(part)]
            continue
        if not isinstance(node, dict):
            raise ctx.error(key, f"'{'.'.join(path[:i])}' is {_type_name(node)}, not a table: it has no field '{part}'")
        if last:
            node[part] = value
        else:
            node = node.setdefault(part, {})


def _validated(ctx: _Context, model, kind: str, data: dict, source: str, keys: list[str], case_label: str):
    """The case's event or vehicle, or an InputError naming the varied key at fault."""
    try:
        return model.model_validate(data)
    except ValidationError as exc:
        loc, reason = format_validation_error(exc)[0]
        full = f"{kind}.{loc}"
        for key in keys:
            if key == full or key.startswith(full + ".") or full.startswith(key + "."):
                what = (f"unknown field '{loc}' in the {kind} (check the spelling; see configs/{kind}s/)"
                        if "unknown field" in reason else reason)
                raise ctx.error(key, f"{what} (case {case_label})") from None
        if keys and loc == "(top level)":
            raise ctx.error(keys[0], f"{reason} (case {case_label})") from None
        raise InputError(f"{reason}" + (f" (case {case_label})" if keys else ""), source=source, field=loc) from None


# --------------------------------------------------------------------------- parsing
def load_study(path: str | Path) -> Study:
    """Read, check and expand a study file (bad input: InputError naming the key)."""
    path = Path(path)
    return parse_study(read_toml(path), path)


def parse_study(doc: dict[str, Any], path: Path) -> Study:
    """A study from a parsed TOML document (``path``: its file, for relative paths and messages)."""
    ctx = _Context(path)
    mode, base_raw, vary = _top_level(ctx, doc)
    base = _parse_base(ctx, mode, base_raw)
    keys, lists, option_keys = _parse_vary(ctx, mode, vary, base)
    n = math.prod(len(v) for v in lists)
    if n > MAX_CASES:
        raise ctx.error("vary", f"{n} combinations: more than {MAX_CASES}; split the study")
    settings_seen: dict[str, dict] = {}
    cases = [_make_case(ctx, mode, index, dict(zip(keys, combo)), base, option_keys, settings_seen)
             for index, combo in enumerate(itertools.product(*lists))]
    ids = [c.case_id for c in cases]
    if len(set(ids)) != len(ids):  # two combinations that make the same event and vehicle
        dup = next(c for c in cases if ids.count(c.case_id) > 1)
        raise ctx.error(keys[0], f"two cases are the same plan ({dup.label()}): a varied value changes nothing")
    return Study(path, mode, tuple(keys), cases, dict(ctx.files_by_sha))


def _top_level(ctx: _Context, doc: dict[str, Any]) -> tuple[str, dict, dict]:
    """The study's mode, [base] and [vary] tables, checked for shape."""
    unknown = sorted(set(doc) - {"mode", "base", "vary"})
    if unknown:
        raise ctx.error(unknown[0], "unknown key (a study has mode, [base] and [vary])")
    mode = doc.get("mode", "plan")
    if mode not in MODES:
        raise ctx.error("mode", f"expected \"plan\" or \"race\", got {_show(mode)}")
    base_raw = doc.get("base", {})
    if not isinstance(base_raw, dict):
        raise ctx.error("base", f"expected a table [base], got {_type_name(base_raw)}")
    if "vary" not in doc:
        raise ctx.error("vary", "missing [vary] table: the keys to vary, each with a list of values "
                                "(e.g. \"vehicle.battery.energy_j\" = [1.08e7, 1.4e7])")
    vary = doc["vary"]
    if not isinstance(vary, dict):
        raise ctx.error("vary", f"expected a table [vary], got {_type_name(vary)}")
    if not vary:
        raise ctx.error("vary", "empty: give at least one key with a list of values")
    return mode, base_raw, vary


def _parse_base(ctx: _Context, mode: str, base_raw: dict) -> dict[str, Any]:
    """[base]: each option by its name, checked."""
    base: dict[str, Any] = {}
    for key, value in base_raw.items():
        name = "seed" if key == SEED_KEY else _option_name(key)
        if name is None:
            raise ctx.error(f"base.{key}", "unknown option (a [base] key is an option of `strategist plan` or "
                                           f"`simulate` by name: {', '.join(OPTIONS)}, or a planner setting)")
        base[name] = _check_option(ctx, mode, name, value, f"base.{key}")
    return base


def _parse_vary(ctx: _Context, mode: str, vary: dict, base: dict[str, Any]
                ) -> tuple[list[str], list[list[Any]], dict[str, str]]:
    """[vary]: its keys, each one's list of values (every value checked now, not when its
    case comes up), and the option each non-config key names."""
    keys = list(vary)
    lists: list[list[Any]] = []
    option_keys: dict[str, str] = {}
    for key in keys:
        values = vary[key]
        if not isinstance(values, list):
            raise ctx.error(key, f"expected a list of values (e.g. [1, 2]), got {_type_name(values)} {_show(values)}")
        if not values:
            raise ctx.error(key, "empty list: give at least one value")
        seen = set()
        for v in values:
            c = json.dumps(_canonical(v), sort_keys=True, default=str)
            if c in seen:
                raise ctx.error(key, f"value {_show(v)} is listed twice")
            seen.add(c)
        head = key.split(".", 1)[0]
        if key == SEED_KEY:
            if mode != "race":
                raise ctx.error(key, "weather.seed (the perturbed truth's seed) applies to mode = \"race\" only")
            name = "seed"
        elif head in ("event", "vehicle") and "." in key:
            if not all(key.split(".")[1:]):
                raise ctx.error(key, "empty part in the dotted path")
            lists.append(values)
            continue
        else:
            found = _option_name(key)
            if found is None:
                raise ctx.error(key, "unknown key; " + _known_keys_hint())
            name = found
        if name in base:
            raise ctx.error(key, "set in [base] as well as in [vary]: remove one")
        if name in option_keys.values():
            other = next(k for k, n in option_keys.items() if n == name)
            raise ctx.error(key, f"the same option as [vary] key '{other}'")
        option_keys[key] = name
        for v in values:
            _check_option(ctx, mode, name, v, key)
        lists.append(values)
    return keys, lists, option_keys


def _make_case(ctx: _Context, mode: str, index: int, values: dict[str, Any], base: dict[str, Any],
               option_keys: dict[str, str], settings_seen: dict[str, dict]) -> Case:
    """One combination of the varied ``values`` as a case: its event and vehicle (the
    dotted keys set in their TOML, validated), planner settings (validated once per
    distinct set, remembered in ``settings_seen``), files and race options."""
    label = "; ".join(f"{k} = {_show(v)}" for k, v in values.items())
    opts = dict(base)
    for key, name in option_keys.items():
        opts[name] = _check_option(ctx, mode, name, values[key], key)
    configs = {}
    for kind, model in (("event", EventConfig), ("vehicle", VehicleConfig)):
        kkeys = [k for k in values if k.startswith(f"{kind}.")]
        where = next((k for k, nm in option_keys.items() if nm == kind), f"base.{kind}")
        raw, source = ctx.toml(where, opts.get(kind), kind)
        data = copy.deepcopy(raw)
        for key in kkeys:
            _deep_set(data, key.split(".")[1:], copy.deepcopy(values[key]), key, ctx)
        configs[kind] = (_validated(ctx, model, kind, data, source, kkeys, label), source)
    settings = {name: value for name, value in opts.items() if _is_setting(name)}
    skey = json.dumps(settings, sort_keys=True)
    if skey not in settings_seen:
        try:
            PlannerSettings(**settings)
        except ValidationError as exc:
            loc, reason = format_validation_error(exc)[0]
            vary_key = next((k for k, nm in option_keys.items() if nm == loc), None)
            raise ctx.error(vary_key or f"base.{loc}", reason + (f" (case {label})" if vary_key else "")) from None
        settings_seen[skey] = settings
    files: dict[str, FileRef] = {name: opts[name] for name in ("route", "speed_limits", "stops", "forecast",
                                                               "truth") if name in opts}
    race = {name: opts.get(name, RACE_DEFAULTS[name]) for name in RACE_DEFAULTS} if mode == "race" else {}
    if "truth_member" in opts:  # (only where set: the other race cases keep their ids)
        where = next((k for k, nm in option_keys.items() if nm == "truth_member"), "base.truth_member")
        if "truth" in opts:
            raise ctx.error(where, "truth_member and truth both name the truth: give one")
        if "forecast" not in opts:
            raise ctx.error(where, "truth_member is a member of the forecast's ensemble: give forecast = an "
                                   "ensemble forecast file")
        race["truth_member"] = opts["truth_member"]
    event, event_source = configs["event"]
    vehicle, _ = configs["vehicle"]
    case_id = _digest({"mode": mode, "values": values, "event": event.model_dump(mode="json"),
                       "vehicle": vehicle.model_dump(mode="json"), "settings": settings, "files": files,
                       "race": race})[:16]
    return Case(index, case_id, values, mode, event, vehicle, settings, files, race, event_source)
