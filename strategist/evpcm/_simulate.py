"""Controls as functions of time, and their forward simulation with a fine integrator.

The independent check of every EVPCM solution: its acceleration a(t) is driven through
eq. 4-6 (``x' = v``, ``v' = a``, ``e' = -P[a, v]`` of eq. 2) by SciPy's adaptive
eighth-order Runge-Kutta (DOP853) at tight tolerances, piece by piece so that no step
straddles a jump or kink of the control. It shares only eq. 2 with the solvers, not their
exact interval formulas or their grids.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ._model import EVPCMVehicle, battery_power_w

__all__ = ["PiecewiseLinearControl", "ForwardResult", "forward_simulate"]


@dataclass(frozen=True)
class PiecewiseLinearControl:
    """An acceleration a(t), m/s2: linear on each piece ``[breaks_s[i], breaks_s[i+1]]``
    from ``a_start[i]`` to ``a_end[i]``; it may jump between pieces."""

    breaks_s: np.ndarray
    a_start: np.ndarray
    a_end: np.ndarray

    def __post_init__(self):
        b = np.asarray(self.breaks_s, dtype=float)
        if b.ndim != 1 or len(b) != len(self.a_start) + 1 or len(self.a_start) != len(self.a_end):
            raise ValueError("a control needs n + 1 break times and n start / end accelerations")
        if np.any(np.diff(b) < 0):
            raise ValueError("control break times must not decrease")

    @property
    def final_time_s(self) -> float:
        return float(self.breaks_s[-1])

    @classmethod
    def concatenate(cls, durations_s, starts, ends) -> "PiecewiseLinearControl":
        """Pieces of the given durations, one after the other from t = 0."""
        breaks = np.concatenate([[0.0], np.cumsum(np.asarray(durations_s, dtype=float))])
        return cls(breaks, np.asarray(starts, dtype=float), np.asarray(ends, dtype=float))

    def __call__(self, t_s):
        """a(t), right-continuous at the breaks (the last piece's end value at t = T)."""
        t = np.asarray(t_s, dtype=float)
        i = np.clip(np.searchsorted(self.breaks_s, t, side="right") - 1, 0, len(self.a_start) - 1)
        h = np.diff(self.breaks_s)[i]
        s = np.where(h > 0, (t - self.breaks_s[i]) / np.where(h > 0, h, 1.0), 0.0)
        return self.a_start[i] + (self.a_end[i] - self.a_start[i]) * s


@dataclass(frozen=True)
class ForwardResult:
    """A simulated drive: samples along it and its end point."""

    time_s: np.ndarray
    distance_m: np.ndarray
    speed_ms: np.ndarray
    energy_j: np.ndarray
    final_time_s: float
    final_distance_m: float
    final_speed_ms: float
    final_energy_j: float
    min_energy_j: float
    min_speed_ms: float
    max_speed_ms: float
    evaluations: int


def forward_simulate(control: PiecewiseLinearControl, vehicle: EVPCMVehicle, e0_j: float, *,
                     rtol: float = 1e-11, samples_per_piece: int = 9) -> ForwardResult:
    """Drive ``control`` from rest with ``e0_j`` in the battery (eq. 4-7), with DOP853
    restarted at every break of the control."""
    from scipy.integrate import solve_ivp

    atol = np.array([1e-9, 1e-11, rtol * max(e0_j, 1.0)])
    y = np.array([0.0, 0.0, float(e0_j)])
    ts, ys, nfev = [np.array([0.0])], [y[:, None]], 0
    for t0, t1, a0, a1 in zip(control.breaks_s[:-1], control.breaks_s[1:], control.a_start, control.a_end):
        h = t1 - t0
        if h <= 0:
            continue

        def rhs(t, z, t0=t0, h=h, a0=a0, a1=a1):
            a = a0 + (a1 - a0) * (t - t0) / h
            return [z[1], a, -battery_power_w(a, z[1], vehicle)]

        t_eval = np.linspace(t0, t1, samples_per_piece)
        sol = solve_ivp(rhs, (t0, t1), y, method="DOP853", rtol=rtol, atol=atol, t_eval=t_eval)
        if not sol.success:  # pragma: no cover - DOP853 does not fail on polynomials
            raise RuntimeError(f"forward simulation failed at t = {t0:.6g} s: {sol.message}")
        nfev += sol.nfev
        y = sol.y[:, -1].copy()
        ts.append(sol.t[1:])
        ys.append(sol.y[:, 1:])
    t = np.concatenate(ts)
    x, v, e = np.concatenate(ys, axis=1)
    return ForwardResult(time_s=t, distance_m=x, speed_ms=v, energy_j=e, final_time_s=float(t[-1]),
                         final_distance_m=float(x[-1]), final_speed_ms=float(v[-1]), final_energy_j=float(e[-1]),
                         min_energy_j=float(e.min()), min_speed_ms=float(v.min()), max_speed_ms=float(v.max()),
                         evaluations=int(nfev))
