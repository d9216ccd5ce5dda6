"""Prometheus metrics of one service instance (its own registry, so tests can run many).

Names follow Prometheus' conventions: base units in the name (``_seconds``, ``_meters``,
``_meters_per_second``; a 0..1 quantity ``_ratio``), counters ``_total``. Counters and
histograms are updated where things happen; the race's figures (plan age and status,
target speed, SoC against the plan, telemetry age) are read from the runtime at each
scrape (:meth:`Metrics.watch`), so they are never stale. The Grafana dashboard
``configs/grafana/strategist.json`` reads them (docs/DISPLAYS.md).
"""

from __future__ import annotations

from prometheus_client import CollectorRegistry, Counter, Gauge, Histogram, generate_latest
from prometheus_client.core import GaugeMetricFamily

__all__ = ["Metrics"]


class Metrics:
    def __init__(self):
        self.registry = r = CollectorRegistry()
        self.telemetry_accepted = Counter("strategist_telemetry_accepted", "Telemetry records accepted", registry=r)
        self.telemetry_duplicates = Counter("strategist_telemetry_duplicates", "Repeated telemetry records ignored",
                                            registry=r)
        self.telemetry_refused = Counter("strategist_telemetry_refused",
                                         "Telemetry records refused (in the future, off the route)", registry=r)
        self.requests_rejected = Counter("strategist_requests_rejected", "Requests refused as bad input",
                                         ["endpoint"], registry=r)
        self.ingest_seconds = Histogram("strategist_telemetry_ingest_seconds", "Time to validate, record and fsync",
                                        buckets=(0.001, 0.0025, 0.005, 0.01, 0.025, 0.05, 0.1, 0.25, 1.0), registry=r)
        self.replans = Counter("strategist_replans", "Re-plans finished", ["status", "warm"], registry=r)
        self.solve_seconds = Histogram("strategist_solve_seconds", "NLP solve time of re-plans",
                                       buckets=(0.25, 0.5, 1, 2, 5, 10, 30, 60, 120), registry=r)
        # Was strategist_plan_driving_time_hours: Prometheus wants base units.
        self.plan_driving_s = Gauge("strategist_plan_driving_time_seconds", "Driving time of the current plan",
                                    registry=r)
        self.replan_pending = Gauge("strategist_replan_pending", "Re-plan requests waiting", registry=r)
        self.replan_running = Gauge("strategist_replan_running", "1 while a re-plan is solving", registry=r)
        self.requests_timed_out = Counter("strategist_requests_timed_out",
                                          "Requests answered 503 at their deadline (request_deadline_s)", registry=r)
        self._watched = False

    def watch(self, runtime) -> None:
        """Export the race's figures of ``runtime`` (a ServiceRuntime) at each scrape (once)."""
        if not self._watched:
            self.registry.register(_RaceCollector(runtime))
            self._watched = True

    def render(self) -> bytes:
        return generate_latest(self.registry)


def _gauge(name: str, doc: str, value: float | None):
    return None if value is None else GaugeMetricFamily(name, doc, value=value)


class _RaceCollector:
    """The served plan, its advice here and now, and the newest telemetry, read per scrape."""

    def __init__(self, runtime):
        self.runtime = runtime

    def describe(self):
        return []  # names are fixed (below); describing would run collect at registration

    def collect(self):
        rt = self.runtime
        now = rt.clock()
        st = rt.state()
        kmh = 1 / 3.6
        out = [
            _gauge("strategist_soc_ratio", "Measured state of charge, 0..1", st.soc),
            _gauge("strategist_speed_meters_per_second", "Measured speed", None if st.speed_kmh is None
                   else st.speed_kmh * kmh),
            _gauge("strategist_distance_meters", "Estimated distance along the route", None if st.distance_km is None
                   else st.distance_km * 1000.0),
            _gauge("strategist_telemetry_last_timestamp_seconds", "Measurement time of the newest telemetry record "
                   "(Unix)", None if st.time is None else st.time.timestamp()),
            _gauge("strategist_telemetry_age_seconds", "How far behind the service clock the newest telemetry "
                   "record is (ingestion lag: radio, bridge, service)",
                   None if st.time is None else (now - st.time).total_seconds()),
        ]
        rec = rt.plan
        if rec is not None:
            out.append(_gauge("strategist_plan_age_seconds", "Age of the served plan",
                              (now - rec.created_at).total_seconds()))
            status = GaugeMetricFamily("strategist_plan_status", "1 for the served plan's status", labels=["status"])
            status.add_metric([rec.status], 1.0)
            out.append(status)
            try:
                advice = rt.advice()
            except LookupError:  # a plan without speeds
                advice = None
            if advice is not None:
                target, planned = advice.get("target_speed_kmh"), advice.get("planned_soc")
                out += [
                    _gauge("strategist_target_speed_meters_per_second", "The plan's target speed here and now",
                           None if target is None else target * kmh),
                    _gauge("strategist_plan_soc_ratio", "The plan's state of charge here (0..1)", planned),
                    _gauge("strategist_plan_stale", "1 when the served plan is stale (refused re-plan, old)",
                           1.0 if advice.get("stale") else 0.0),
                ]
        for metric in out:
            if metric is not None:
                yield metric
