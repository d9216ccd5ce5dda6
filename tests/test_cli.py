"""The CLI contract of ``strategist plan``: JSON fields, exit codes, messages."""

from __future__ import annotations

import json
import subprocess
import sys

import pytest

from strategist.config import default_config

STRATEGIST = [sys.executable, "-m", "strategist.cli"]


def _run(*args, timeout=600):
    return subprocess.run([*STRATEGIST, *args], capture_output=True, text=True, timeout=timeout)


def test_plan_json_contract(tmp_path):
    out, png = tmp_path / "plan.json", tmp_path / "plan.png"
    r = _run("plan", "--json", "--step-km", "6", "--out", str(out), "--plot", str(png))
    assert r.returncode == 0, r.stderr
    d = json.loads(r.stdout)  # stdout is exactly one JSON object
    for key in ("status", "driving_time_h", "finish_time", "average_speed_kmh", "min_soc", "final_soc",
                "solve_time_s", "iterations", "step_km", "segments", "control_stops", "camps",
                "constant_speed_baseline_h", "forward_check"):
        assert key in d, key
    assert d["status"] == "optimal" and d["step_km"] == 6.0
    assert d["finish_time"].endswith("+09:30")
    assert {"name", "km", "arrival", "soc_arrival"} <= set(d["control_stops"][0])
    assert {"day", "km", "soc"} <= set(d["camps"][0])
    assert {"clock_error_pct", "max_soc_error"} <= set(d["forward_check"])
    assert json.loads(out.read_text())["totals"]["driving_time_h"] == d["driving_time_h"]
    assert png.read_bytes()[:4] == b"\x89PNG"
    assert "nlp: solving" in r.stderr  # progress goes to stderr


@pytest.mark.parametrize("args, match", [
    (["--vehicle", "no-such-car.toml"], "no-such-car.toml: file not found"),
    (["--step-km", "0.1"], "step_km"),
    (["--route", "no-such-route.csv"], "no-such-route.csv"),
])
def test_bad_input_exits_2_without_traceback(args, match):
    r = _run("plan", *args)
    assert r.returncode == 2
    assert match in r.stderr and "Traceback" not in r.stderr


def test_malformed_config_names_the_field(tmp_path):
    text = default_config("vehicle").read_text().replace("efficiency = 0.254", "efficiency = 25.4")
    p = tmp_path / "car.toml"
    p.write_text(text)
    r = _run("plan", "--vehicle", str(p))
    assert r.returncode == 2 and "array.efficiency" in r.stderr and str(p) in r.stderr


def test_time_infeasible_exits_3_and_says_why(tmp_path):
    text = default_config("event").read_text().replace("last_day = 2025-08-31", "last_day = 2025-08-26")
    p = tmp_path / "short.toml"
    p.write_text(text)
    r = _run("plan", "--event", str(p), "--json")
    assert r.returncode == 3
    d = json.loads(r.stdout)
    assert d["status"] == "infeasible" and "speed limits" in d["message"]
    assert "finish needs" in r.stderr


def test_energy_infeasible_exits_3_and_says_where(tmp_path):
    text = default_config("vehicle").read_text().replace("area_m2 = 6.0", "area_m2 = 1.0")
    p = tmp_path / "small-array.toml"
    p.write_text(text)
    r = _run("plan", "--vehicle", str(p), "--step-km", "10", "--json")
    assert r.returncode == 3, r.stderr
    d = json.loads(r.stdout)
    assert d["status"] == "infeasible"
    # Refused before IPOPT (the slowest drive in time is far below the floor), saying where.
    assert "below the floor 0.15 from km" in d["message"] and "h of driving windows remain" in d["message"]
    assert d["iterations"] is None  # nothing solved
