"""Recorded CAN traffic for the bridge tests, made from the example DBC the docs use
(configs/bridges/solar-car.dbc): a car driving at constant speed along the route, every
message at its own rate, encoded by cantools and written by python-can's own log writers
(candump .log, ASC, BLF). :class:`Drive` is the truth the frames were made from, so a
test compares what the bridge decodes with what was sent, not with what it printed."""

from __future__ import annotations

import datetime as dt
from dataclasses import dataclass
from pathlib import Path

import can
import cantools

ROOT = Path(__file__).resolve().parents[1]
DBC = ROOT / "configs" / "bridges" / "solar-car.dbc"
CAN_MAP = ROOT / "configs" / "bridges" / "can-map.toml"

RATES_HZ = {  # mapped (configs/bridges/can-map.toml) and unmapped messages
    "BMS_Status": 10, "MC_Velocity": 20, "MC_Power": 10, "GPS_Position": 5, "Aero_Pitot": 5,
    "MPPT1_Power": 5, "MPPT2_Power": 5, "MPPT3_Power": 5, "MPPT4_Power": 5,
    "BMS_Cells_1": 10, "IMU_Accel": 50, "MC_Temperatures": 2,
}
UNMAPPED = ("BMS_Cells_1", "IMU_Accel", "MC_Temperatures")
MPPT_W = (180.0, 181.0, 182.5, 183.0)
PACK_CURRENT_A = 8.0
MOTOR_W = 900.0
HEADWIND_MS = 2.0


@dataclass
class Drive:
    """The car the frames describe: ``speed_kmh`` from route metre ``start_m`` at ``t0``."""

    route: object
    t0: dt.datetime
    speed_kmh: float = 60.0
    start_m: float = 0.0
    soc0: float = 0.95
    soc_per_s: float = 2e-5

    def soc(self, t_s: float) -> float:
        return self.soc0 - self.soc_per_s * (t_s - self.t0.timestamp())

    def pack_voltage(self, t_s: float) -> float:
        return round(100.0 + 20.0 * self.soc(t_s), 2)

    def position(self, t_s: float) -> tuple[float, float]:
        s = self.start_m + self.speed_kmh / 3.6 * (t_s - self.t0.timestamp())
        lat, lon = self.route.position_at(s)
        return float(lat), float(lon)


def _values(name: str, drive: Drive, t_s: float) -> dict[str, float]:
    v_ms = drive.speed_kmh / 3.6
    if name == "BMS_Status":
        return {"SOC": 100 * drive.soc(t_s), "PackVoltage": drive.pack_voltage(t_s), "PackCurrent": PACK_CURRENT_A,
                "MaxCellTemp": 35, "Flags": 0}
    if name == "MC_Velocity":
        return {"MotorRPM": 800, "VehicleVelocity": v_ms, "Odometer": 1000}
    if name == "MC_Power":
        return {"BusVoltage": 118.0, "BusCurrent": 7.6, "InputPower": MOTOR_W}
    if name == "GPS_Position":
        lat, lon = drive.position(t_s)
        return {"Latitude": lat, "Longitude": lon}
    if name == "Aero_Pitot":
        return {"AirSpeed": v_ms + HEADWIND_MS, "StaticPressure": 98000}
    if name.startswith("MPPT"):
        return {"InputVoltage": 110.0, "InputCurrent": 1.7, "OutputVoltage": 120.0,
                "OutputPower": MPPT_W[int(name[4]) - 1]}
    if name == "BMS_Cells_1":
        return {"Cell1": 3.9, "Cell2": 3.91, "Cell3": 3.92, "Cell4": 3.93}
    if name == "IMU_Accel":
        return {"AccelX": 0.01 * ((t_s * 50) % 7), "AccelY": 0.0, "AccelZ": 1.0}
    return {"MotorTemp": 60.0, "HeatsinkTemp": 45.0}


def drive_frames(drive: Drive, seconds: float, *, truncated: int = 0, soc_unset: int = 0) -> list[can.Message]:
    """Every message of RATES_HZ for ``seconds``, in time order; halfway through,
    ``truncated`` BMS_Status frames cut to 4 bytes (they do not decode) and ``soc_unset``
    with SOC 0xFFFF (655.35 %, outside the DBC's [0|100]) take the place of good ones."""
    db = cantools.database.load_file(str(DBC))
    t0 = drive.t0.timestamp()
    out = []
    for k, (name, hz) in enumerate(RATES_HZ.items()):
        msg = db.get_message_by_name(name)
        phase = 0.001 * k  # messages do not all go at the same instant
        for i in range(int(seconds * hz)):
            t = t0 + phase + i / hz
            out.append(can.Message(timestamp=t, arbitration_id=msg.frame_id, is_extended_id=msg.is_extended_frame,
                                   data=msg.encode(_values(name, drive, t)), channel="can0"))
    out.sort(key=lambda m: m.timestamp)
    bms = db.get_message_by_name("BMS_Status").frame_id
    middle = [i for i, m in enumerate(out) if m.arbitration_id == bms]
    middle = middle[len(middle) // 2:]
    for j, i in enumerate(middle[:truncated + soc_unset]):
        data = bytearray(out[i].data)
        if j < truncated:
            data = data[:4]
        else:
            data[0:2] = b"\xff\xff"
        out[i] = can.Message(timestamp=out[i].timestamp, arbitration_id=bms, is_extended_id=False, data=bytes(data),
                             channel="can0")
    return out


def write_log(frames: list[can.Message], path: Path) -> Path:
    """``frames`` in the format of ``path``'s suffix (.log candump -L, .asc, .blf), written by python-can."""
    with can.Logger(str(path)) as writer:
        for m in frames:
            writer.on_message_received(m)
    return path
