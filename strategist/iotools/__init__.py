"""Readers of outside formats (routes, forecasts), one module per format.

Each reader returns data (arrays and metadata; forecasts as the neutral
:class:`~strategist.iotools.forecast_data.ForecastData`), from which the core builds its
own types (:func:`strategist.model.route.load_route`, :class:`strategist.model.forecast.ForecastWeather`),
so no reader imports the core; a bad file is an :class:`~strategist.errors.InputError`
naming the file, the row or field, and what was expected.
"""

import csv
import io
from pathlib import Path

from ..errors import InputError


def read_text_file(path: str | Path, expected: str) -> str:
    """A text file's content, or an InputError naming the file and saying what was
    ``expected`` (e.g. "a CSV of lat, lon, name")."""
    path = Path(path)
    try:
        return path.read_text(encoding="utf-8-sig")
    except FileNotFoundError:
        raise InputError("file not found", source=str(path)) from None
    except IsADirectoryError:
        raise InputError(f"is a directory, expected {expected}", source=str(path)) from None
    except UnicodeDecodeError:
        raise InputError(f"not a text file (expected {expected})", source=str(path)) from None


# -------------------------------------------------------------- the one table sniffer
def table_lines(text: str) -> list[tuple[int, str]]:
    """The lines of a text table that hold data or a header: (line number from 1, line),
    blank lines and ``#`` comments left out."""
    return [(i + 1, ln) for i, ln in enumerate(text.splitlines()) if ln.strip() and not ln.lstrip().startswith("#")]


def detect_delimiter(line: str) -> str | None:
    """The field separator of a table from one of its lines: a tab, a semicolon or a
    comma (in that order, so ``1,5;2,5`` is semicolons with decimal commas), else None
    (fields separated by whitespace)."""
    return next((d for d in ("\t", ";", ",") if d in line), None)


def split_fields(line: str, delimiter: str | None) -> list[str]:
    """One line's fields, stripped: by the delimiter with CSV quoting, or by whitespace."""
    if delimiter is None:
        return line.split()
    return [p.strip() for p in next(csv.reader(io.StringIO(line), delimiter=delimiter, skipinitialspace=True))]
