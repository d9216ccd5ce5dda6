"""Shared test fixtures.

Real route data lives in ../shared/data (no licence: read in place, never copied); tests
that need it skip cleanly when it is absent. Full-race plans take seconds each, so the
ones several tests inspect are computed once per session.
"""

from __future__ import annotations

import os
import warnings
from pathlib import Path

import pytest

SHARED_DATA = Path(os.environ.get("STRATEGIST_SHARED_DATA", Path(__file__).resolve().parents[2] / "shared" / "data"))
ROUTE_2017 = SHARED_DATA / "bwsc-route-2017.csv"
STOPS_2017 = SHARED_DATA / "bwsc-control-stops-2017.csv"

warnings.filterwarnings("ignore", category=RuntimeWarning, module="pvlib")


@pytest.fixture(scope="session")
def route_2017_path() -> Path:
    if not ROUTE_2017.is_file():
        pytest.skip(f"shared route data not found at {ROUTE_2017}")
    return ROUTE_2017


@pytest.fixture(scope="session")
def stops_2017_path() -> Path:
    if not STOPS_2017.is_file():
        pytest.skip(f"shared control-stop data not found at {STOPS_2017}")
    return STOPS_2017


@pytest.fixture(scope="session")
def defaults():
    """The embedded default event, vehicle and route."""
    from strategist.config import load_event, load_vehicle
    from strategist.model.route import load_route

    return load_event(), load_vehicle(), load_route()


@pytest.fixture(scope="session")
def default_plan(defaults):
    """The full race plan on the embedded defaults (3 km grid)."""
    from strategist.controller.mpc import plan_race

    event, vehicle, route = defaults
    return plan_race(event, vehicle, route)


@pytest.fixture(scope="module")
def broker(tmp_path_factory):
    """A Mosquitto broker per test module (tests/mqtt_helpers.py; skips where mosquitto is
    not installed). Imported here, not at the top: only the MQTT tests need paho."""
    from mqtt_helpers import Broker

    b = Broker(tmp_path_factory.mktemp("mosquitto"))
    yield b
    b.stop()
