"""Prometheus metrics of one service instance (its own registry, so tests can run many)."""

from __future__ import annotations

from prometheus_client import CollectorRegistry, Counter, Gauge, Histogram, generate_latest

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
        self.plan_driving_h = Gauge("strategist_plan_driving_time_hours", "Driving time of the current plan",
                                    registry=r)
        self.replan_pending = Gauge("strategist_replan_pending", "Re-plan requests waiting", registry=r)
        self.replan_running = Gauge("strategist_replan_running", "1 while a re-plan is solving", registry=r)
        self.requests_timed_out = Counter("strategist_requests_timed_out",
                                          "Requests answered 503 at their deadline (request_deadline_s)", registry=r)

    def render(self) -> bytes:
        return generate_latest(self.registry)
