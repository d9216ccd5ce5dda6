"""Readers of a car's measured tables: CSV with the unit of every column in its header.

A vehicle TOML names these files (next to it); each is a plain table, comma, semicolon,
tab or whitespace separated, ``#`` comments and blank lines skipped, one header line. A
header cell is a quantity and its unit, written ``speed_kmh``, ``speed (km/h)`` or
``speed [km/h]``; a unitless quantity (``factor``, ``crr``, ``efficiency``, ``soc``) may
be written as a percentage (``efficiency_pct``, ``soc (%)``). Every value comes back in
SI (or the canonical unit named in :data:`KINDS`).

What is checked, each an :class:`~strategist.errors.InputError` naming the file and the
column (the CLI exits 2): a missing or unknown column, a quantity without a unit or in
a unit it cannot have, a value that is not a number or is NaN/inf, a value outside the
quantity's plausible range (the usual sign of a wrong unit: an efficiency of 92 written
as a fraction), an axis that does not increase strictly down the file, and (for the
array's grid) a grid with holes. Returns data only (:class:`VehicleTable`); the smooth
functions built from it live in :mod:`strategist.model.vehicle_tables`.
"""

from __future__ import annotations

import math
import re
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..errors import InputError
from . import detect_delimiter, read_text_file, split_fields, table_lines

__all__ = ["KINDS", "VehicleTable", "read_vehicle_table", "parse_vehicle_table"]

KMH = 1.0 / 3.6
# quantity -> {unit as written (normalised) -> factor to the canonical unit}; "" = no unit.
_FRACTION: dict[str, float | None] = {"": 1.0, "pct": 0.01, "percent": 0.01}
_SPEED = {"kmh": KMH, "kph": KMH, "ms": 1.0, "mps": 1.0, "mph": 0.44704, "rpm": None}
"""rpm: a wheel speed, converted with ``motor.wheel_radius_m`` by the vehicle loader."""
QUANTITIES: dict[str, tuple[str, dict[str, float | None], tuple[float, float]]] = {
    # name: (canonical column, units, plausible range in the canonical unit)
    "speed": ("speed_ms", _SPEED, (0.0, 100.0)),
    "force": ("force_n", {"n": 1.0, "kn": 1000.0}, (0.0, 5000.0)),
    "torque": ("torque_nm", {"nm": 1.0}, (0.0, 2000.0)),
    "efficiency": ("efficiency", _FRACTION, (1e-3, 1.0)),
    "crr": ("crr", _FRACTION, (0.0, 0.05)),
    "c0": ("c0", _FRACTION, (0.0, 0.05)),
    "c1": ("c1_s_per_m", {"per_kmh": 3.6, "s_per_m": 1.0, "per_ms": 1.0}, (0.0, 1e-3)),
    "pressure": ("pressure_pa", {"bar": 1e5, "kpa": 1e3, "psi": 6894.757, "pa": 1.0}, (5e4, 2e6)),
    "yaw": ("yaw_deg", {"deg": 1.0}, (-90.0, 90.0)),
    "cda": ("cda_m2", {"m2": 1.0}, (1e-3, 3.0)),
    "elevation": ("elevation_deg", {"deg": 1.0}, (-10.0, 90.0)),
    "rel_azimuth": ("rel_azimuth_deg", {"deg": 1.0}, (-360.0, 360.0)),
    "factor": ("factor", _FRACTION, (0.0, 1.5)),
    "soc": ("soc", _FRACTION, (0.0, 1.0)),
    "resistance_discharge": ("resistance_discharge_ohm", {"ohm": 1.0, "mohm": 1e-3}, (0.0, 50.0)),
    "resistance_charge": ("resistance_charge_ohm", {"ohm": 1.0, "mohm": 1e-3}, (0.0, 50.0)),
    "resistance": ("resistance_ohm", {"ohm": 1.0, "mohm": 1e-3}, (0.0, 50.0)),
    "ocv": ("ocv_v", {"v": 1.0}, (1.0, 2000.0)),
}


@dataclass(frozen=True)
class Kind:
    """A table's columns: ``axes`` (strictly increasing down the file, in order, unless
    ``grid``), ``required`` (every one), ``one_of`` (groups: exactly one of each),
    ``optional``; ``grid``: the first two axes form a full grid, the second varying
    fastest."""

    what: str
    axes: tuple[str, ...] = ()
    required: tuple[str, ...] = ()
    one_of: tuple[tuple[str, ...], ...] = ()
    optional: tuple[str, ...] = ()
    grid: bool = False
    any_of: tuple[str, ...] = ()
    """At least one of these (the battery's curves)."""

    @property
    def allowed(self) -> tuple[str, ...]:
        return self.axes + self.required + sum(self.one_of, ()) + self.optional + self.any_of


KINDS: dict[str, Kind] = {
    "array": Kind("the array's beam factor by sun elevation and azimuth relative to the heading",
                  axes=("elevation", "rel_azimuth"), required=("factor",), grid=True),
    "rolling": Kind("rolling resistance by speed", axes=("speed",), required=("crr",)),
    "tyres": Kind("rolling resistance c0 + c1 v by tyre pressure", axes=("pressure",), required=("c0", "c1")),
    "yaw": Kind("drag area by wind yaw angle", axes=("yaw",), required=("cda",)),
    "motor": Kind("motor and controller efficiency by force (or torque) and speed",
                  required=("speed", "efficiency"), one_of=(("force", "torque"),)),
    "regen": Kind("regenerative braking efficiency by speed", axes=("speed",), required=("efficiency",)),
    "battery": Kind("the pack's resistance and open-circuit voltage by state of charge", axes=("soc",),
                    any_of=("resistance_discharge", "resistance_charge", "resistance", "ocv")),
}


@dataclass(frozen=True)
class VehicleTable:
    """One table read: its columns in canonical units (see :data:`QUANTITIES`), the
    header as written for each (for messages) and the file."""

    kind: str
    source: str
    columns: dict[str, np.ndarray]
    header: dict[str, str]
    """canonical column -> the header cell as written."""


def _normalise_unit(unit: str) -> str:
    u = unit.strip().lower().replace(" ", "")
    for a, b in (("km/h", "kmh"), ("m/s", "ms"), ("%", "pct"), ("°", "deg"), ("degrees", "deg"), ("m²", "m2"),
                 ("m^2", "m2"), ("ω", "ohm"), ("mω", "mohm"), ("n·m", "nm"), ("n.m", "nm"), ("1/(kmh)", "per_kmh"),
                 ("/kmh", "per_kmh"), ("s/m", "s_per_m"), ("volts", "v"), ("ohms", "ohm")):
        u = u.replace(a, b)
    return u


def _split_header(cell: str) -> tuple[str, str]:
    """(quantity, unit) of a header cell: ``speed_kmh``, ``speed (km/h)``, ``speed [km/h]``."""
    text = cell.strip().lower()
    m = re.fullmatch(r"(.+?)\s*[\(\[](.*)[\)\]]", text)
    if m:
        return m.group(1).strip().replace(" ", "_"), _normalise_unit(m.group(2))
    text = text.replace(" ", "_")
    for q in sorted(QUANTITIES, key=len, reverse=True):  # the longest name first: resistance_charge
        if text == q:
            return q, ""
        if text.startswith(q + "_"):
            return q, _normalise_unit(text[len(q) + 1:])
    return text, ""


def _number(tok: str, decimal_comma: bool) -> float | None:
    try:
        return float(tok.replace(",", ".") if decimal_comma else tok)
    except ValueError:
        return None


def parse_vehicle_table(text: str, kind: str, source: str = "vehicle table") -> VehicleTable:
    """A table of a kind (a key of :data:`KINDS`) from its text; see the module doc."""
    spec = KINDS[kind]
    lines = table_lines(text)
    expected = f"{spec.what}: columns " + ", ".join(spec.allowed)
    if len(lines) < 2:
        raise InputError(f"needs a header and at least one row ({expected})", source=source)
    delim = detect_delimiter(lines[0][1])
    decimal_comma = delim == ";"
    cells = split_fields(lines[0][1], delim)
    seen: dict[str, int] = {}
    units: list[tuple[str, float | None, str]] = []
    for j, cell in enumerate(cells):
        q, unit = _split_header(cell)
        if q not in spec.allowed:
            raise InputError(f"unknown column (expected {expected})", source=source, field=cell)
        if q in seen:
            raise InputError(f"the quantity '{q}' is given twice (columns {seen[q] + 1} and {j + 1})", source=source,
                             field=cell)
        seen[q] = j
        canon, table, _ = QUANTITIES[q]
        if unit not in table:
            known = ", ".join(u or "(none: a fraction)" for u in table)
            what = "has no unit" if not unit else f"has unit '{unit}', which {q} cannot have"
            raise InputError(f"column {what} (write it as {q}_<unit> or '{q} (unit)', unit one of: {known})",
                             source=source, field=cell)
        units.append((q, table[unit], cell))
    missing = [q for q in spec.axes + spec.required if q not in seen]
    missing += ["/".join(g) for g in spec.one_of if sum(q in seen for q in g) != 1]
    if spec.any_of and not any(q in seen for q in spec.any_of):
        missing.append(" or ".join(spec.any_of))
    if missing:
        raise InputError(f"missing column {', '.join(missing)} (header: {', '.join(cells)}; expected {expected})",
                         source=source, field=missing[0])
    rows = []
    for lineno, line in lines[1:]:
        fields = split_fields(line, delim)
        if len(fields) != len(cells):
            raise InputError(f"line {lineno} has {len(fields)} fields, the header {len(cells)}", source=source)
        row = []
        for (_q, _, cell), tok in zip(units, fields):
            val = _number(tok, decimal_comma)
            if val is None:
                raise InputError(f"line {lineno}: {tok!r} is not a number", source=source, field=cell)
            if not math.isfinite(val):
                raise InputError(f"line {lineno}: {tok} (NaN or infinite values are not allowed)", source=source,
                                 field=cell)
            row.append(val)
        rows.append(row)
    data = np.array(rows, dtype=float)
    columns, header = {}, {}
    for j, (q, factor, cell) in enumerate(units):
        canon, _, (lo, hi) = QUANTITIES[q]
        col = data[:, j]
        if factor is None:  # a wheel speed in rpm: the vehicle loader converts it
            canon, lo, hi = "speed_rpm", 0.0, 20000.0
        else:
            col = col * factor
        bad = np.flatnonzero((col < lo) | (col > hi))
        if bad.size:
            i = int(bad[0])
            shown = data[i, j]
            hint = " (wrong units? a percentage is written with _pct)" if q in ("efficiency", "soc", "factor") \
                and shown > 1 else " (wrong units?)"
            raise InputError(f"line {lines[1 + i][0]}: {shown:g} is outside the plausible range of {q}"
                             f"{hint}", source=source, field=cell)
        columns[canon], header[canon] = col, cell
    _check_axes(spec, columns, header, units, lines, source)
    return VehicleTable(kind, source, columns, header)


def _check_axes(spec: Kind, columns, header, units, lines, source) -> None:
    canon = {q: QUANTITIES[q][0] if f is not None else "speed_rpm" for q, f, _ in units}
    if spec.grid:
        a, b = (canon[q] for q in spec.axes[:2])
        x, y = columns[a], columns[b]
        ux = np.unique(x)
        if np.any(np.diff(x) < 0):
            i = int(np.flatnonzero(np.diff(x) < 0)[0]) + 1
            raise InputError(f"must not decrease down the file (line {lines[1 + i][0]}: {x[i]:g} after {x[i - 1]:g}; "
                             f"write the grid row by row, {header[b]} fastest)", source=source, field=header[a])
        first = y[x == ux[0]]
        for v in ux:
            yy = y[x == v]
            if np.any(np.diff(yy) <= 0):
                raise InputError(f"must increase strictly within each {header[a]} (at {v:g})", source=source,
                                 field=header[b])
            if len(yy) != len(first) or not np.allclose(yy, first):
                raise InputError(f"the grid has holes: at {header[a]} {v:g} the {header[b]} values differ from "
                                 f"those at {ux[0]:g} (every {header[a]} needs the same {header[b]} values)",
                                 source=source, field=header[b])
        if len(ux) < 2 or len(first) < 2:
            raise InputError("a grid needs at least two values on each axis", source=source, field=header[a])
        return
    for q in spec.axes:
        col = columns[canon[q]]
        if len(col) < 2:
            raise InputError("needs at least two rows", source=source, field=header[canon[q]])
        step = np.diff(col)
        if np.any(step <= 0):
            i = int(np.flatnonzero(step <= 0)[0]) + 1
            raise InputError(f"must increase strictly down the file (line {lines[1 + i][0]}: {col[i]:g} after "
                             f"{col[i - 1]:g})", source=source, field=header[canon[q]])


def read_vehicle_table(path: str | Path, kind: str) -> VehicleTable:
    """Read a table file of a kind (see :func:`parse_vehicle_table`)."""
    text = read_text_file(path, f"a CSV table of {KINDS[kind].what}")
    return parse_vehicle_table(text, kind, source=str(path))
