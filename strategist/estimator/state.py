"""Race-state estimation from telemetry (do-mpc's "estimator" role).

Telemetry records arrive in bursts, retried, out of order and duplicated. The estimator
keeps the newest state: distance along the route (GPS through the route matcher, or
the car's own distance), SoC and speed, whether the car is parked and why (the night, a
control stop, or just stopped), and which control stops are behind it. It is
deterministic: the same records in the same order give the same state, which is what
lets the service rebuild it from its flight log after a restart.
"""

from __future__ import annotations

import datetime as dt
from collections import deque
from dataclasses import dataclass, field

import numpy as np
import pandas as pd

from strategist.estimator.learning import LearnedModel, ModelLearner
from strategist.estimator.nowcast import ArraySamples
from strategist.estimator.tracker import RouteTracker
from strategist.model.problem import PlanningProblem

__all__ = ["Measurement", "RaceEstimator", "RaceState", "IngestResult", "record_key"]

STOP_PASSED_KM = 0.05
"""A car moving this far past a control stop's place has left it (the stop is served)."""
CHECKPOINTS_KEPT = 200
"""Driving checkpoints a race state carries (4 days of them at 50 km)."""
SOC_CONFIRM_S = 60.0
SOC_CONFIRM_RECORDS = 3
SOC_CONFIRM_TOLERANCE = 0.03
"""A SoC reading is confirmed by at least this many records over this long, each within
this of it (one reading, a glitch, is not)."""


def record_key(rec) -> tuple:
    """A measurement's identity for de-duplication (a :class:`Measurement` or the service's
    telemetry record): a retried record is the same record; one differing only in its
    power readings is another measurement, not a retry."""
    return (rec.time, rec.lat, rec.lon, rec.distance_km, rec.speed_kmh, rec.soc, rec.battery_power_w,
            rec.array_power_w, rec.battery_current_a, rec.battery_voltage_v, rec.motor_power_w, rec.air_speed_kmh)


@dataclass(frozen=True)
class Measurement:
    """One measurement from the car, as the estimator takes it (the service's
    ``telemetry.TelemetryRecord`` is the same record, validated at the HTTP boundary)."""

    time: dt.datetime
    """When the car measured it (timezone-aware)."""
    speed_kmh: float
    soc: float
    """State of charge, 0..1."""
    lat: float | None = None
    lon: float | None = None
    distance_km: float | None = None
    """Distance along the route, if the car knows it (else matched from lat/lon)."""
    battery_power_w: float | None = None
    """The pack's terminal power, W (positive: discharging)."""
    array_power_w: float | None = None
    """The array's (MPPTs') output power, W."""
    battery_current_a: float | None = None
    """The pack's current, A (positive: discharging)."""
    battery_voltage_v: float | None = None
    """The pack's terminal voltage, V."""
    motor_power_w: float | None = None
    """The motor controller's input power, W (negative: regen); no standing load in it."""
    air_speed_kmh: float | None = None
    """The car's speed through the air, head-on (a pitot or anemometer on the car), km/h."""

    def key(self) -> tuple:
        return record_key(self)


@dataclass(frozen=True)
class RaceState:
    """The estimated state of the race at an instant."""

    time: pd.Timestamp
    """Wall-clock instant (timezone-aware)."""
    distance_m: float
    soc: float
    speed_ms: float = 0.0
    parked: bool = False
    at_stop: int | None = None
    """Index (event order) of the control stop the car is parked at, if any."""
    stop_arrival: pd.Timestamp | None = None
    stops_served: int = 0
    """How many control stops, in route order, are behind the car."""
    array_samples: ArraySamples | None = None
    """Array power measured while driving lately (the sun nowcast's input)."""
    model: LearnedModel | None = None
    """The car and the sun as learned from the telemetry so far (None: not learning)."""
    checkpoints: tuple[tuple[float, float, float], ...] = ()
    """(epoch s, distance m, SoC) every ``risk_calibration_step_km`` driven, oldest first
    (the last :data:`CHECKPOINTS_KEPT`): what the plans' SoC errors are measured at."""


@dataclass
class IngestResult:
    duplicate: bool = False
    late: bool = False
    """Older than the newest record: kept in the log, not used for the state."""
    position_rejected: str | None = None
    arrivals: list[str] = field(default_factory=list)
    """The control stops this record found the car arrived at (by name)."""


APPROXIMATE_ROUTE_ACCURACY_M = 15000.0
"""How far off the embedded default route a real road's fix may be: such a fix is placed on
the route (and flagged by the service), not refused. A surveyed route keeps RaceEstimator's 5 km."""
APPROXIMATE_TRACKER_NOISE_M = 500.0
"""The GPS tracker's position noise on the default route: its along-route error, not the GPS's."""


class RaceEstimator:
    """The newest race state from a stream of telemetry records.

    Parameters
    ----------
    problem : PlanningProblem
        Route, event, calendar and grid of the race.
    stop_radius_m : float
        A car stopped within this distance of a control stop's km is at that stop.
    parked_speed_kmh, parked_after_s : float
        Slower than this for that long is parked.
    off_route_m : float
        A position farther than this from the route is bad input (the service answers
        422); nearer than this but implausible, the tracker rejects it quietly.
    tracker_noise_m, tracker_offset_m : float
        The GPS tracker's position noise and the offset beyond which it rejects a fix
        (:class:`~strategist.estimator.tracker.RouteTracker`); a route only known to some
        km (the embedded default) takes fixes that far off.
    """

    @classmethod
    def for_route(cls, problem: PlanningProblem) -> RaceEstimator:
        """The estimator for the problem's route: on the approximate embedded default route a
        real road's fix is placed on it (within its accuracy), a surveyed route keeps the
        tight checks. The library's loop, the service and replay all take this one, so
        they place the car alike."""
        from strategist.config import is_default_config

        if not is_default_config("route", problem.route.source):
            return cls(problem)
        est = cls(problem, off_route_m=APPROXIMATE_ROUTE_ACCURACY_M, tracker_offset_m=APPROXIMATE_ROUTE_ACCURACY_M,
                  tracker_noise_m=APPROXIMATE_TRACKER_NOISE_M)
        est.approximate_route = True
        return est

    def __init__(self, problem: PlanningProblem, *, stop_radius_m: float = 1500.0, parked_speed_kmh: float = 1.0,
                 parked_after_s: float = 60.0, off_route_m: float = 5000.0,
                 tracker_noise_m: float = 15.0, tracker_offset_m: float = 300.0):
        self.problem = problem
        self.stop_radius_m = stop_radius_m
        self.parked_speed_kmh = parked_speed_kmh
        self.parked_after_s = parked_after_s
        self.off_route_m = off_route_m
        self.approximate_route = False
        """The route is only known to some km (:meth:`for_route`): fixes off it are placed."""
        self.tracker = RouteTracker(problem.route, noise_m=tracker_noise_m, max_offset_m=tracker_offset_m)
        cal = problem.calendar
        # Epoch seconds of the driving windows: checked for every record, so a lookup.
        self._opens = np.array([o.timestamp() for o in cal.opens])
        self._closes = np.array([c.timestamp() for c in cal.closes])
        self._stop_km = np.array([problem.grid.node_m[k] for k in problem.grid.stop_nodes]) / 1000.0
        self._seen: set = set()
        self._socs: deque[tuple[float, float]] = deque()
        """(epoch s, SoC) of the records of the last SOC_CONFIRM_S and one before them."""
        self.count = 0
        self.rejected = 0
        self.last_rejection: str | None = None
        self.time: pd.Timestamp | None = None
        self.distance_m: float | None = None
        self.soc: float | None = None
        self.speed_kmh: float | None = None
        self._stopped_since: pd.Timestamp | None = None
        self.at_stop: int | None = None
        self.stop_arrival: pd.Timestamp | None = None
        self.stops_served = 0
        # (epoch s, distance m, array power W) while driving, the nowcast's last hours.
        self._array: deque[tuple[float, float, float]] = deque()
        self._array_window_s = problem.settings.nowcast_window_h * 3600.0
        self._checkpoints: deque[tuple[float, float, float]] = deque(maxlen=CHECKPOINTS_KEPT)
        self._checkpoint_step_m = problem.settings.risk_calibration_step_km * 1000.0
        s = problem.settings
        self.learner: ModelLearner | None = (ModelLearner(problem.route, problem.vehicle, problem.weather, s)
                                             if s.learn_car or s.learn_sun else None)
        """The car's and the sun's parameters, learned from the same records."""

    # ------------------------------------------------------------ validation
    def check(self, rec) -> tuple[str, str] | None:
        """(field, reason) if a record is bad input the service must refuse; None if fine."""
        # A record within the tolerance of a route vertex is within it of the route: one
        # k-d tree query; the projections only for one that may be off it (this runs for
        # every record on the ingestion path).
        if rec.lat is not None and self.tracker.index.vertex_distance_m(rec.lat, rec.lon) > self.off_route_m:
            offset = self.tracker.index.nearest(rec.lat, rec.lon).offset_m
            if offset > self.off_route_m:
                return "lat", (f"position ({rec.lat:.5f}, {rec.lon:.5f}) is {offset / 1000:.1f} km from the route "
                               f"(more than {self.off_route_m / 1000:.1f} km): wrong coordinates, or swapped lat/lon?")
        if rec.distance_km is not None and rec.distance_km * 1000.0 > self.problem.route.length_m + self.off_route_m:
            return "distance_km", (f"{rec.distance_km} km is beyond the end of the route "
                                   f"({self.problem.route.length_m / 1000:.1f} km)")
        return None

    # ------------------------------------------------------------ ingestion
    def ingest(self, rec) -> IngestResult:
        """Take one (already validated) record."""
        out = IngestResult()
        key = rec.key()
        if key in self._seen:
            out.duplicate = True
            return out
        self._seen.add(key)
        self.count += 1
        t = pd.Timestamp(rec.time)
        if self.time is not None and t <= self.time:
            out.late = True
            return out
        distance = self.distance_m
        if rec.distance_km is not None:
            distance = rec.distance_km * 1000.0
        elif rec.lat is not None:
            tr = self.tracker.update(t.timestamp(), rec.lat, rec.lon, rec.speed_kmh / 3.6)
            if tr.accepted:
                distance = tr.distance_m
            else:
                self.rejected += 1
                self.last_rejection = f"{t.isoformat()}: {tr.reason}"
                out.position_rejected = tr.reason
        self.time, self.soc, self.speed_kmh = t, rec.soc, rec.speed_kmh
        self._socs.append((t.timestamp(), float(rec.soc)))
        while len(self._socs) > SOC_CONFIRM_RECORDS and self._socs[1][0] <= t.timestamp() - SOC_CONFIRM_S:
            self._socs.popleft()
        if distance is not None:
            self.distance_m = float(distance)
        self._update_stops(t, out)
        self._record_array(t, rec)
        self._record_checkpoint(t, rec)
        if self.learner is not None:
            self.learner.add(t.timestamp(), self.distance_m, rec, moving=not (self.parked or self.parked_for_night))
        return out

    def _update_stops(self, t: pd.Timestamp, out: IngestResult) -> None:
        if self.distance_m is None:
            return
        if self.speed_kmh is not None and self.speed_kmh < self.parked_speed_kmh:
            self._stopped_since = self._stopped_since or t
        else:
            self._stopped_since = None
        km = self.distance_m / 1000.0
        g = self.problem.grid
        # Stops the car has left behind count as served (whether it stopped or not).
        while (self.stops_served < len(self._stop_km)
               and km > self._stop_km[self.stops_served] + self.stop_radius_m / 1000):
            if self.at_stop == self.stops_served:
                self.at_stop, self.stop_arrival = None, None
            self.stops_served += 1
        j = self.stops_served
        near = j < len(self._stop_km) and abs(km - self._stop_km[j]) * 1000 <= self.stop_radius_m
        if near and self.parked:
            if self.at_stop != j:
                self.at_stop, self.stop_arrival = j, self._stopped_since
                out.arrivals.append(g.stop_names[j])
        elif self.at_stop is not None and not self.parked and km > self._stop_km[self.at_stop] + STOP_PASSED_KM:
            # It drove off past the stop: served (the MPC plans from its departure until
            # then). A car that only moves up to the stop (a camp short of it, at the close)
            # is still there: its stop time is still to serve.
            self.stops_served = max(self.stops_served, self.at_stop + 1)
            self.at_stop, self.stop_arrival = None, None

    def _record_array(self, t: pd.Timestamp, rec) -> None:
        """Keep the array power of driving records (parked, the panel is tilted to the
        sun: not the driving model's geometry) over the nowcast window."""
        if rec.array_power_w is None or self.distance_m is None or rec.speed_kmh < 5.0 or self.parked_for_night \
                or self._array_window_s <= 0:  # a window of 0: no nowcast
            return
        now = t.timestamp()
        self._array.append((now, self.distance_m, float(rec.array_power_w)))
        while self._array and self._array[0][0] < now - self._array_window_s:
            self._array.popleft()

    def _record_checkpoint(self, t: pd.Timestamp, rec) -> None:
        """Keep the SoC each ``risk_calibration_step_km`` the car drives."""
        if self.distance_m is None or rec.speed_kmh < 5.0 or self.parked:
            return
        if self._checkpoints and self.distance_m < self._checkpoints[-1][1] + self._checkpoint_step_m:
            return
        self._checkpoints.append((t.timestamp(), self.distance_m, float(rec.soc)))

    # ------------------------------------------------------------ state
    @property
    def parked(self) -> bool:
        if self._stopped_since is None or self.time is None:
            return False
        return (self.time - self._stopped_since).total_seconds() >= self.parked_after_s or self.parked_for_night

    @property
    def parked_for_night(self) -> bool:
        """Outside the driving windows, after the start."""
        if self.time is None:
            return False
        t = self.time.timestamp()
        d = int(np.searchsorted(self._opens, t, side="right")) - 1
        return d >= 0 and not t < self._closes[d]

    def parked_reason(self) -> str | None:
        if self.time is None:
            return None
        if self.distance_m is not None and self.problem.grid.node_m[-1] - self.distance_m < 50.0:
            return "finished"
        if self.time < self.problem.calendar.start:
            return "before-start"
        if self.parked_for_night:
            return "night"
        if self.at_stop is not None:
            return "control-stop"
        if self.parked:
            return "stopped"
        return None

    def soc_confirmed(self) -> bool:
        """Whether the newest SoC is borne out by the records before it: at least
        SOC_CONFIRM_RECORDS readings spanning SOC_CONFIRM_S, all within
        SOC_CONFIRM_TOLERANCE of it."""
        if self.soc is None or len(self._socs) < SOC_CONFIRM_RECORDS:
            return False
        t0, t1 = self._socs[0][0], self._socs[-1][0]
        return t1 - t0 >= SOC_CONFIRM_S and all(abs(q - self.soc) <= SOC_CONFIRM_TOLERANCE for _, q in self._socs)

    def new_forecast(self, weather) -> None:
        """The plans believe ``weather`` from now on (the learner's sun bias is of it)."""
        if self.learner is not None:
            self.learner.new_forecast(weather)

    def learned(self) -> LearnedModel | None:
        """What the records so far teach of the car and the sun (None: not learning)."""
        if self.learner is None:
            return None
        self.learner.update()
        return self.learner.estimate()

    def race_state(self) -> RaceState | None:
        if self.time is None or self.distance_m is None or self.soc is None:
            return None
        return RaceState(time=self.time, distance_m=self.distance_m, soc=self.soc,
                         speed_ms=(self.speed_kmh or 0.0) / 3.6, parked=self.parked or self.parked_for_night,
                         at_stop=self.at_stop, stop_arrival=self.stop_arrival, stops_served=self.stops_served,
                         array_samples=self._array_samples(), model=self.learned(),
                         checkpoints=tuple(self._checkpoints))

    def _array_samples(self) -> ArraySamples | None:
        if not self._array:
            return None
        t, s, p = (np.array(c) for c in zip(*self._array))
        return ArraySamples(t, s, p)

    def snapshot(self) -> dict:
        """The state as the service reports it (fields of telemetry.StateRecord)."""
        cal = self.problem.calendar
        return {
            "time": None if self.time is None else self.time.to_pydatetime(),
            "distance_km": None if self.distance_m is None else self.distance_m / 1000.0,
            "soc": self.soc,
            "speed_kmh": self.speed_kmh,
            "parked": bool(self.parked or self.parked_for_night),
            "parked_reason": self.parked_reason(),
            "at_stop": None if self.at_stop is None else self.problem.grid.stop_names[self.at_stop],
            "stops_served": self.stops_served,
            "race_clock_h": None if self.time is None else cal.clock_at(self.time) / 3600.0,
            "telemetry_count": self.count,
            "rejected_count": self.rejected,
            "last_rejection": self.last_rejection,
            "learned": None if (model := self.learned()) is None else model.to_json(),
        }
