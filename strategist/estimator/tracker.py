"""The GPS tracker: a stream of fixes to the car's distance along the route.

A constant-velocity Kalman filter on (distance, speed) along the route, on the route
geometry of :mod:`strategist.model.matching` (a window of the route around the last
position; the global search only to (re)acquire or to explain a rejection).
"""

from __future__ import annotations

import datetime as dt
import math
from dataclasses import dataclass
from typing import Sequence

import numpy as np

from strategist.errors import InputError
from strategist.model.matching import _ecef_up, _local_passes, route_index

__all__ = ["TrackResult", "RouteTracker"]


@dataclass(frozen=True)
class TrackResult:
    """What the tracker made of one GPS fix."""

    time_s: float
    distance_m: float
    """The car's estimated distance along the route after this fix (NaN before the
    first accepted fix). For a rejected fix: the estimate from earlier fixes."""
    offset_m: float
    """Horizontal distance of the fix from the route, m (NaN if unknown)."""
    raw_distance_m: float
    """Distance along the route of the fix's own nearest route point (NaN if none)."""
    speed_ms: float
    """Estimated speed along the route, m/s."""
    accepted: bool
    code: str
    """"ok", "acquired", "off_route", "jump", "time", "invalid"."""
    reason: str
    """Why a fix was rejected ("" when accepted)."""


def _as_seconds(t) -> float:
    if isinstance(t, dt.datetime):
        if t.tzinfo is None:
            t = t.replace(tzinfo=dt.timezone.utc)
        return t.timestamp()
    if isinstance(t, np.datetime64):
        return float((t - np.datetime64(0, "s")) / np.timedelta64(1, "s"))
    return float(t)


class RouteTracker:
    """Map a stream of GPS fixes to distance along the route.

    A constant-velocity Kalman filter on (distance, speed) along the route, fed with each
    accepted fix's nearest route point (and the GPS speed when given). Per fix:

    1. Search a window of the route around the predicted position: from
       ``window_back_m`` behind the last estimate to ``max_speed_ms * dt`` plus the same
       margin ahead. Where the window holds several passes of the route near the fix, the
       one nearest the prediction wins over ones at most ``noise_m`` farther from the fix.
    2. Reject the fix if it is farther than ``max_offset_m`` from the route (``off_route``),
       or if its route position implies more than ``max_speed_ms`` forwards, or going back
       beyond the noise, since the last accepted fix (``jump``). The route is then searched
       globally to say which it is.
    3. ``reacquire_after`` consecutive ``jump`` fixes that agree with each other (the car
       really is elsewhere: a tow, a wrong first fix) restart the filter there.

    The reported distance never goes backwards by more than ``noise_m``: it is the filtered
    distance, floored at the highest distance reported so far minus ``noise_m``. Parked, the
    fixes jitter around one spot; the filter averages them (speed near 0, from the GPS speed
    or from the fixes themselves) so the estimate neither creeps forwards nor backwards.

    Parameters
    ----------
    route : Route or RouteIndex
    noise_m : float
        Typical GPS position error (one standard deviation), m.
    max_offset_m : float
        Fixes farther than this from the route are rejected.
    max_speed_ms : float
        Fastest plausible progress along the route, m/s.
    accel_sigma : float
        Standard deviation of the car's acceleration, m/s^2 (the filter's process noise).
    speed_sigma : float
        Standard deviation of the GPS speed, m/s.
    initial_distance_m : float, optional
        A hint for the first acquisition where the route passes the first fix twice.
    """

    def __init__(self, route, *, noise_m: float = 10.0, max_offset_m: float = 100.0, max_speed_ms: float = 45.0,
                 accel_sigma: float = 0.5, speed_sigma: float = 0.5, window_back_m: float | None = None,
                 reacquire_after: int = 5, initial_distance_m: float | None = None):
        if noise_m <= 0 or max_offset_m <= 0 or max_speed_ms <= 0:
            raise InputError("noise_m, max_offset_m and max_speed_ms must be positive", field="RouteTracker")
        self.index = route_index(route)
        self.noise_m = float(noise_m)
        self.max_offset_m = float(max_offset_m)
        self.max_speed_ms = float(max_speed_ms)
        self.accel_sigma = float(accel_sigma)
        self.speed_sigma = float(speed_sigma)
        self.window_back_m = float(window_back_m if window_back_m is not None
                                   else max(200.0, 2.0 * max_offset_m + 3.0 * noise_m))
        self.slack_m = 3.0 * self.noise_m + 30.0
        self.separation_m = max(50.0, 3.0 * self.noise_m)
        self.reacquire_after = int(reacquire_after)
        self._hint = initial_distance_m
        self.reset()

    # ---------------------------------------------------------------- state
    def reset(self, distance_m: float | None = None) -> None:
        """Forget the track (the next fix acquires globally, near ``distance_m`` if given)."""
        self._acquired = False
        self._t = math.nan
        self._s = math.nan
        self._v = 0.0
        self._p = (0.0, 0.0, 0.0)  # P11, P12, P22
        self._out = math.nan
        self._high = -math.inf
        self._pending: list[tuple[float, float]] = []
        if distance_m is not None:
            self._hint = float(distance_m)

    @property
    def acquired(self) -> bool:
        return self._acquired

    @property
    def distance_m(self) -> float:
        return self._out

    @property
    def speed_ms(self) -> float:
        return self._v if self._acquired else math.nan

    # ---------------------------------------------------------------- filter
    def _start(self, t: float, s: float, speed: float | None) -> None:
        self._acquired = True
        self._t, self._s = t, s
        self._v = min(max(speed, 0.0), self.max_speed_ms) if speed is not None else 0.0
        sv2 = self.speed_sigma ** 2 if speed is not None else 10.0 ** 2
        self._p = (self.noise_m ** 2, 0.0, sv2)
        self._pending = []
        self._high = -math.inf
        self._emit(s)

    def _emit(self, s: float) -> None:
        out = max(s, self._high - self.noise_m)
        out = min(max(out, 0.0), self.index.length_m)
        self._out = out
        self._high = max(self._high, out)

    def _predict(self, dtime: float) -> tuple[float, float, tuple[float, float, float]]:
        p11, p12, p22 = self._p
        q = self.accel_sigma ** 2
        s = self._s + self._v * dtime
        p11 = p11 + 2 * dtime * p12 + dtime * dtime * p22 + q * dtime ** 3 / 3.0
        p12 = p12 + dtime * p22 + q * dtime ** 2 / 2.0
        p22 = p22 + q * dtime
        return s, self._v, (p11, p12, p22)

    def _update(self, t: float, s_meas: float, speed: float | None) -> None:
        dtime = t - self._t
        s, v, (p11, p12, p22) = self._predict(dtime)
        # position measurement
        r = self.noise_m ** 2
        k1, k2 = p11 / (p11 + r), p12 / (p11 + r)
        y = s_meas - s
        s, v = s + k1 * y, v + k2 * y
        p11, p12, p22 = (1 - k1) * p11, (1 - k1) * p12, p22 - k2 * p12
        if speed is not None:
            rv = self.speed_sigma ** 2
            k1, k2 = p12 / (p22 + rv), p22 / (p22 + rv)
            y = speed - v
            s, v = s + k1 * y, v + k2 * y
            p11, p12, p22 = p11 - k1 * p12, p12 - k1 * p22, (1 - k2) * p22
        self._t, self._s = t, s
        self._v = min(max(v, -self.noise_m), self.max_speed_ms)
        self._p = (p11, p12, p22)
        self._emit(s)

    # ---------------------------------------------------------------- per fix
    def _result(self, t, off, raw, accepted, code, reason) -> TrackResult:
        return TrackResult(t, self._out, off, raw, self.speed_ms, accepted, code, reason)

    def update(self, time, lat: float, lon: float, speed_ms: float | None = None) -> TrackResult:
        """Feed one GPS fix (time: seconds, datetime or datetime64; degrees; m/s or None)."""
        t = _as_seconds(time)
        lat, lon = float(lat), float(lon)
        if speed_ms is not None:
            speed_ms = float(speed_ms)
            if not math.isfinite(speed_ms) or speed_ms < 0:
                speed_ms = None
        if not (math.isfinite(t) and math.isfinite(lat) and math.isfinite(lon)) or abs(lat) > 90 or abs(lon) > 180:
            return self._result(t, math.nan, math.nan, False, "invalid",
                                f"invalid fix (time {t}, lat {lat}, lon {lon})")
        q, up = _ecef_up(lat, lon)
        if not self._acquired:
            return self._acquire(t, q, up, speed_ms)
        dtime = t - self._t
        if dtime <= 0:
            return self._result(t, math.nan, math.nan, False, "time",
                                f"time {t:.3f} s is not after the last accepted fix ({self._t:.3f} s)")
        s_pred = self._s + self._v * dtime
        reach = self.max_speed_ms * dtime
        lo = self._s - self.window_back_m
        hi = self._s + reach + self.window_back_m
        i0, i1 = self.index.window(lo, hi)
        off, s = self.index._project(q, up, i0, i1)
        best = self._choose(off, s, s_pred, self._s - self.slack_m, self._s + reach + self.slack_m)
        if best is not None:
            o, sm = best
            self._pending = []
            self._update(t, sm, speed_ms)
            return self._result(t, o, sm, True, "ok", "")
        # Not in the window, or an implausible jump: look at the whole route to say which.
        passes = self.index._passes(q, up, self.max_offset_m, self.separation_m)
        if not passes:
            return self._off_route(t, q, up, "")
        cand = min(passes, key=lambda p: abs(p.distance_m - s_pred))
        jump = cand.distance_m - self._s
        if self._pending and self._consistent(self._pending[-1], (t, cand.distance_m)):
            self._pending.append((t, cand.distance_m))
        else:
            self._pending = [(t, cand.distance_m)]
        if len(self._pending) >= self.reacquire_after:
            (t0, s0), (t1, s1) = self._pending[0], self._pending[-1]
            v = (s1 - s0) / (t1 - t0) if t1 > t0 else 0.0
            self._start(t, cand.distance_m, speed_ms if speed_ms is not None else max(v, 0.0))
            return self._result(t, cand.offset_m, cand.distance_m, True, "acquired",
                                f"re-acquired at km {cand.distance_m / 1000:.3f} after {self.reacquire_after} "
                                "consistent fixes away from the track")
        what = "forwards" if jump > 0 else "backwards"
        return self._result(t, cand.offset_m, cand.distance_m, False, "jump",
                            f"implausible jump: {abs(jump):.0f} m {what} along the route in {dtime:.1f} s "
                            f"(allowed: {reach + self.slack_m:.0f} m forwards, {self.slack_m:.0f} m back)")

    def _choose(self, off: np.ndarray, s: np.ndarray, s_pred: float, lo_m: float, hi_m: float):
        """Among the window's passes near the fix and within the plausible range
        ``lo_m .. hi_m``, the nearest to the fix; near-ties go to the one nearest the
        prediction. None if there is none."""
        if off.min() > self.max_offset_m:
            return None
        mins = [k for k in _local_passes(off, self.max_offset_m, self.separation_m) if lo_m <= s[k] <= hi_m]
        if not mins:
            return None
        if len(mins) == 1:  # one pass (the usual case)
            k = mins[0]
            return float(off[k]), float(s[k])
        best = min(float(off[k]) for k in mins)
        near = [k for k in mins if off[k] <= best + self.noise_m]
        k = min(near, key=lambda k: abs(float(s[k]) - s_pred))
        return float(off[k]), float(s[k])

    def _consistent(self, a: tuple[float, float], b: tuple[float, float]) -> bool:
        (ta, sa), (tb, sb) = a, b
        return tb > ta and -self.slack_m <= sb - sa <= self.max_speed_ms * (tb - ta) + self.slack_m

    def _off_route(self, t, q, up, note: str) -> TrackResult:
        """A rejection for a fix farther than the tolerance from every pass of the route."""
        m = self.index._nearest(q, up)
        o, sm = m.offset_m, m.distance_m
        return self._result(t, o, sm, False, "off_route",
                            f"off route: {o:.0f} m from the route (tolerance {self.max_offset_m:.0f} m){note}")

    def _acquire(self, t, q, up, speed) -> TrackResult:
        passes = self.index._passes(q, up, self.max_offset_m, self.separation_m)
        if not passes:
            return self._off_route(t, q, up, "; not acquired yet")
        best, hint = passes[0], self._hint
        if hint is not None and len(passes) > 1:
            best = min(passes, key=lambda p: abs(p.distance_m - hint))
        self._start(t, best.distance_m, speed)
        return self._result(t, best.offset_m, best.distance_m, True, "acquired",
                            f"acquired at km {best.distance_m / 1000:.3f}")

    def track(self, times: Sequence, lats: Sequence[float], lons: Sequence[float],
              speeds: Sequence[float] | None = None) -> list[TrackResult]:
        """Feed many fixes in order; one result each."""
        if speeds is None:
            return [self.update(t, a, b) for t, a, b in zip(times, lats, lons)]
        return [self.update(t, a, b, v) for t, a, b, v in zip(times, lats, lons, speeds)]
