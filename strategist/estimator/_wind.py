"""The forecast's wind error, measured by the car: its air speed against its ground speed.

A car that sends its air speed (a pitot or an anemometer on it) measures the wind along
the road every second. What the forecast got wrong of it (a steady headwind a forecast
without wind lacks, a forecast's wind a few m/s off for a day) is a bias the plans can
take, as they take the sun's: :class:`WindBias` is a Kalman filter on its east and north
components, seen along each 10-minute bin's heading, persisting for about
``correlation_s`` (an Ornstein-Uhlenbeck state whose stationary spread is the prior's).
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

__all__ = ["WindBias", "along_unit"]

BIN_NOISE_MS = 0.5
"""A 10-minute bin's mean wind along the road, measured less true, 1-sigma, m/s (gusts,
the air speed sensor, the traffic's wake)."""
OUTLIER_Z = 6.0


def along_unit(heading_deg) -> np.ndarray:
    """(east, north) components of a unit tailwind on ``heading_deg`` (clockwise from
    north): the wind along the road is this dotted with the wind's (u, v); shape (..., 2)."""
    h = np.radians(np.asarray(heading_deg, dtype=float))
    return np.stack([np.sin(h), np.cos(h)], axis=-1)


class WindBias:
    """The wind's error (east, north; m/s) against the forecast's, learned from bins of the
    measured tailwind less the forecast's."""

    def __init__(self, prior_ms: float, correlation_s: float):
        self.prior_ms, self.correlation_s = float(prior_ms), float(correlation_s)
        self.x = np.zeros(2)
        self.P = np.eye(2) * self.prior_ms**2
        self.t: float | None = None
        self.rows = 0
        self.outliers = 0
        self.speed_ms = 0.0
        """Mean ground speed of the bins so far, m/s (what the car drives at)."""

    def predict(self, t: float) -> None:
        """Carry the bias to epoch second ``t``: it decays towards the forecast's wind."""
        if self.t is None:
            self.t = t
            return
        if t <= self.t:
            return
        phi = math.exp(-(t - self.t) / self.correlation_s)
        self.x *= phi
        self.P = phi * phi * self.P + (1.0 - phi * phi) * self.prior_ms**2 * np.eye(2)
        self.t = t

    def correct(self, t: float, tailwind_error_ms: float, heading_deg: float, speed_ms: float) -> None:
        """One bin: the measured tailwind less the forecast's (m/s) on ``heading_deg``, at
        a mean ground speed ``speed_ms``."""
        self.predict(t)
        h = along_unit(heading_deg)
        s = float(h @ self.P @ h) + BIN_NOISE_MS**2
        nu = tailwind_error_ms - float(h @ self.x)
        if abs(nu) > OUTLIER_Z * math.sqrt(s):
            self.outliers += 1
            return
        k = self.P @ h / s
        self.x = self.x + k * nu
        self.P = self.P - np.outer(k, h @ self.P)
        self.P = 0.5 * (self.P + self.P.T)
        self.rows += 1
        self.speed_ms += (speed_ms - self.speed_ms) / self.rows

    def carried(self, prior_ms: float, keep: float) -> "WindBias":
        """This error as the prior of a new forecast (of stationary spread ``prior_ms``):
        the bias kept as far as ``keep`` trusts a source to stay as wrong as it was (as the
        sun's bias, ``learn_sun_bias_carryover``), its uncertainty growing back towards the
        new prior; what the car measured stays measured."""
        out = WindBias(prior_ms, self.correlation_s)
        out.x = keep * self.x
        out.P = keep * keep * self.P + (1.0 - keep * keep) * prior_ms**2 * np.eye(2)
        out.t, out.rows, out.outliers, out.speed_ms = self.t, self.rows, self.outliers, self.speed_ms
        return out

    def ahead(self, heading_deg: np.ndarray, lead_s: float) -> tuple[np.ndarray, float]:
        """The tailwind error expected ``lead_s`` ahead on each of ``heading_deg`` (m/s) and
        its 1-sigma over them (m/s, the root mean square): the bias decayed by then, and
        what the wind may have changed meanwhile."""
        phi = math.exp(-max(lead_s, 0.0) / self.correlation_s)
        h = along_unit(heading_deg)
        mean = phi * (h @ self.x)
        var = phi * phi * np.einsum("ij,jk,ik->i", h, self.P, h) + (1.0 - phi * phi) * self.prior_ms**2
        return mean, float(math.sqrt(float(np.mean(var))))

    def state(self) -> dict[str, Any]:
        return {"x": self.x.tolist(), "P": self.P.tolist(), "t": self.t, "rows": self.rows,
                "outliers": self.outliers, "speed_ms": self.speed_ms}

    def load(self, state: dict[str, Any] | None) -> None:
        if not state:
            return
        self.x, self.P = np.asarray(state["x"], dtype=float), np.asarray(state["P"], dtype=float)
        self.t, self.rows, self.outliers = state["t"], int(state["rows"]), int(state["outliers"])
        self.speed_ms = float(state["speed_ms"])
