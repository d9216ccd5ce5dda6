"""The CAN bridge: maps checked at start, recorded logs (candump, ASC, BLF written by
python-can from the example DBC) and python-can's virtual bus decoded into records that
match what was encoded, bad frames counted and never fatal."""

from __future__ import annotations

import datetime as dt
import json
import math
import threading
import time

import can
import pytest
from can_fixtures import (
    CAN_MAP,
    DBC,
    HEADWIND_MS,
    MOTOR_W,
    MPPT_W,
    PACK_CURRENT_A,
    RATES_HZ,
    UNMAPPED,
    Drive,
    drive_frames,
    write_log,
)

from strategist.cli import main
from strategist.errors import InputError
from strategist.model.route import load_route
from telemetry.bridges import Tally, parse_map, read_map
from telemetry.bridges.canbus import CanDecoder, load_dbc
from telemetry.bridges.canlog import frames_from_bus, frames_from_log, read_candump

T0 = dt.datetime(2025, 8, 23, 23, 0, tzinfo=dt.timezone.utc)
SECONDS = 20


@pytest.fixture(scope="module")
def drive():
    return Drive(load_route(), T0)


@pytest.fixture(scope="module")
def frames(drive):
    return drive_frames(drive, SECONDS, truncated=3, soc_unset=2)


def _metres(a: tuple[float, float], b: tuple[float, float]) -> float:
    dlat = math.radians(a[0] - b[0])
    dlon = math.radians(a[1] - b[1]) * math.cos(math.radians(a[0]))
    return 6371000.0 * math.hypot(dlat, dlon)


def _check_records(records: list[dict], drive: Drive) -> None:
    """Each record against the truth the frames were encoded from."""
    assert SECONDS - 3 <= len(records) <= SECONDS - 1  # one a second, the first a second in
    times = [dt.datetime.fromisoformat(r["time"]).timestamp() for r in records]
    assert all(b - a >= 1.0 for a, b in zip(times, times[1:]))
    for r, t in zip(records, times):
        # Values are the newest before the record's time: at most one frame period old.
        assert r["soc"] == pytest.approx(drive.soc(t), abs=1e-4 + drive.soc_per_s * 0.1)
        assert r["speed_kmh"] == pytest.approx(drive.speed_kmh, abs=0.036)  # 0.01 m/s steps
        assert r["air_speed_kmh"] == pytest.approx(drive.speed_kmh + 3.6 * HEADWIND_MS, abs=0.036)
        assert r["array_power_w"] == pytest.approx(sum(MPPT_W), abs=0.4)  # four MPPTs summed, 0.1 W steps
        assert r["motor_power_w"] == pytest.approx(MOTOR_W)
        assert r["battery_current_a"] == pytest.approx(PACK_CURRENT_A)
        assert r["battery_voltage_v"] == pytest.approx(drive.pack_voltage(t), abs=0.02)
        assert r["battery_power_w"] == pytest.approx(r["battery_current_a"] * r["battery_voltage_v"])
        # GPS at 5 Hz: the fix is at most 0.2 s (3.3 m at 60 km/h) behind.
        assert _metres((r["lat"], r["lon"]), drive.position(t)) < 5.0
        assert set(r) <= {"time", "lat", "lon", "speed_kmh", "soc", "battery_power_w", "array_power_w",
                          "battery_current_a", "battery_voltage_v", "motor_power_w", "air_speed_kmh"}


def _counts(stderr: str) -> dict:
    return json.loads(stderr.strip().splitlines()[-1])


@pytest.mark.parametrize("suffix", ["log", "asc", "blf"])
def test_recorded_log_to_records(tmp_path, drive, frames, suffix, capsys):
    log = write_log(frames, tmp_path / f"drive.{suffix}")
    out = tmp_path / "records.jsonl"
    assert main(["ingest", "can", "--dbc", str(DBC), "--map", str(CAN_MAP), "--log", str(log), "--out", str(out)]) == 0
    records = [json.loads(line) for line in out.read_text().splitlines()]
    _check_records(records, drive)
    counts = _counts(capsys.readouterr().err)
    unmapped = sum(int(SECONDS * RATES_HZ[n]) for n in UNMAPPED)
    assert counts["frames"] == len(frames)
    assert counts["unmapped"] == unmapped  # unmapped signals never reach a record
    assert counts["undecodable"] == 3 and counts["out_of_range"] == 2  # the injected bad frames, no more
    assert counts["decoded"] == len(frames) - unmapped - 3
    assert counts["records"] == counts["accepted"] == len(records)
    assert "incomplete" not in counts


def test_candump_reader_matches_python_can(tmp_path, frames):
    """Our candump reader yields what can.LogReader reads from the same file."""
    log = write_log(frames, tmp_path / "drive.log")
    with open(log, "a") as f:  # what candump also writes: an extended id, an empty frame, FD, remote, error
        f.write(f"({T0.timestamp() + 30:.6f}) can0 18FF0102#0102 R\n")
        f.write(f"({T0.timestamp() + 30.1:.6f}) can0 123# R\n")
        f.write(f"({T0.timestamp() + 30.2:.6f}) can0 124##1AABBCCDDEEFF0011\n")
        f.write(f"({T0.timestamp() + 30.3:.6f}) can0 125#R\n")
        f.write(f"({T0.timestamp() + 30.4:.6f}) can0 20000080#0000000000000000\n")
    ours = list(read_candump(log, tally := Tally()))
    theirs = [m for m in can.LogReader(log) if not m.is_error_frame and not m.is_remote_frame]
    assert len(ours) == len(theirs) == len(frames) + 3
    for (t, key, data), m in zip(ours, theirs):
        assert t == pytest.approx(m.timestamp, abs=1e-6)
        assert key == m.arbitration_id | ((1 << 29) if m.is_extended_id else 0)
        assert data == bytes(m.data)
    assert tally.counts["remote_frames"] == 1 and tally.counts["error_frames"] == 1


def test_bad_lines_are_counted_not_fatal(tmp_path, frames, capsys, caplog):
    log = write_log(frames[:400], tmp_path / "drive.log")
    text = log.read_text().splitlines(keepends=True)
    text[100:100] = ["garbage\n", "(1724454000.0) can0 62G#00\n", f"({T0.timestamp() + 9:.6f}) can0 620#ABC\n"]
    log.write_text("".join(text))
    assert main(["ingest", "can", "--dbc", str(DBC), "--map", str(CAN_MAP), "--log", str(log), "--out",
                 str(tmp_path / "r.jsonl")]) == 0
    err = capsys.readouterr().err
    assert _counts(err)["undecodable"] == 3
    assert "drive.log:101: not a candump frame" in caplog.text and "Traceback" not in err


def test_virtual_bus_live(drive, frames):
    """python-can's virtual bus: frames sent on one end decoded live on the other; the
    record time is the bus's receive time (map time source "log")."""
    channel = f"test-{time.monotonic_ns()}"
    rx = can.Bus(interface="virtual", channel=channel, receive_own_messages=False)
    tx = can.Bus(interface="virtual", channel=channel)
    tally = Tally()
    decoder = CanDecoder(load_dbc(DBC), read_map(CAN_MAP, "can"), tally, str(DBC))
    stop = threading.Event()
    records = []

    def run():
        for frame in frames_from_bus(rx, tally, stop, poll_s=0.05):
            rec = decoder.feed(*frame)
            if rec is not None:
                records.append(rec)

    worker = threading.Thread(target=run)
    worker.start()
    sent = 0
    try:
        # 3 s of the drive as fast as the bus takes it, the frames' own times kept relative.
        for m in frames:
            if m.timestamp - T0.timestamp() > 3.0:
                break
            tx.send(m)
            sent += 1
        deadline = time.time() + 10
        while decoder.frames < sent and time.time() < deadline:
            time.sleep(0.02)
    finally:
        stop.set()
        worker.join(5)
        rx.shutdown()
        tx.shutdown()
    assert decoder.frames == sent
    # Sent in well under a second of wall time: the receive times span less than a record period.
    assert len(records) <= 1
    assert decoder.assembler.sources and decoder.decoded > 0
    # A frame's value reached the assembler: the newest SoC is the truth's at 3 s.
    soc_index = next(i for i, s in enumerate(decoder.assembler.sources) if s.field == "soc")
    assert decoder.assembler._value[soc_index] == pytest.approx(drive.soc(T0.timestamp() + 2.9), abs=2e-4)


def test_virtual_bus_time_now(drive, frames):
    """``[time] source = "now"``: records are timed when decoded, so a log replayed makes
    records of today."""
    bmap = parse_map({**_map_toml(), "time": {"source": "now"}}, "can")
    decoder = CanDecoder(load_dbc(DBC), bmap, Tally(), str(DBC))
    t = time.time()
    recs = [r for m in frames for r in [decoder.feed(m.timestamp, m.arbitration_id | ((1 << 29) if m.is_extended_id
                                                                                     else 0), bytes(m.data))] if r]
    # Decoding 20 s of frames takes a fraction of a second: at most one record, timed now.
    assert len(recs) <= 1
    for r in recs:
        assert abs(r.time.timestamp() - t) < 30


def _map_toml() -> dict:
    import tomllib

    return tomllib.loads(CAN_MAP.read_text())


def test_map_names_a_signal_the_dbc_lacks(tmp_path, capsys):
    bad = tmp_path / "map.toml"
    bad.write_text(CAN_MAP.read_text().replace('signal = "SOC"', 'signal = "StateOfCharge"'))
    code = main(["ingest", "can", "--dbc", str(DBC), "--map", str(bad), "--log", str(tmp_path / "none.log"),
                 "--out", "-"])
    err = capsys.readouterr().err
    assert code == 2
    assert "StateOfCharge" in err and "BMS_Status" in err and str(DBC) in err and str(bad) in err
    assert "signals.soc" in err and "Traceback" not in err


def test_map_names_a_message_the_dbc_lacks():
    data = _map_toml()
    data["signals"]["motor_power_w"] = {"message": "MC_Bus", "signal": "InputPower"}
    with pytest.raises(InputError, match=r"MC_Bus.*solar-car.dbc.*signals.motor_power_w|signals.motor_power_w.*MC_Bus"):
        CanDecoder(load_dbc(DBC), parse_map(data, "can", "m.toml"), Tally(), str(DBC))


@pytest.mark.parametrize("edit, key", [
    (lambda d: d["signals"].update(state_of_charge={"message": "BMS_Status", "signal": "SOC"}),
     "signals.state_of_charge"),
    (lambda d: d["signals"]["soc"].update(scale="0.01"), "signals.soc.scale"),
    (lambda d: d["signals"]["soc"].update(scale=0), "signals.soc.scale"),
    (lambda d: d["signals"]["soc"].update(units="%"), "signals.soc.units"),
    (lambda d: d["signals"]["soc"].pop("signal"), "signals.soc.signal"),
    (lambda d: d["signals"].pop("soc"), "signals.soc"),
    (lambda d: d["signals"].pop("lon"), "signals.lon"),
    (lambda d: d["signals"]["array_power_w"][2].update(message=3), "signals.array_power_w[2].message"),
    (lambda d: d["time"].update(source="gps"), "time.source"),
    (lambda d: d["record"].update(period_s=-1), "record.period_s"),
    (lambda d: d.update(extra={}), "extra"),
])
def test_bad_map_names_the_key(edit, key):
    data = _map_toml()
    edit(data)
    with pytest.raises(InputError) as err:
        parse_map(data, "can", "map.toml")
    assert f"field '{key}'" in str(err.value) and "map.toml" in str(err.value)


def test_bad_toml_is_exit_2(tmp_path, capsys):
    bad = tmp_path / "map.toml"
    bad.write_text("[signals\nsoc = 1\n")
    assert main(["ingest", "can", "--dbc", str(DBC), "--map", str(bad), "--log", str(bad), "--out", "-"]) == 2
    err = capsys.readouterr().err
    assert str(bad) in err and "TOML" in err and "Traceback" not in err


def test_frames_from_log_unknown_format(tmp_path):
    path = tmp_path / "frames.xyz"
    path.write_text("nothing")
    with pytest.raises(InputError, match="frames.xyz"):
        list(frames_from_log(path, Tally()))


def test_log_into_the_service_in_process(tmp_path, frames, capsys):
    """No --url, no --out: the service's runtime in this process records the records in
    its flight log (--log-dir), as strategist serve would."""
    from telemetry import read_log

    log = write_log(frames, tmp_path / "drive.log")
    config = tmp_path / "service.toml"
    config.write_text("[service]\nstep_km = 6.0\nreplan_on_start = false\n")
    assert main(["ingest", "can", "--dbc", str(DBC), "--map", str(CAN_MAP), "--log", str(log), "--config",
                 str(config), "--log-dir", str(tmp_path / "logs")]) == 0
    counts = _counts(capsys.readouterr().err)
    logged = [m.message for m in read_log(tmp_path / "logs") if m.topic == "/telemetry"]
    assert counts["accepted"] == counts["records"] == len(logged) >= SECONDS - 3
    assert logged[0].time == T0 + dt.timedelta(seconds=1)


class _SmallService:
    """Takes at most ``limit`` records a request (a 413 above), like a service with a small max_body_bytes."""

    def __init__(self, limit: int):
        self.limit, self.requests, self.records = limit, [], []

    def send(self, records):
        from telemetry.bridges.sink import TooLarge

        self.requests.append(len(records))
        if len(records) > self.limit:
            raise TooLarge("too large")
        self.records.extend(records)
        return {"accepted": len(records), "duplicates": 0}


def test_delivery_splits_a_batch_the_service_finds_too_large(frames, drive):
    from telemetry.bridges import Delivery

    decoder = CanDecoder(load_dbc(DBC), read_map(CAN_MAP, "can"), Tally(), str(DBC))
    records = [r for m in frames if (r := decoder.feed(m.timestamp, m.arbitration_id | ((1 << 29) if m.is_extended_id
                                                                                         else 0), bytes(m.data)))]
    sink = _SmallService(limit=4)
    delivery = Delivery(sink, Tally(), batch_records=len(records), flush_s=0.05)
    acks = []
    delivery.put(records, ack=lambda: acks.append(1))
    delivery.close(drain=True, timeout_s=10)
    assert sink.records == records  # all of them, in order
    assert max(n for n in sink.requests if n <= 4) == 4 and acks == [1]
