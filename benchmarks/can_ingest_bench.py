"""A race day of CAN frames at the bus's real rate through ``strategist ingest can``'s path:
candump log -> reader -> DBC decode and map -> records -> the service's runtime (validated,
recorded to MCAP, fsync'd). Goal: faster than real time by 50x or more.

The bus: the example DBC (configs/bridges/solar-car.dbc) at the rates of BUS_HZ below,
about 2000 frames/s (BMS, four MPPTs, motor controller, GNSS, pitot, IMU, driver
controls), 08:00-17:00 of one driving day along the embedded route at 80 km/h. The log
is written once (numpy; a few GB) and kept with ``--keep``; each run reads it from the
page cache. Prints one JSON object: the median of ``--repeats`` runs.

    python benchmarks/can_ingest_bench.py [--hours 9] [--repeats 3] [--keep /tmp/race-day.log]
"""

from __future__ import annotations

import argparse
import datetime as dt
import json
import logging
import statistics
import sys
import tempfile
import time
from pathlib import Path

import cantools
import numpy as np

ROOT = Path(__file__).resolve().parents[1]
DBC = ROOT / "configs" / "bridges" / "solar-car.dbc"
MAP = ROOT / "configs" / "bridges" / "can-map.toml"

BUS_HZ = {  # message -> frames per second (unmapped ones too: what a car's bus carries)
    "BMS_Status": 10, "BMS_Cells_1": 90, "BMS_Cells_2": 90, "BMS_Temperatures": 40,
    "MPPT1_Power": 20, "MPPT2_Power": 20, "MPPT3_Power": 20, "MPPT4_Power": 20,
    "MC_Velocity": 100, "MC_Power": 100, "MC_Temperatures": 10, "MC_PhaseCurrent": 200,
    "GPS_Position": 10, "GPS_Motion": 10, "Aero_Pitot": 50,
    "IMU_Accel": 500, "IMU_Gyro": 500, "Driver_Controls": 240,
}
START_UTC = dt.datetime(2025, 8, 24, 22, 30, tzinfo=dt.timezone.utc)  # 08:00 ACST, the second day
SPEED_KMH = 80.0
POOL = 64
"""Distinct payloads per message for the signals that only jitter (encoded by cantools once)."""


def _defaults(message) -> dict[str, float]:
    """Mid-range values of every signal (jittered below)."""
    out = {}
    for s in message.signals:
        lo = s.minimum if s.minimum is not None else 0.0
        hi = s.maximum if s.maximum is not None else 1.0
        out[s.name] = lo + 0.4 * (hi - lo)
    return out


def _pool(message, rng) -> list[str]:
    base = _defaults(message)
    out = []
    for _ in range(POOL):
        values = {}
        for s in message.signals:
            span = (s.maximum - s.minimum) if s.maximum is not None and s.minimum is not None else 1.0
            values[s.name] = base[s.name] + 0.05 * span * rng.uniform(-1, 1)
        out.append(message.encode(values).hex().upper())
    return out


def write_race_day(path: Path, hours: float, seed: int = 1) -> int:
    """The candump log of ``hours`` of driving; returns its frame count."""
    from strategist.model.route import load_route

    route = load_route()
    db = cantools.database.load_file(str(DBC))
    rng = np.random.default_rng(seed)
    messages = {name: db.get_message_by_name(name) for name in BUS_HZ}
    ids = {n: (f"{m.frame_id:08X}" if m.is_extended_frame else f"{m.frame_id:03X}") for n, m in messages.items()}
    pools = {n: _pool(m, rng) for n, m in messages.items()}
    t0 = START_UTC.timestamp()
    total_s = hours * 3600.0
    frames = 0
    chunk_s = 60.0
    bms, gps, vel = messages["BMS_Status"], messages["GPS_Position"], messages["MC_Velocity"]
    with open(path, "w") as f:
        for start in np.arange(0.0, total_s, chunk_s):
            times, texts = [], []
            for k, (name, hz) in enumerate(BUS_HZ.items()):
                n = int(round(chunk_s * hz))
                t = start + (np.arange(n) + 0.001 * k) / hz + rng.uniform(0, 2e-4, n)  # a little jitter
                if name == "BMS_Status":  # SoC falls through the day
                    payload = [bms.encode({**_defaults(bms), "SOC": 95 - 50 * x / total_s}).hex().upper() for x in t]
                elif name == "GPS_Position":
                    pos = [route.position_at(SPEED_KMH / 3.6 * x) for x in t]
                    payload = [gps.encode({"Latitude": float(a), "Longitude": float(b)}).hex().upper() for a, b in pos]
                elif name == "MC_Velocity":
                    payload = [vel.encode({"MotorRPM": 800, "VehicleVelocity": SPEED_KMH / 3.6 + 0.2 * j,
                                           "Odometer": 1000}).hex().upper() for j in rng.uniform(-1, 1, n)]
                else:
                    pool = pools[name]
                    payload = [pool[j] for j in rng.integers(0, POOL, n)]
                times.append(t)
                texts.extend(f"{ids[name]}#{p}" for p in payload)
            t = np.concatenate(times)
            order = np.argsort(t, kind="stable")
            f.write("".join(f"({t0 + t[i]:.6f}) can0 {texts[i]}\n" for i in order))
            frames += len(order)
    return frames


def ingest_once(path: Path, log_dir: Path) -> dict:
    """One pass of the log through the bridge into a fresh in-process service runtime."""
    from service.runtime import ServiceRuntime
    from service.settings import ServiceSettings
    from strategist.cli._ingest import _RuntimeSink
    from telemetry.bridges import Delivery, Tally, read_map
    from telemetry.bridges.canbus import CanDecoder, load_dbc
    from telemetry.bridges.canlog import frames_from_log

    runtime = ServiceRuntime(ServiceSettings(log_dir=log_dir, replan_on_start=False), require_tokens=False)
    try:
        tally = Tally()
        decoder = CanDecoder(load_dbc(DBC), read_map(MAP, "can"), tally, str(DBC))
        delivery = Delivery(_RuntimeSink(runtime), tally, batch_records=500)
        t = time.perf_counter()
        feed, put = decoder.feed, delivery.put
        for t_s, key, data in frames_from_log(path, tally, decoder.wanted):
            rec = feed(t_s, key, data)
            if rec is not None:
                put([rec])
        delivery.close(drain=True)
        wall = time.perf_counter() - t
        return {"wall_s": wall, **decoder.counts(), **delivery.counts(),
                "telemetry_count": runtime.estimator.count}
    finally:
        runtime.close()


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--hours", type=float, default=9.0, help="driving hours (default 9: 08:00-17:00)")
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--keep", type=Path, help="write the log here (reused if it exists) instead of a temp file")
    args = p.parse_args(argv)
    logging.basicConfig(level=logging.ERROR)
    with tempfile.TemporaryDirectory() as tmp:
        path = args.keep or Path(tmp) / "race-day.log"
        t = time.perf_counter()
        if not path.exists():
            write_race_day(path, args.hours)
        made_s = time.perf_counter() - t
        size = path.stat().st_size
        runs = [ingest_once(path, Path(tmp) / f"logs-{i}") for i in range(args.repeats)]
    walls = [r["wall_s"] for r in runs]
    bus_s = args.hours * 3600.0
    median = statistics.median(walls)
    first = runs[0]
    out = {
        "benchmark": "can_ingest", "bus_hours": args.hours, "frames": first["frames"],
        "bus_frames_per_s": round(first["frames"] / bus_s), "mapped_frames": first["decoded"],
        "records": first["records"], "accepted": first["accepted"], "telemetry_count": first["telemetry_count"],
        "refused": first.get("refused", 0), "undecodable": first.get("undecodable", 0),
        "repeats": args.repeats, "wall_s_median": round(median, 1), "wall_s": [round(w, 1) for w in walls],
        "us_per_frame": round(1e6 * median / first["frames"], 2),
        "times_real_time": round(bus_s / median, 1), "times_real_time_range": [round(bus_s / max(walls), 1),
                                                                                round(bus_s / min(walls), 1)],
        "goal_times_real_time": 50, "log_written_s": round(made_s, 1),
        "log_bytes": size,
    }
    print(json.dumps(out))
    return 0 if out["times_real_time"] >= 50 else 1


if __name__ == "__main__":
    sys.exit(main())
