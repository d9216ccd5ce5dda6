"""A client of a running strategist service: telemetry and forecasts in, plans out
(over HTTP, with the service's tokens)."""

from __future__ import annotations

import time
from dataclasses import asdict

from strategist.errors import StrategistError
from strategist.estimator.state import Measurement
from strategist.plan import Plan
from telemetry import TelemetryRecord

__all__ = ["ServiceClient", "telemetry_record"]


def telemetry_record(m: Measurement) -> TelemetryRecord:
    """A measurement as the service's telemetry record."""
    return TelemetryRecord(**asdict(m))


class ServiceClient:
    """A running service over HTTP, as the closed loop's controller
    (:class:`strategist.simulator.closed_loop.Controller`: it plans on its own grid and
    schedule) and as a telemetry and forecast poster."""

    def __init__(self, url: str, token: str, read_token: str | None):
        import httpx

        self.url = url
        self.w = httpx.Client(base_url=url, headers={"Authorization": f"Bearer {token}"}, timeout=600)
        self.r = httpx.Client(base_url=url, headers={"Authorization": f"Bearer {read_token or token}"}, timeout=60)
        self.n = 0
        self.refused = 0
        """Records the service refused (each answered per record)."""
        self.last_refusal: str | None = None
        # Why the service has no plan is its own (GET /v1/plan's 404); not read here: the
        # closed loop reports "no answer" and raises SolverError.
        self.last_failure: str | None = None
        self.last_failure_kind: type[StrategistError] | None = None

    def _call(self, what: str, fn):
        """One request; a network or HTTP failure becomes a StrategistError (a message)."""
        import httpx

        try:
            return fn()
        except httpx.HTTPStatusError as exc:
            detail = exc.response.text[:300]
            raise StrategistError(f"the service at {self.url} refused {what}: HTTP {exc.response.status_code} "
                                  f"{detail}") from None
        except httpx.HTTPError as exc:
            raise StrategistError(f"cannot reach the service at {self.url} ({what}): {exc}") from None

    def _post(self, path: str, **kwargs):
        def send():
            resp = self.w.post(path, **kwargs)
            resp.raise_for_status()
            return resp

        return self._call(f"POST {path}", send)

    def upload_forecast(self, body) -> None:
        """Give the service the forecast the planner is to believe, and wait for its plan
        on it (the service re-plans on a forecast only if its schedule says so): wait=true
        answers within the solve time limit, else 202 and where to look."""
        self._post("/v1/forecast", json=body)
        r = self._post("/v1/replan", params={"wait": "true"})
        if r.status_code == 202:  # still solving: its outcome is at `poll`
            poll, deadline = r.json()["poll"], time.time() + 600
            while time.time() < deadline and self._call(f"GET {poll}", lambda: self.r.get(poll)).json()["status"] \
                    != "done":
                time.sleep(0.5)

    def current(self):
        r = self._call("GET /v1/plan", lambda: self.r.get("/v1/plan"))
        if r.status_code != 200:
            return None
        rec = r.json()
        return rec["plan_id"], Plan.from_dict(rec["plan"])

    def _last_replan(self) -> str | None:
        r = self._call("GET /v1/plan", lambda: self.r.get("/v1/plan"))
        last = r.json().get("last_replan") if r.status_code == 200 else None
        return None if last is None else last["plan_id"]

    def post(self, measurements):
        before, before_replan = self.current(), self._last_replan()
        r = self._post("/v1/telemetry", json=[telemetry_record(m).model_dump(mode="json") for m in measurements])
        answer = r.json()
        # Answered per record: a refused one (off the route, in the future) costs the
        # others nothing, and is said here.
        self.refused += answer.get("refused", 0)
        for res in answer.get("results", []):
            if res["status"] == "refused":
                self.last_refusal = f"record {res['index']}: {res['field']}: {res['reason']}"
        if not answer.get("replans_triggered", 0):
            return None
        deadline = time.time() + 600
        while time.time() < deadline:  # the service re-plans in the background
            now = self.current()
            if now is not None and (before is None or now[0] != before[0]):
                self.n += 1
                return now
            if before is not None and self._last_replan() not in (None, before_replan):
                return None  # re-planned, and refused the plan (it keeps serving ``before``)
            time.sleep(0.5)
        return None

    def replans(self) -> int:
        return self.n

    def learned(self) -> dict | None:
        r = self._call("GET /v1/state", lambda: self.r.get("/v1/state"))
        return r.json().get("learned") if r.status_code == 200 else None

    def close(self) -> None:
        self.w.close()
        self.r.close()
