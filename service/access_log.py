"""Keep tokens out of the access log.

The service reads tokens only from the Authorization header, but a client may still put
one in the URL (``?token=...``, a pasted dashboard link, ``/v1/plan/<token>``): uvicorn's
access log writes the path with its query. This filter rewrites each access record's URL
before any handler formats it: every query value of a parameter whose name looks like a
secret, and every occurrence of one of the service's tokens anywhere in the URL (path
too, raw or percent-encoded), becomes ``[redacted]``.
"""

from __future__ import annotations

import logging
import re
from urllib.parse import parse_qsl, quote

__all__ = ["RedactQueryTokens", "install_access_log_redaction"]

_SECRET_NAME = re.compile(r"token|key|secret|auth|pass|bearer|session|signature|sig\b|jwt", re.IGNORECASE)
REDACTED = "[redacted]"


class RedactQueryTokens(logging.Filter):
    def __init__(self, tokens=()):
        super().__init__()
        self.tokens = {t for t in tokens if t}

    def redact(self, target: str) -> str:
        path, sep, query = target.partition("?")
        out = path
        if sep:
            parts = []
            for name, value in parse_qsl(query, keep_blank_values=True):
                if _SECRET_NAME.search(name) or any(t in value for t in self.tokens):
                    value = REDACTED
                parts.append(f"{quote(name, safe='')}={quote(value, safe='[]')}")
            out = f"{path}?{'&'.join(parts)}"
        # A token pasted without a name (``?TOKEN``) or in the path itself, as sent or
        # percent-encoded (either way a client may spell it).
        for t in self.tokens:
            for spelled in {t, quote(t, safe=""), quote(t), quote(t, safe="").lower()}:
                out = out.replace(spelled, REDACTED)
        return out

    def filter(self, record: logging.LogRecord) -> bool:
        # uvicorn.access: args = (client, method, path with query, http version, status)
        args = record.args
        if isinstance(args, tuple) and len(args) >= 3 and isinstance(args[2], str):
            record.args = (*args[:2], self.redact(args[2]), *args[3:])
        return True


def install_access_log_redaction(tokens) -> RedactQueryTokens:
    """Add the filter to uvicorn's access logger (idempotent per logger)."""
    logger = logging.getLogger("uvicorn.access")
    for f in list(logger.filters):
        if isinstance(f, RedactQueryTokens):
            logger.removeFilter(f)
    flt = RedactQueryTokens(tokens)
    logger.addFilter(flt)
    return flt
