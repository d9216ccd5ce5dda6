"""Bearer-token dependencies: one token to write, one to read.

401 without a token (or with two Authorization headers: which one counts would be up to
whichever proxy or parser sees the request first), 403 with the wrong one; tokens are
compared in constant time and never logged (see :mod:`service.access_log` for tokens
sent in a query string). The write token may also read.
"""

from __future__ import annotations

import hmac

from fastapi import Depends, HTTPException, Request, status
from fastapi.security import HTTPAuthorizationCredentials, HTTPBearer

__all__ = ["require_read", "require_write", "has_read_token"]

_bearer = HTTPBearer(auto_error=False)
_CHALLENGE = {"WWW-Authenticate": "Bearer"}


def _matches(given: str, expected) -> bool:
    return expected is not None and hmac.compare_digest(given.encode(), expected.get_secret_value().encode())


def _allowed(settings, token: str, *names: str) -> bool:
    # Compare against every allowed token (no early exit reveals which one is close).
    ok = False
    for name in names:
        ok |= _matches(token, getattr(settings, name))
    return ok


def _check(request: Request, creds: HTTPAuthorizationCredentials | None, *names: str) -> None:
    if len(request.headers.getlist("authorization")) > 1:
        raise HTTPException(status.HTTP_401_UNAUTHORIZED, "more than one Authorization header: send one",
                            headers=_CHALLENGE)
    if creds is None or creds.scheme.lower() != "bearer" or not creds.credentials:
        raise HTTPException(status.HTTP_401_UNAUTHORIZED, "missing bearer token", headers=_CHALLENGE)
    if not _allowed(request.app.state.runtime.settings, creds.credentials, *names):
        raise HTTPException(status.HTTP_403_FORBIDDEN, "token not allowed here")


def require_write(request: Request, creds: HTTPAuthorizationCredentials | None = Depends(_bearer)) -> None:
    _check(request, creds, "write_token")


def require_read(request: Request, creds: HTTPAuthorizationCredentials | None = Depends(_bearer)) -> None:
    _check(request, creds, "read_token", "write_token")


def has_read_token(request: Request) -> bool:
    """Whether the request carries exactly one valid read (or write) token, for routes
    open to all that say more to a reader (``/healthz``). Declares no security in the
    OpenAPI document: the route does not require it."""
    values = request.headers.getlist("authorization")
    if len(values) != 1:
        return False
    scheme, _, token = values[0].partition(" ")
    return scheme.lower() == "bearer" and bool(token) and _allowed(
        request.app.state.runtime.settings, token.strip(), "read_token", "write_token")
