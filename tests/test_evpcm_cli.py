"""``strategist evpcm``: JSON fields, exit codes and messages (its 5 s budget, issue 3, is a benchmark figure)."""

from __future__ import annotations

import json
import subprocess
import sys

import pytest

from strategist.cli import main

FIELDS = ("problem", "method", "status", "e0_j", "distance_m", "final_time_s", "final_energy_j", "peak_speed_ms",
          "cruise_speed_ms", "solve_time_s", "forward_check")


def run_json(capsys, *argv):
    code = main(["evpcm", *argv, "--json"])
    out = capsys.readouterr().out
    return code, json.loads(out)


def test_range_json(capsys):
    code, out = run_json(capsys, "range", "--e0-j", "1e4", "--method", "parametric")
    assert code == 0
    assert set(FIELDS) <= set(out)
    assert out["problem"] == "range" and out["method"] == "parametric" and out["status"] == "optimal"
    assert out["distance_m"] == pytest.approx(387.30, abs=0.01)
    assert out["cruise_speed_ms"] == pytest.approx(out["peak_speed_ms"])
    fc = out["forward_check"]
    assert abs(fc["distance_error_m"]) < 1e-6 and abs(fc["energy_error_j"]) < 1e-3
    assert out["vehicle"].startswith("Toyota COMS")


def test_time_json_closed_form(capsys):
    code, cf = run_json(capsys, "time", "--distance-m", "2000", "--e0-j", "1e8", "--vmax-ms", "28",
                        "--method", "closed-form")
    assert code == 0 and cf["details"]["policy"] == "42" and cf["cruise_speed_ms"] == 28.0
    assert cf["final_time_s"] == pytest.approx(2000 / 28 + 0.7, rel=1e-12)
    code, relaxed = run_json(capsys, "time", "--distance-m", "2000", "--e0-j", "1e8", "--vmax-ms", "inf",
                             "--method", "parametric")
    assert code == 0 and relaxed["vmax_ms"] is None and relaxed["peak_speed_ms"] > 28.0


def test_text_output(capsys):
    assert main(["evpcm", "range", "--e0-j", "5e3", "--method", "parametric"]) == 0
    out = capsys.readouterr().out
    assert "range x(T)" in out and "forward check" in out


@pytest.mark.parametrize("argv, flag", [
    (["range", "--e0-j", "-5"], "--e0-j"),
    (["range", "--e0-j", "nan"], "--e0-j"),
    (["range", "--e0-j", "1e12"], "--e0-j"),
    (["time", "--distance-m", "-1", "--e0-j", "1e6"], "--distance-m"),
    (["time", "--distance-m", "100", "--e0-j", "1e6", "--vmax-ms", "0"], "--vmax-ms"),
    (["time", "--distance-m", "10", "--e0-j", "1e4", "--method", "closed-form"], "--method"),
])
def test_bad_input_exits_2_naming_the_flag(capsys, argv, flag):
    assert main(["evpcm", *argv]) == 2
    err = capsys.readouterr().err
    assert flag in err and "Traceback" not in err


def test_bad_vehicle_file_exits_2(capsys, tmp_path):
    bad = tmp_path / "car.toml"
    bad.write_text("name = 3\n")
    assert main(["evpcm", "range", "--e0-j", "1e4", "--vehicle", str(bad)]) == 2
    err = capsys.readouterr().err
    assert str(bad) in err and "Traceback" not in err


def test_infeasible_exits_3(capsys):
    assert main(["evpcm", "time", "--distance-m", "1000", "--e0-j", "1e4"]) == 3
    err = capsys.readouterr().err
    assert "range" in err and "Traceback" not in err


@pytest.mark.parametrize("argv", [
    ["range", "--e0-j", "1e3"],
    ["range", "--e0-j", "1e5"],
    ["time", "--distance-m", "2000", "--e0-j", "1e8", "--vmax-ms", "28"],
    ["time", "--distance-m", "2000", "--e0-j", "1e8"],
])
def test_cli_solves_in_a_fresh_process(argv):
    """As a user runs it: a fresh process, imports included."""
    done = subprocess.run([sys.executable, "-m", "strategist.cli", "evpcm", *argv, "--json"], capture_output=True,
                          text=True, timeout=60)
    assert done.returncode == 0, done.stderr
    out = json.loads(done.stdout)
    assert set(FIELDS) | {"grid_refinement"} <= set(out)
    assert out["status"] == "optimal" and out["method"] == "ocp"
    assert abs(out["grid_refinement"]["relative_change"]) < 1e-5
    if "--vmax-ms" in argv:  # policy (42) holds: the OCP must find it
        assert out["final_time_s"] == pytest.approx(2000 / 28 + 0.7, rel=1e-6)
