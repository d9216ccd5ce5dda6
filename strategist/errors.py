"""Errors the strategist raises on purpose.

Every error a user can cause (a bad file, an impossible race) is one of these, with a
message that names the file, the field or row, and what was expected. The CLI turns
them into exit codes instead of tracebacks.
"""

from __future__ import annotations


class StrategistError(Exception):
    """Base class of the errors the strategist raises on purpose."""

    exit_code = 1


class InputError(StrategistError, ValueError):
    """Bad input: a malformed file, a field out of range, wrong units.

    Parameters
    ----------
    message : str
        What is wrong and what was expected.
    source : str, optional
        The file (or other source) the input came from.
    field : str, optional
        The field, column or row that is wrong.
    """

    exit_code = 2

    def __init__(self, message: str, *, source: str | None = None, field: str | None = None):
        self.source = source
        self.field = field
        self.reason = message
        parts = []
        if source:
            parts.append(str(source))
        if field:
            parts.append(f"field '{field}'")
        prefix = ": ".join(parts)
        super().__init__(f"{prefix}: {message}" if prefix else message)


class InfeasibleError(StrategistError):
    """No plan satisfies the constraints; the message says which one, and where."""

    exit_code = 3


class SolverError(StrategistError):
    """The solver stopped without an answer (iteration limit, numerical failure)."""

    exit_code = 4
