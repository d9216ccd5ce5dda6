"""A long-lived worker process that answers calls one at a time, with a deadline each.

CasADi and IPOPT hold the GIL while they solve, and building sun tables or reading a
forecast is seconds of Python: on a thread of the API's process, each stalls every
request for as long as it runs (telemetry p99 404 ms during re-plans, issue 26). The
service runs that work in processes of this kind (:mod:`service.solver`,
:mod:`service.forecast_reader`), so only the inputs and results cross (pickled).

- spawned, not forked (the service's threads and locks stay behind), the child's object
  built once from ``factory(*args)`` and kept (an NLP stays warm across calls);
- the child dies with the service, even on kill -9 (``PR_SET_PDEATHSIG`` on Linux), and
  :meth:`WorkerProcess.close` kills it mid-call: a caller waiting gets
  :class:`WorkerStopped`;
- a call that outlasts its deadline kills the child (:class:`WorkerFailed`); a crashed
  child is started again by the next call (its state, e.g. a warm start, is lost).
"""

from __future__ import annotations

import ctypes
import multiprocessing as mp
import os
import signal
import threading
import time
from typing import TYPE_CHECKING, Any, Callable

if TYPE_CHECKING:
    from multiprocessing.connection import Connection
    from multiprocessing.process import BaseProcess

__all__ = ["WorkerProcess", "WorkerStopped", "WorkerFailed"]

_POLL_S = 0.2
"""How often a caller waiting for the child looks whether the service is stopping."""
START_TIMEOUT_S = 120.0
"""The child's start (imports, its object) must be done within this."""


class WorkerStopped(RuntimeError):
    """The service is stopping: the running call is abandoned."""


class WorkerFailed(RuntimeError):
    """The call raised in the child, or the child crashed or did not answer in time."""


def _die_with_parent() -> None:
    """Linux: SIGKILL this process when the service's dies (even by kill -9), so no orphan
    keeps a core the restarted service needs."""
    try:
        ctypes.CDLL("libc.so.6", use_errno=True).prctl(1, signal.SIGKILL)  # PR_SET_PDEATHSIG
    except (OSError, AttributeError):  # not Linux: the pipe's end stops it after the call
        pass


def _main(conn, factory: Callable, args: tuple, parent_pid: int, niceness: int) -> None:
    _die_with_parent()
    if os.getppid() != parent_pid:  # the service died before the death signal was set
        return
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # Ctrl-C reaches the process group: the service stops it
    if niceness:
        try:
            os.nice(niceness)
        except OSError:
            pass
    target = factory(*args)
    conn.send(("ok", None))
    while True:
        try:
            method, call_args = conn.recv()
        except (EOFError, OSError):
            return
        try:
            answer: tuple = ("ok", getattr(target, method)(*call_args))
        except Exception as exc:  # noqa: BLE001 - said to the caller; the child goes on
            answer = ("raise", type(exc).__name__, str(exc))
        try:
            conn.send(answer)
        except (BrokenPipeError, OSError):
            return


class WorkerProcess:
    """``factory(*args)`` in a child process; :meth:`call` runs one of its methods there.

    Calls are serialised (one at a time, in the order the lock grants them).
    """

    def __init__(self, name: str, factory: Callable, args: tuple = (), *, niceness: int = 0):
        self.name = name
        self._factory, self._args, self._niceness = factory, args, niceness
        self._ctx = mp.get_context("spawn")
        self._proc: BaseProcess | None = None
        self._conn: Connection | None = None
        self._ready = False
        self._lock = threading.Lock()
        self._closing = threading.Event()
        self.starts = 0
        """How many times a child was started (more than 1: it was restarted)."""

    @property
    def pid(self) -> int | None:
        proc = self._proc
        return None if proc is None else proc.pid

    def set_args(self, *args) -> None:
        """The factory's arguments for the next start (e.g. the forecast in use)."""
        self._args = args

    def start(self) -> None:
        """Start the child now (the first call waits until it is ready)."""
        with self._lock:
            if self._proc is None and not self._closing.is_set():
                self._spawn()

    def wait_ready(self, timeout_s: float = START_TIMEOUT_S) -> None:
        """Start the child if need be and wait until its object is built (its imports done):
        the first call then answers at once."""
        with self._lock:
            self._started(timeout_s)

    def _started(self, timeout_s: float) -> None:
        """Under the lock: the child running and its object built."""
        if self._closing.is_set():
            raise WorkerStopped("the service is stopping")
        if self._proc is None:
            self._spawn()
        if not self._ready:
            self._wait(timeout_s, "its start")
            self._ready = True

    def _spawn(self) -> None:
        parent, child = self._ctx.Pipe()
        proc = self._ctx.Process(target=_main, name=self.name, daemon=True,
                                 args=(child, self._factory, self._args, os.getpid(), self._niceness))
        proc.start()
        child.close()
        self._proc, self._conn, self._ready = proc, parent, False
        self.starts += 1

    def _kill(self) -> None:
        proc, conn = self._proc, self._conn
        self._proc = self._conn = None
        if conn is not None:
            conn.close()
        if proc is not None:
            if proc.is_alive():
                proc.kill()  # a solve cannot be interrupted: abandoned with the process
            proc.join(timeout=5)

    def close(self) -> None:
        """Kill the child now; a caller waiting gets :class:`WorkerStopped`."""
        self._closing.set()
        proc = self._proc
        if proc is not None and proc.is_alive():
            proc.kill()
        with self._lock:  # the waiting caller has seen the closing and let go
            self._kill()

    def _wait(self, deadline_s: float, what: str) -> tuple:
        t_end = time.monotonic() + deadline_s
        conn = self._conn
        assert conn is not None  # started, under the lock
        while True:
            if self._closing.is_set():
                raise WorkerStopped("the service is stopping")
            try:
                if conn.poll(_POLL_S):
                    return conn.recv()
            except (EOFError, OSError):
                if self._closing.is_set():
                    raise WorkerStopped("the service is stopping") from None
                code = None if self._proc is None else self._proc.exitcode
                self._kill()
                raise WorkerFailed(f"the {self.name} process ended during {what} (exit code {code}); it is "
                                   "started again for the next call") from None
            if time.monotonic() > t_end:
                self._kill()
                raise WorkerFailed(f"the {self.name} process did not finish {what} in {deadline_s:.0f} s: killed, "
                                   "started again for the next call")

    def call(self, method: str, *args: Any, deadline_s: float) -> Any:
        """``method(*args)`` on the child's object, within ``deadline_s`` (else the child is
        killed). A ValueError in the child is raised as ValueError, any other exception as
        :class:`WorkerFailed` (with its type and message)."""
        with self._lock:
            self._started(START_TIMEOUT_S)
            assert self._conn is not None  # started just above
            try:
                self._conn.send((method, args))
            except (BrokenPipeError, OSError):
                self._kill()
                raise WorkerFailed(f"the {self.name} process is gone; it is started again for the next call") from None
            answer = self._wait(deadline_s, method)
        if answer[0] == "ok":
            return answer[1]
        _, kind, message = answer
        if kind == "ValueError":
            raise ValueError(message)
        raise WorkerFailed(f"{kind}: {message}")
