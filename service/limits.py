"""Every request answered within a deadline (pure ASGI middleware).

Under saturation a request could wait unanswered for minutes (issue 26: past 120-300 s),
e.g. for a worker thread of a starved pool. Here each request runs as a task: when it has
not begun its answer within ``deadline_s``, the client gets a 503 with Retry-After (and the
connection closes); whatever the handler sends later is dropped. A response already begun
(an event stream) is left to its own bound (``stream_lifetime_s``). Reading a body counts
against the deadline too: a client trickling its body is cut off.
"""

from __future__ import annotations

import asyncio
import json
from typing import Callable

__all__ = ["RequestDeadline"]


class RequestDeadline:
    def __init__(self, app, deadline_s: float, on_timeout: Callable[[], None] | None = None):
        self.app = app
        self.deadline_s = deadline_s
        self.on_timeout = on_timeout

    async def __call__(self, scope, receive, send):
        if scope["type"] != "http":
            return await self.app(scope, receive, send)
        begun = gave_up = False

        async def guarded(message):
            nonlocal begun
            if gave_up:
                return  # the client has its 503
            if message["type"] == "http.response.start":
                begun = True
            await send(message)

        task = asyncio.ensure_future(self.app(scope, receive, guarded))
        done, _ = await asyncio.wait({task}, timeout=self.deadline_s)
        if done or begun:
            return await task
        gave_up = True
        task.add_done_callback(_retrieve)
        task.cancel()  # awaits in it end; a handler on a thread finishes unheard
        if self.on_timeout is not None:
            self.on_timeout()
        body = json.dumps({"detail": f"not answered within the request deadline ({self.deadline_s:g} s): "
                                     "the service is saturated; retry"}).encode()
        await send({"type": "http.response.start", "status": 503,
                    "headers": [(b"content-type", b"application/json"), (b"content-length", str(len(body)).encode()),
                                (b"retry-after", b"5"), (b"connection", b"close")]})
        await send({"type": "http.response.body", "body": body})


def _retrieve(task: asyncio.Task) -> None:
    """Collect an abandoned handler's outcome (no 'exception was never retrieved')."""
    if not task.cancelled():
        task.exception()
