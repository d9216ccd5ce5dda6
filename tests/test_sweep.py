"""`strategist sweep`: study files checked up front, cases on Dask (1 or 2 workers, the same
results), a case that kills its worker recorded as failed, resume without rework."""

from __future__ import annotations

import datetime as dt
import json
import os
import sys
from pathlib import Path

import pytest

from strategist.cli import main
from strategist.errors import InputError
from strategist.studies import load_study, run_study
from strategist.studies.results import FAILED, ResultsStore

STUDY = """\
mode = "plan"
[base]
step_km = 10.0
[vary]
"vehicle.battery.energy_j" = [1.08e7, 1.4e7]
"event.start" = [2025-08-24T08:30:00, 2025-08-26T08:30:00]
"""


def _write(tmp_path: Path, text: str, name: str = "study.toml") -> Path:
    p = tmp_path / name
    p.write_text(text)
    return p


def _sweep(capsys, *argv) -> tuple[int, dict | None, str]:
    code = main(["sweep", *map(str, argv), "--json", "--quiet"])
    cap = capsys.readouterr()
    return code, (json.loads(cap.out) if cap.out.strip() else None), cap.err


def _rows(out: Path) -> list[dict]:
    import pyarrow.parquet as pq

    return pq.read_table(out / "results.parquet").to_pylist()


# ------------------------------------------------------------------ study files
def test_a_vehicle_with_tables_is_a_study_base(tmp_path):
    """A vehicle TOML naming table files (CSV next to it) is read with its tables: each
    case's car carries them, and a varied scalar leaves them in place."""
    from strategist.config import load_vehicle

    car = Path(__file__).resolve().parents[1] / "configs" / "vehicles" / "challenger-4m2.toml"
    study = load_study(_write(tmp_path, f'mode = "plan"\n[base]\nvehicle = "{car}"\nstep_km = 10.0\n[vary]\n'
                                        '"vehicle.battery.energy_j" = [1.8e7, 2.0e7]\n'))
    want = load_vehicle(car)
    assert want.array.table is not None
    for case, energy in zip(study.cases, (1.8e7, 2.0e7)):
        assert case.vehicle.battery.energy_j == energy
        assert case.vehicle.array.table.columns == want.array.table.columns


def test_cases_are_every_combination_with_toml_types(tmp_path):
    study = load_study(_write(tmp_path, STUDY))
    assert study.mode == "plan" and study.keys == ("vehicle.battery.energy_j", "event.start")
    assert len(study.cases) == 4
    starts = [c.values["event.start"] for c in study.cases]
    assert all(isinstance(s, dt.datetime) for s in starts)
    assert [c.vehicle.battery.energy_j for c in study.cases] == [1.08e7, 1.08e7, 1.4e7, 1.4e7]
    assert [c.event.start for c in study.cases] == starts
    assert all(c.settings == {"step_km": 10.0} for c in study.cases)
    # the case ids are stable, and change with anything the result depends on
    again = load_study(_write(tmp_path, STUDY, "again.toml"))
    assert [c.case_id for c in again.cases] == [c.case_id for c in study.cases]
    changed = load_study(_write(tmp_path, STUDY.replace("step_km = 10.0", "step_km = 8.0"), "changed.toml"))
    assert not {c.case_id for c in changed.cases} & {c.case_id for c in study.cases}


def test_options_by_name_paths_relative_to_the_study(tmp_path):
    (tmp_path / "cfg").mkdir()
    ev = Path(__file__).resolve().parents[1] / "configs" / "events" / "bwsc-2023.toml"
    (tmp_path / "cfg" / "oct.toml").write_text(ev.read_text())
    study = load_study(_write(tmp_path, 'mode = "race"\n[base]\nevent = "cfg/oct.toml"\ntelemetry-hz = 0.2\n'
                                        '[vary]\n"weather.seed" = [1, 2, 3]\nstep_km = [8, 10]\n'))
    assert len(study.cases) == 6 and study.cases[0].event.name == "BWSC 2023"
    assert study.cases[0].race == {"replan": "event", "seed": 1, "driver_noise": 0.0, "telemetry_hz": 0.2}
    assert [c.settings["step_km"] for c in study.cases[:2]] == [8, 10]


def test_input_files_travel_as_bytes_and_are_built_once_per_worker(tmp_path):
    from strategist.studies import cases

    embedded = Path(__file__).resolve().parents[1] / "configs" / "routes" / "stuart-highway.toml"
    (tmp_path / "my-route.toml").write_text(embedded.read_text())
    study = load_study(_write(tmp_path, STUDY.replace("[vary]", 'route = "my-route.toml"\n[vary]')))
    ref = study.cases[0].files["route"]
    assert ref.name == "my-route.toml" and study.files[ref.sha256] == tmp_path / "my-route.toml"
    data = {"route": (tmp_path / "my-route.toml").read_bytes()}
    (tmp_path / "my-route.toml").unlink()  # a worker on another machine has only the bytes
    cases.clear_cache()
    routes = [cases.case_inputs(c, data)[2] for c in study.cases]
    assert cases.BUILDS["route"] == 1 and all(r is routes[0] for r in routes)
    assert routes[0].length_m == pytest.approx(3000e3, rel=1e-3)  # to the finish line


@pytest.mark.parametrize("text, named, why", [
    ('[vary]\n"vehicle.batery.energy_j" = [1e7]\n', "vehicle.batery.energy_j", "unknown field 'batery'"),
    ('[vary]\n"vehicle.battery.energy_j" = ["big"]\n', "vehicle.battery.energy_j", "valid number"),
    ('[vary]\n"vehicle.battery.energy_j" = [1e7, -1.0]\n', "vehicle.battery.energy_j", "greater than 0"),
    ('[vary]\n"event.start" = [2025-09-20T08:30:00]\n', "event.start", "before the start"),
    ('[vary]\n"vehicle.battery.energy_j" = 1e7\n', "vehicle.battery.energy_j", "list of values"),
    ('[vary]\n"vehicle.battery.energy_j" = []\n', "vehicle.battery.energy_j", "empty list"),
    ('[vary]\n"vehicle.battery.energy_j" = [1e7, 1e7]\n', "vehicle.battery.energy_j", "listed twice"),
    ('[vary]\n"weather.seed" = [1, 2]\n', "weather.seed", "race"),
    ('[vary]\n"wether.seed" = [1, 2]\n', "wether.seed", "unknown key"),
    ('mode = "race"\n[vary]\n"weather.seed" = [1.5]\n', "weather.seed", "integer"),
    ('[base]\nstep_km = "ten"\n[vary]\n"event.start" = [2025-08-24T08:30:00]\n', "base.step_km", "number"),
    ('[base]\nstep_km = 0.1\n[vary]\n"event.start" = [2025-08-24T08:30:00]\n', "base.step_km", "greater than"),
    ('[base]\nstepkm = 10\n[vary]\n"event.start" = [2025-08-24T08:30:00]\n', "base.stepkm", "unknown option"),
    ('[vary]\nmax_iterations = [5, 100]\n', "max_iterations", "greater than or equal to 10"),
    ('mode = "race"\n[vary]\ntolerance = [1e-6]\n', "tolerance", "plan\" only"),
    ('[base]\nforecast = "nowhere.json"\n[vary]\n"event.start" = [2025-08-24T08:30:00]\n', "base.forecast",
     "file not found"),
    ('[base]\nreplan = "daily"\n[vary]\n"event.start" = [2025-08-24T08:30:00]\n', "base.replan", "race"),
    ('mode = "optimise"\n[vary]\n"event.start" = [2025-08-24T08:30:00]\n', "mode", "plan"),
    ('extra = 1\n[vary]\n"event.start" = [2025-08-24T08:30:00]\n', "extra", "unknown key"),
    ('[base]\nstep_km = 10.0\n', "vary", "missing [vary]"),
    ('[vary]\n', "vary", "empty"),
    ('[vary\n"event.start" = [1]\n', "study.toml", "not valid TOML"),
])
def test_bad_study_files_are_exit_2_naming_the_key(tmp_path, capsys, text, named, why):
    study = _write(tmp_path, text)
    code, out, err = _sweep(capsys, study, "--out", tmp_path / "out")
    assert code == 2, err
    assert out is None and "Traceback" not in err
    assert named in err and why in err, err
    assert not (tmp_path / "out").exists()  # nothing ran


def test_results_are_written_atomically_as_cases_finish(tmp_path):
    study = load_study(_write(tmp_path, STUDY))
    store = ResultsStore(tmp_path, study, flush_every=2)
    on_disk = []
    for i, case in enumerate(study.cases[:3]):
        store.add(case, {"status": "optimal", "driving_time_h": 41.0 + i})
        on_disk.append(len(_rows(tmp_path)) if (tmp_path / "results.parquet").exists() else 0)
    assert on_disk == [0, 2, 2]  # every second case
    store.save()
    rows = _rows(tmp_path)
    assert [r["driving_time_h"] for r in rows] == [41.0, 42.0, 43.0]
    assert rows[0]["event.start"] == study.cases[0].values["event.start"]  # TOML types survive
    assert [p.name for p in tmp_path.iterdir() if p.name.endswith(".tmp")] == []
    # another study's results in the same directory are refused, not mixed
    other = load_study(_write(tmp_path, STUDY.replace("1.4e7", "1.6e7"), "other.toml"))
    with pytest.raises(InputError, match="not in this study"):
        ResultsStore(tmp_path, other)


# ------------------------------------------------------------------ on Dask
@pytest.fixture(scope="module")
def one_worker(tmp_path_factory):
    """The 4-case study on a LocalCluster of one worker (the reference)."""
    d = tmp_path_factory.mktemp("sweep1")
    study = _write(d, STUDY)
    code = main(["sweep", str(study), "--out", str(d / "out"), "--workers", "1", "--json", "--quiet"])
    return d, code


def test_two_workers_give_the_results_of_one(one_worker, tmp_path, capsys):
    d, code1 = one_worker
    assert code1 == 0
    code, out, err = _sweep(capsys, d / "study.toml", "--out", tmp_path / "out2", "--workers", "2")
    assert code == 0, err
    assert out["cases"] == 4 and out["ok"] == 4 and out["failed"] == 0 and out["workers"] == 2
    assert out["scheduler"] == "LocalCluster" and out["statuses"] == {"optimal": 4}
    assert 1 <= out["input_builds"] <= 2  # the route once per worker, not once per case
    one, two = _rows(d / "out"), _rows(tmp_path / "out2")
    assert [r["case_id"] for r in one] == [r["case_id"] for r in two]
    assert [r["status"] for r in one] == [r["status"] for r in two] == ["optimal"] * 4
    for a, b in zip(one, two):
        assert b["driving_time_h"] == pytest.approx(a["driving_time_h"], rel=1e-6)
        assert a["vehicle.battery.energy_j"] == b["vehicle.battery.energy_j"]
        assert 35 < a["driving_time_h"] < 48 and a["finish_time"].startswith("2025-08-")
        assert a["min_soc"] == pytest.approx(0.15, abs=0.01) and a["wall_s"] > 0
    assert {r["worker"] for r in two} == {"0", "1"} and {r["worker"] for r in one} == {"0"}
    # a bigger pack is faster on the same dates; a later start has more sun (late August)
    t = {(r["vehicle.battery.energy_j"], r["event.start"].day): r["driving_time_h"] for r in one}
    assert t[(1.4e7, 24)] < t[(1.08e7, 24)] and t[(1.08e7, 26)] < t[(1.08e7, 24)]
    assert (tmp_path / "out2" / "summary.png").stat().st_size > 10_000


def test_resume_skips_the_cases_already_done(one_worker, capsys):
    d, _ = one_worker
    before = _rows(d / "out")
    code, out, err = _sweep(capsys, d / "study.toml", "--out", d / "out", "--workers", "1")
    assert code == 0, err
    assert out["skipped"] == 4 and out["ran"] == 0 and out["workers"] == 0 and out["scheduler"] is None
    assert _rows(d / "out") == before


def _crash_on_first_case(case, data, race_fn):
    """The first case kills the worker process running it (as a segfault or the OOM killer
    would); the others stand in for a plan (this test is about the runner, not the plans)."""
    if case.index == 0:
        os._exit(13)
    return _stand_in(case, data, race_fn)


def _stand_in(case, data, race_fn):
    return {"status": "optimal", "driving_time_h": 40.0 + case.index, "min_soc": 0.15}


def test_a_case_that_kills_its_worker_is_failed_and_the_study_goes_on(tmp_path):
    """On an existing cluster (--scheduler) that tries a case once more after its worker
    dies: the case is recorded as failed with why, the others finish, and a rerun with
    retry_failed (--retry-failed) runs only that one."""
    import cloudpickle
    import dask
    from distributed import LocalCluster

    cloudpickle.register_pickle_by_value(sys.modules[__name__])  # the workers cannot import this test module
    study = load_study(_write(tmp_path, STUDY.replace("1.4e7]", "1.4e7, 1.6e7]")))  # 6 cases
    with dask.config.set({"distributed.scheduler.allowed-failures": 1}):
        cluster = LocalCluster(n_workers=2, threads_per_worker=1, processes=True, dashboard_address=None,
                               silence_logs=50)
    try:
        report = run_study(study, tmp_path / "out", scheduler=cluster.scheduler_address, progress=False,
                           case_fn=_crash_on_first_case)
        assert report.cases == 6 and report.failed == 1 and report.ok == 5 and report.workers == 2
        assert report.scheduler == cluster.scheduler_address
        rows = _rows(tmp_path / "out")
        assert rows[0]["status"] == FAILED and "worker died" in rows[0]["message"]
        assert "2 times" in rows[0]["message"], rows[0]["message"]
        assert [r["status"] for r in rows[1:]] == ["optimal"] * 5
        assert [r["driving_time_h"] for r in rows[1:]] == [41.0, 42.0, 43.0, 44.0, 45.0]
        again = run_study(study, tmp_path / "out", scheduler=cluster.scheduler_address, progress=False,
                          case_fn=_crash_on_first_case)
        assert again.ran == 0 and again.skipped == 6  # a failed case is a result until asked to retry
        retried = run_study(study, tmp_path / "out", scheduler=cluster.scheduler_address, progress=False,
                            case_fn=_stand_in, retry_failed=True)
        assert retried.ran == 1 and retried.skipped == 5 and retried.failed == 0
        after = _rows(tmp_path / "out")
        assert after[0]["status"] == "optimal" and after[1:] == rows[1:]
    finally:
        cluster.close()


@pytest.mark.slow
def test_race_mode_runs_closed_loop_races(tmp_path, capsys):
    study = _write(tmp_path, 'mode = "race"\n[base]\nstep_km = 10.0\ntelemetry_hz = 0.1\nreplan = "daily"\n'
                             '[vary]\n"weather.seed" = [1, 2]\n')
    code, out, err = _sweep(capsys, study, "--out", tmp_path / "out", "--workers", "2")
    assert out is not None, err
    rows = _rows(tmp_path / "out")
    assert [r["weather.seed"] for r in rows] == [1, 2]
    assert all(r["status"] in ("finished", "did_not_finish") for r in rows), rows
    assert all(isinstance(r["finished"], bool) and r["min_soc"] is not None for r in rows)
    assert code == 0


def _ensemble_file(tmp_path: Path, factors) -> Path:
    from ensemble_fixtures import openmeteo_ensemble
    from forecast_fixtures import SyntheticWeather, route_sites
    from strategist.model.route import load_route

    body = openmeteo_ensemble(SyntheticWeather(), route_sites(load_route(), 1000.0), "2025-08-23", 9, factors)
    p = tmp_path / "ensemble.json"
    p.write_text(json.dumps(body))
    return p


def test_race_mode_takes_each_member_of_an_ensemble_as_the_truth(tmp_path, capsys):
    """A Monte-Carlo race study over an ensemble: the loop plans on the ensemble, the
    truth is one member per case; a dark member is a slower race than a bright one (the
    same loop, the same car), each row says its member."""
    import numpy as np

    factors = np.array([[0.5] * 9, [1.0] * 9])  # a dark week and the clear one
    _ensemble_file(tmp_path, factors)
    _write(tmp_path, 'name = "two days of BWSC 2025"\ntimezone = "Australia/Darwin"\nstart = 2025-08-24T08:30:00\n'
                     'last_day = 2025-08-31\nstart_soc = 0.95\nfinish_km = 900.0\n'
                     '[[control_stops]]\nname = "Katherine"\nkm = 319.0\n'
                     '[[control_stops]]\nname = "Daly Waters"\nkm = 586.0\n', "short.toml")  # a test's race
    study = _write(tmp_path, 'mode = "race"\n[base]\nstep_km = 10.0\ntelemetry_hz = 0.1\nreplan = "daily"\n'
                             'event = "short.toml"\nforecast = "ensemble.json"\n[vary]\ntruth_member = [0, 1]\n')
    code, out, err = _sweep(capsys, study, "--out", tmp_path / "out", "--workers", "1")
    assert out is not None, err
    rows = _rows(tmp_path / "out")
    assert [r["truth_member"] for r in rows] == [0, 1]
    assert all(r["finished"] for r in rows), rows
    assert rows[0]["driving_time_h"] > rows[1]["driving_time_h"]
    assert code == 0


@pytest.mark.parametrize("text, why", [
    ('[base]\nforecast = "ensemble.json"\n[vary]\ntruth_member = [0]\n', "race"),
    ('mode = "race"\n[vary]\ntruth_member = [0]\n', "ensemble forecast file"),
    ('mode = "race"\n[base]\nforecast = "ensemble.json"\ntruth = "ensemble.json"\n[vary]\ntruth_member = [0]\n',
     "give one"),
    ('mode = "race"\n[base]\nforecast = "ensemble.json"\n[vary]\ntruth_member = [-1]\n', "index"),
])
def test_truth_member_is_checked_before_anything_runs(tmp_path, text, why):
    import numpy as np

    _ensemble_file(tmp_path, np.ones((2, 9)))
    with pytest.raises(InputError, match=why) as exc:
        load_study(_write(tmp_path, text))
    assert "truth_member" in str(exc.value)


def test_a_truth_member_the_ensemble_lacks_fails_its_case_saying_why(tmp_path, capsys):
    import numpy as np

    _ensemble_file(tmp_path, np.ones((2, 9)))
    study = _write(tmp_path, 'mode = "race"\n[base]\nstep_km = 10.0\ntelemetry_hz = 0.1\nreplan = "daily"\n'
                             'forecast = "ensemble.json"\n[vary]\ntruth_member = [5]\n')
    code, out, err = _sweep(capsys, study, "--out", tmp_path / "out", "--workers", "1")
    rows = _rows(tmp_path / "out")
    assert rows[0]["status"] == FAILED and "2 members (0 to 1), not 5" in rows[0]["message"], rows
    assert code != 0
