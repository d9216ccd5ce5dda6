"""Every name a package or module lists in ``__all__`` is there (``from telemetry import *``
raised AttributeError while telemetry's ``__all__`` took in schema names it did not import)."""

from __future__ import annotations

import importlib
import pkgutil

import pytest

import service
import strategist
import telemetry
import telemetry.schemas


def _modules():
    for pkg in (strategist, service, telemetry):
        yield pkg.__name__
        yield from (m.name for m in pkgutil.walk_packages(pkg.__path__, pkg.__name__ + "."))


@pytest.mark.parametrize("name", list(_modules()))
def test_all_names_exist(name):
    mod = importlib.import_module(name)
    missing = [n for n in getattr(mod, "__all__", ()) if not hasattr(mod, n)]
    assert not missing, f"{name}.__all__ names what it does not define: {missing}"


def test_telemetry_exports_the_schemas():
    assert set(telemetry.schemas.__all__) <= set(telemetry.__all__)
    ns: dict = {}
    exec("from telemetry import *", ns)
    assert "TelemetryRecord" in ns and "TIME_PATTERN" in ns
