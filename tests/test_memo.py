"""The on-disk memo of the sun's positions: what it reads back is what SPA computes, a torn
or foreign file is computed again, a cache that cannot be written is no error, and the
folder stays within its size."""

from __future__ import annotations

import os

import numpy as np
import pandas as pd

from strategist.model import solar
from strategist.model.memo import DiskMemo, points_key
from strategist.model.solarposition import spa_position


def _places(n=3000):
    times = pd.date_range("2025-08-24 08:00", periods=n, freq="min", tz="Australia/Darwin")
    return np.linspace(-12.5, -35.0, n), np.linspace(130.8, 138.6, n), times


def test_positions_from_disk_are_spa_and_a_torn_file_is_computed_again(tmp_path, monkeypatch):
    monkeypatch.setenv("STRATEGIST_CACHE", str(tmp_path))
    monkeypatch.setattr(solar, "_POSITIONS", solar.PointMemo())  # no in-process memo in the way
    lat, lon, times = _places()
    want = spa_position(lat, lon, times)[["apparent_zenith", "zenith", "azimuth"]]
    first = solar.solar_position(lat, lon, times)
    (path,) = (tmp_path / "sun").glob("*.npy")
    monkeypatch.setattr(solar, "_POSITIONS", solar.PointMemo())
    again = solar.solar_position(lat, lon, times)  # read from the file
    for got in (first, again):
        np.testing.assert_array_equal(got.to_numpy(), want.to_numpy())
        assert got.index.equals(times)
    path.write_bytes(path.read_bytes()[:100])  # torn
    monkeypatch.setattr(solar, "_POSITIONS", solar.PointMemo())
    np.testing.assert_array_equal(solar.solar_position(lat, lon, times).to_numpy(), want.to_numpy())
    assert path.stat().st_size > 100  # rewritten whole


def test_a_cache_that_cannot_be_written_is_no_error_and_the_folder_keeps_its_size(tmp_path, monkeypatch):
    ro = tmp_path / "ro"
    ro.mkdir()
    (ro / "cache").write_text("a file where the folder should be")
    monkeypatch.setenv("STRATEGIST_CACHE", str(ro / "cache"))
    memo = DiskMemo("sun", "v1")
    calls = []

    def compute():
        calls.append(1)
        return np.arange(3000.0)

    for _ in range(2):
        np.testing.assert_array_equal(memo.get(points_key(np.arange(3)), 3000, compute), np.arange(3000.0))
    assert len(calls) == 2  # computed each time, nothing stored, no error

    monkeypatch.setenv("STRATEGIST_CACHE", str(tmp_path / "small"))
    memo = DiskMemo("sun", "v1", max_bytes=3 * 3000 * 8 + 3 * 128)  # room for three arrays
    for i in range(6):
        memo.get(points_key(np.array([i])), 3000, lambda i=i: np.full(3000, float(i)))
        os.utime(memo._path(points_key(np.array([i]))), (1e9 + i, 1e9 + i))  # written in order
    left = sorted(np.load(f)[0] for f in (tmp_path / "small" / "sun").glob("*.npy"))
    assert left == [3.0, 4.0, 5.0]  # the oldest went first
    assert not list((tmp_path / "small" / "sun").glob("*.tmp"))
