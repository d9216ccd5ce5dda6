"""Request bodies read *after* the token is checked, within ``max_body_bytes``.

FastAPI parses a declared ``Body`` before any dependency runs, so without a token a
malformed body got a 422 instead of a 401, and bytes that are not UTF-8 got an
undocumented 400. Routes here declare their body in the OpenAPI document only
(``openapi_extra``) and take it through :func:`raw_body`, a dependency listed after the
auth dependency: no byte of the body is read before the token is checked (a request
without one is answered 401 at once, its body never buffered), and the body is counted
as it streams (413 past the limit, also chunked). :func:`parse_json` then reads it as
JSON, every failure a 422 naming ``body``.

JSON strings may spell lone UTF-16 surrogates (``"\\ud800"``), which are not Unicode:
Python decodes them, but nothing can encode them again (the flight log, an answer). They
are refused here, with where they are, rather than failing later as a 500; so is nesting
deeper than the flight log's serialiser takes.
"""

from __future__ import annotations

import json
from typing import Any

from fastapi import HTTPException, Request, status

from .errors import BadRecord

__all__ = ["raw_body", "parse_json", "find_problem", "MAX_DEPTH"]


async def raw_body(request: Request) -> bytes:
    """The request's body, counted as it streams: 413 past ``max_body_bytes`` (the rest is
    never read: the connection closes)."""
    limit = request.app.state.runtime.settings.max_body_bytes
    too_large = HTTPException(status.HTTP_413_CONTENT_TOO_LARGE, f"request body larger than {limit} bytes",
                              headers={"Connection": "close"})
    length = request.headers.get("content-length", "")
    if length.isdigit() and int(length) > limit:
        raise too_large
    chunks, seen = [], 0
    async for chunk in request.stream():
        seen += len(chunk)
        if seen > limit:
            raise too_large
        chunks.append(chunk)
    return b"".join(chunks)


def parse_json(raw: bytes, max_values: int | None = None) -> Any:
    """A body as JSON (BadRecord naming ``body`` and where, if it cannot be); with
    ``max_values``, refused when it holds more values than that (a bound on the work
    of reading it)."""
    if not raw.strip():
        raise BadRecord([(["body"], "body: a JSON body is required")])
    try:
        text = raw.decode("utf-8")
    except UnicodeDecodeError as exc:
        raise BadRecord([(["body"], f"body: not UTF-8 (byte {exc.start}: {exc.reason})")]) from None
    try:
        # NaN and Infinity (not JSON, but sent) parse as floats: the models refuse them
        # naming the field (allow_inf_nan=False), which a refusal here could not.
        body = json.loads(text)
    except json.JSONDecodeError as exc:
        msg = f"body: invalid JSON at line {exc.lineno} column {exc.colno}: {exc.msg}"
        raise BadRecord([(["body"], msg)]) from None
    except RecursionError:
        raise BadRecord([(["body"], "body: nested too deeply")]) from None
    except ValueError as exc:  # e.g. an integer of more than 4300 digits
        raise BadRecord([(["body"], f"body: cannot be read as JSON: {exc}")]) from None
    bad = find_problem(body, max_values)
    if bad is not None:
        where, why = bad
        raise BadRecord([(["body", *where], f"{'.'.join(map(str, where)) or 'body'}: {why}")])
    return body


MAX_DEPTH = 32
"""Nesting a body may have (a forecast is 4 deep): deeper cannot be written to the flight
log (the serialiser's own limit is lower than the parser's) and is no telemetry or forecast."""


def find_problem(obj: Any, max_values: int | None = None) -> tuple[list, str] | None:
    """(location, why) of the first string or key UTF-8 cannot encode, or of nesting
    deeper than MAX_DEPTH, or of the value past ``max_values``; None if the body can be
    recorded as it is."""
    stack: list[tuple[Any, tuple]] = [(obj, ())]
    seen = 0
    while stack:
        item, where = stack.pop()
        seen += 1
        if max_values is not None and seen > max_values:
            return list(where), f"more than {max_values} values in the body"
        if len(where) > MAX_DEPTH:
            return list(where[:MAX_DEPTH]), f"nested deeper than {MAX_DEPTH} levels"
        if isinstance(item, str):
            if not _encodable(item):
                return list(where), _SURROGATE
        elif isinstance(item, dict):
            for k, v in item.items():
                if not _encodable(k):
                    return [*where, k.encode("utf-8", "backslashreplace").decode("ascii")], _SURROGATE
                stack.append((v, (*where, k)))
        elif isinstance(item, list):
            stack.extend((v, (*where, i)) for i, v in enumerate(item))
    return None


_SURROGATE = "a lone UTF-16 surrogate (\\ud800-\\udfff) is not Unicode text"


def _encodable(s: str) -> bool:
    try:
        s.encode("utf-8")
    except UnicodeEncodeError:
        return False
    return True
