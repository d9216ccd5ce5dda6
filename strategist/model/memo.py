"""A small memo for values computed at a set of places and times.

The planner asks for the same sun again and again: every re-plan's nowcast rebuilds its
tables on the same grid and clock samples, every forward simulation of a speed search
walks the same route points. The sun's position there (pvlib's SPA) and a base
forecast's irradiance do not change; computing them once per set of points saves most
of a rebuild.
"""

from __future__ import annotations

import hashlib
import threading
import weakref
from collections import OrderedDict

import numpy as np

__all__ = ["PointMemo", "points_key"]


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
