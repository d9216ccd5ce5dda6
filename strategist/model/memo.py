"""A small memo for values computed at a set of places and times.

The planner asks for the same sun again and again: every re-plan's nowcast rebuilds its
tables on the same grid and clock samples, every forward simulation of a speed search
walks the same route points. The sun's position there (pvlib's SPA) and a base
forecast's irradiance do not change; computing them once per set of points saves most
of a rebuild. Values that do not change between runs either (the sun's position at a
route's places on the event's days) are also kept on disk (:class:`DiskMemo`), so the
next command on the same route and dates reads them instead of computing them.
"""

from __future__ import annotations

import contextlib
import hashlib
import os
import tempfile
import threading
import weakref
from collections import OrderedDict
from pathlib import Path

import numpy as np

__all__ = ["DiskMemo", "PointMemo", "cache_dir", "points_key"]


def cache_dir() -> Path:
    """The folder of the on-disk caches: ``STRATEGIST_CACHE``, default ``~/.cache/solar-strategist``."""
    return Path(os.environ.get("STRATEGIST_CACHE", Path.home() / ".cache" / "solar-strategist"))


def points_key(*arrays) -> bytes:
    """A digest of arrays' values and shapes (the memo's key; arrays of MB stay out of it)."""
    h = hashlib.blake2b(digest_size=20)
    for a in arrays:
        a = np.ascontiguousarray(a)
        h.update(str((a.dtype.str, a.shape)).encode())
        h.update(a.tobytes())
    return h.digest()


class PointMemo:
    """Least-recently-used values by key, at most ``max_points`` points held in all.

    ``owner``: values that belong to an object (a base forecast) are kept only while it
    lives and never handed to another object that took its ``id``.
    """

    def __init__(self, max_points: int = 4_000_000):
        self.max_points = int(max_points)
        self._items: OrderedDict = OrderedDict()
        self._points = 0
        self._lock = threading.Lock()

    def get(self, key: bytes, n_points: int, compute, owner=None):
        full = key if owner is None else (id(owner), key)
        with self._lock:
            hit = self._items.get(full)
            if hit is not None and (hit[0] is None or hit[0]() is owner):
                self._items.move_to_end(full)
                return hit[2]
        value = compute()
        if n_points > self.max_points // 4:  # too big to keep: a one-off
            return value
        ref = None
        if owner is not None:
            try:
                ref = weakref.ref(owner)
            except TypeError:  # not weak-referenceable: not memoised
                return value
        with self._lock:
            old = self._items.pop(full, None)
            if old is not None:
                self._points -= old[1]
            self._items[full] = (ref, n_points, value)
            self._points += n_points
            while self._points > self.max_points and self._items:
                _, (_, n, _) = self._items.popitem(last=False)
                self._points -= n
        return value


class DiskMemo:
    """Float arrays by key in files under ``cache_dir() / folder``, at most ``max_bytes``
    in all (the oldest written go first). Only arrays of at least ``min_points`` are
    kept: small ones cost less to compute than a file. A file that cannot be read (torn,
    from another version) is computed again and rewritten; a cache that cannot be written
    (read-only disk) is no cache, never an error.
    """

    def __init__(self, folder: str, version: str, min_points: int = 2000, max_bytes: int = 256 * 2**20):
        self.folder, self.version = folder, version
        self.min_points, self.max_bytes = int(min_points), int(max_bytes)

    def _path(self, key: bytes) -> Path:
        tag = hashlib.blake2b(key + self.version.encode(), digest_size=16).hexdigest()
        return cache_dir() / self.folder / f"{tag}.npy"

    def get(self, key: bytes, n_points: int, compute) -> np.ndarray:
        if n_points < self.min_points:
            return compute()
        path = self._path(key)
        try:
            value = np.load(path, allow_pickle=False)
            if value.ndim >= 1 and value.shape[-1] == n_points:
                return value
        except (OSError, ValueError, EOFError):
            pass
        value = np.asarray(compute(), dtype=float)
        self._put(path, value)
        return value

    def _put(self, path: Path, value: np.ndarray) -> None:
        tmp = None
        try:
            path.parent.mkdir(parents=True, exist_ok=True)
            fd, tmp = tempfile.mkstemp(dir=path.parent, suffix=".tmp")
            with os.fdopen(fd, "wb") as f:
                np.save(f, value, allow_pickle=False)
            os.replace(tmp, path)  # whole or absent: a reader never sees half a file
            tmp = None
            self._prune(path.parent)
        except OSError:
            if tmp is not None:  # a full disk: no half-written file left behind
                with contextlib.suppress(OSError):
                    Path(tmp).unlink(missing_ok=True)

    def _prune(self, folder: Path) -> None:
        files = sorted(folder.glob("*.npy"), key=lambda f: f.stat().st_mtime)
        total = sum(f.stat().st_size for f in files)
        for f in files:
            if total <= self.max_bytes:
                break
            total -= f.stat().st_size
            f.unlink(missing_ok=True)
