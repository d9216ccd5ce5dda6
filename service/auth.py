"""Bearer-token dependencies: one token to write, one to read.

401 without a token, 403 with the wrong one; tokens are compared in constant time and
never logged. The write token may also read.
"""

from __future__ import annotations

import hmac

from fastapi import Depends, HTTPException, Request, status
from fastapi.security import HTTPAuthorizationCredentials, HTTPBearer

__all__ = ["require_read", "require_write"]

_bearer = HTTPBearer(auto_error=False)


def _matches(given: str, expected) -> bool:
    return expected is not None and hmac.compare_digest(given.encode(), expected.get_secret_value().encode())


def _check(request: Request, creds: HTTPAuthorizationCredentials | None, *names: str) -> None:
    if creds is None or creds.scheme.lower() != "bearer" or not creds.credentials:
        raise HTTPException(status.HTTP_401_UNAUTHORIZED, "missing bearer token",
                            headers={"WWW-Authenticate": "Bearer"})
    settings = request.app.state.runtime.settings
    # Compare against every allowed token (no early exit reveals which one is close).
    ok = False
    for name in names:
        ok |= _matches(creds.credentials, getattr(settings, name))
    if not ok:
        raise HTTPException(status.HTTP_403_FORBIDDEN, "token not allowed here")


def require_write(request: Request, creds: HTTPAuthorizationCredentials | None = Depends(_bearer)) -> None:
    _check(request, creds, "write_token")


def require_read(request: Request, creds: HTTPAuthorizationCredentials | None = Depends(_bearer)) -> None:
    _check(request, creds, "read_token", "write_token")
