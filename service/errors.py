"""The service's own refusal: a request it answers 422, with every place that is wrong."""

from __future__ import annotations

__all__ = ["BadRecord"]


class BadRecord(Exception):
    """A request the service refuses: carries (location, message) pairs for a 422."""

    def __init__(self, errors: list[tuple[list, str]]):
        super().__init__("; ".join(m for _, m in errors))
        self.errors = errors
