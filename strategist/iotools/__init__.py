"""Readers of outside formats (routes, forecasts), one module per format.

Each reader returns data (arrays and metadata; forecasts as the neutral
:class:`~strategist.iotools.forecast_data.ForecastData`), from which the core builds its
own types (:func:`strategist.route.load_route`, :class:`strategist.forecast.ForecastWeather`),
so no reader imports the core; a bad file is an :class:`~strategist.errors.InputError`
naming the file, the row or field, and what was expected.
"""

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
