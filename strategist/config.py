"""Vehicle, event, route and planner settings: pydantic models and TOML loading.

Every loader reports a bad file as an :class:`~strategist.errors.InputError` that names
the file, the field (as a dotted path) and why it is wrong. Unknown fields are errors:
a misspelt parameter must never fall back silently to a default.
"""

from __future__ import annotations

import datetime as dt
import tomllib
from pathlib import Path
from typing import Annotated, Any, Literal
from zoneinfo import ZoneInfo, ZoneInfoNotFoundError

from pydantic import BaseModel, ConfigDict, Field, PrivateAttr, ValidationError, field_validator, model_validator
from pydantic_core import PydanticCustomError

from .errors import InputError

__all__ = [
    "VehicleConfig",
    "CorrectionConfig",
    "EventConfig",
    "RouteConfig",
    "PlannerSettings",
    "load_vehicle",
    "load_event",
    "load_route_config",
    "default_config",
    "format_validation_error",
    "read_toml",
    "validate_model",
    "StrictModel",
]

Positive = Annotated[float, Field(gt=0)]
Fraction = Annotated[float, Field(ge=0, le=1)]


class StrictModel(BaseModel):
    """A config model: unknown fields are errors, values are immutable."""

    model_config = ConfigDict(extra="forbid", frozen=True)


# --------------------------------------------------------------------------- vehicle
class TableData(StrictModel):
    """A measured table of the car (docs/PLANNING.md, "Vehicle tables"): its columns in canonical
    units (:data:`strategist.iotools.vehicle_tables.QUANTITIES`), as :func:`load_vehicle`
    reads them from the CSV the vehicle TOML names. Kept as data in the config, so a
    config dumped and validated again (studies, the flight log) is the same car; the
    smooth functions fitted to it (:mod:`strategist.model.vehicle_tables`) are cached on
    the instance."""

    source: str
    """The file it was read from (for messages)."""
    columns: dict[str, tuple[float, ...]]
    _cache: dict = PrivateAttr(default_factory=dict)

    @model_validator(mode="before")
    @classmethod
    def _not_a_file_name(cls, value):
        if isinstance(value, str):  # a TOML read without load_vehicle (which reads the file)
            raise ValueError(f"table file {value!r} was not read: vehicle files with tables are loaded by "
                             "strategist.config.load_vehicle (relative to the vehicle TOML)")
        return value

    def column(self, name: str):
        import numpy as np

        return np.asarray(self.columns[name], dtype=float)


class BodyConfig(StrictModel):
    mass_kg: Positive
    drag_coefficient: Positive
    frontal_area_m2: Positive
    rolling_resistance: Annotated[float, Field(ge=0, lt=0.1)]
    max_speed_kmh: Annotated[float, Field(gt=10, le=200)] = 100.0
    gravity_m_s2: Positive = 9.81
    air_density_kg_m3: Annotated[float, Field(gt=0.5, lt=1.6)] = 1.225
    wind_altitude_coefficient: Annotated[float, Field(ge=0, le=1.5)] = 0.75
    """alpha_w of eq. 5: the fraction of the 10 m wind felt at the car's height."""
    rolling_resistance_per_kmh: Annotated[float, Field(ge=0, lt=1e-3)] = 0.0
    """c1 of ``C_r = rolling_resistance + c1 * v[km/h]`` (tyre makers' form); 0: constant."""
    rolling_table: TableData | None = None
    """C_r by speed (CSV ``speed_kmh, crr``); replaces the scalar C_r."""
    tyre_table: TableData | None = None
    """c0 and c1 by tyre pressure (CSV ``pressure_bar, c0, c1_per_kmh``), picked at
    ``tyre_pressure_bar`` (linear between rows); replaces the scalar C_r."""
    tyre_pressure_bar: Annotated[float, Field(gt=0.5, lt=20)] | None = None
    yaw_table: TableData | None = None
    """Drag area by wind yaw angle (CSV ``yaw_deg, cda_m2``); replaces c_D A_f."""
    yaw_reference: Literal["apparent", "along"] = "apparent"
    """What the yaw table's drag area multiplies: the dynamic pressure of the apparent
    wind (CFD's convention, ``(v - a w_t)^2 + (a w_c)^2``) or of the head-on part only."""

    @model_validator(mode="after")
    def _one_rolling_model(self):
        given = [n for n in ("rolling_table", "tyre_table") if getattr(self, n) is not None]
        if len(given) > 1:
            raise _field_error("tyre_table", "give rolling_table or tyre_table, not both")
        if given and self.rolling_resistance_per_kmh > 0:
            raise _field_error("rolling_resistance_per_kmh", f"{given[0]} already gives C_r by speed")
        if (self.tyre_table is None) != (self.tyre_pressure_bar is None):
            raise _field_error("tyre_pressure_bar", "tyre_table and tyre_pressure_bar go together")
        return self


class ArrayConfig(StrictModel):
    area_m2: Positive
    efficiency: Annotated[float, Field(gt=0, lt=0.5)]
    tilt_deg: Annotated[float, Field(ge=0, le=90)] = 0.0
    """Panel tilt while driving (beta of eq. 21); 0 is a flat array."""
    albedo: Fraction = 0.2
    sun_tracking_at_stops: bool = True
    """Tilt the array to face the sun at stops and overnight (section 5 of the paper)."""
    table: TableData | None = None
    """The direct beam's factor by sun elevation x azimuth relative to the heading (CSV
    ``elevation_deg, rel_azimuth_deg, factor``: shading, curvature, cover glass), on the
    array at ``tilt_deg`` while driving and parked without tracking."""


class BatteryConfig(StrictModel):
    energy_j: Positive
    """Pack energy C_b * V_oc."""
    open_circuit_voltage_v: Positive
    resistance_discharge_ohm: Annotated[float, Field(ge=0)]
    resistance_charge_ohm: Annotated[float, Field(ge=0)]
    soc_min: Fraction = 0.15
    soc_max: Fraction = 0.95
    table: TableData | None = None
    """R_dis, R_chg (or one R) and V_oc by SoC (CSV ``soc, resistance_discharge_ohm,
    resistance_charge_ohm, ocv_v``, any of them); each replaces its scalar."""

    @model_validator(mode="after")
    def _soc_order(self):
        if self.soc_min >= self.soc_max:
            raise ValueError(f"soc_min ({self.soc_min}) must be below soc_max ({self.soc_max})")
        return self


class MotorLossConfig(StrictModel):
    """Motor copper losses (EVPCM, eq. 2 of the second seed): P_loss = r / K^2 * F^2."""

    model: Literal["none", "evpcm"] = "none"
    coil_resistance_ohm: Annotated[float, Field(ge=0)] = 0.0
    motor_constant_n_per_a: Annotated[float, Field(gt=0)] = 1.0
    """K = K_a * phi * N / R (force per ampere)."""


class MotorConfig(StrictModel):
    efficiency: Annotated[float, Field(gt=0, le=1)] = 1.0
    """mu_e of Table 1: traction power drawn = mechanical power / efficiency."""
    regen_efficiency: Annotated[float, Field(ge=0, le=1)] = 1.0
    """mu_r of Table 1: fraction of braking power returned to the battery."""
    max_acceleration_m_s2: Positive = 0.8
    max_deceleration_m_s2: Positive = 0.8
    peak_power_w: Positive = 5000.0
    auxiliary_power_w: Annotated[float, Field(ge=0)] = 0.0
    """Standing electrical load (telemetry, cooling, driver's fan), drawn while driving."""
    losses: MotorLossConfig = MotorLossConfig()
    map: TableData | None = None
    """Drive efficiency by force (or torque) and speed (CSV ``speed_kmh, force_n,
    efficiency``); replaces ``efficiency`` while driving (starts and stops keep it)."""
    wheel_radius_m: Annotated[float, Field(gt=0.05, lt=1.0)] | None = None
    """Converts a map's torque_nm and speed_rpm."""
    regen_table: TableData | None = None
    """Regen efficiency by speed (CSV ``speed_kmh, efficiency``); replaces ``regen_efficiency``."""
    regen_max_power_w: Positive | None = None
    """Most electrical power regen returns; braking beyond it is lost to the friction brakes."""


class CorrectionConfig(StrictModel):
    """Corrections of the car's model, learned from its own telemetry (``strategist
    calibrate``, or the closed loop's estimator): what the car really consumes against
    what its tables and scalars say. Neutral by default. They apply wherever the car's
    physics is evaluated (:mod:`strategist.model.vehicle`, :mod:`strategist.model.solar`),
    measured tables included: a calibration scales a wind-tunnel drag table, it does not
    replace it."""

    drag_scale: Annotated[float, Field(gt=0.2, lt=5)] = 1.0
    """Factor on the drag area c_D A_f (a yaw table's too)."""
    rolling_scale: Annotated[float, Field(gt=0.1, lt=10)] = 1.0
    """Factor on C_r (its speed term, a rolling or tyre table's too)."""
    rolling_per_kmh_delta: Annotated[float, Field(gt=-1e-3, lt=1e-3)] = 0.0
    """Added to C_r per km/h of speed."""
    auxiliary_power_delta_w: Annotated[float, Field(gt=-5000, lt=5000)] = 0.0
    """Added to the standing electrical load, W."""
    array_scale: Annotated[float, Field(gt=0.2, lt=3)] = 1.0
    """Factor on the array's efficiency (its table's too)."""
    energy_scale: Annotated[float, Field(gt=0.2, lt=3)] = 1.0
    """Factor on the pack's usable energy."""
    resistance_scale: Annotated[float, Field(gt=0.02, lt=20)] = 1.0
    """Factor on the pack's resistances (its table's too)."""


class VehicleConfig(StrictModel):
    name: str
    description: str = ""
    body: BodyConfig
    array: ArrayConfig
    battery: BatteryConfig
    motor: MotorConfig = MotorConfig()
    correction: CorrectionConfig = CorrectionConfig()

    @property
    def max_speed_ms(self) -> float:
        return self.body.max_speed_kmh / 3.6


# ----------------------------------------------------------------------------- event
def _field_error(field: str, reason: str) -> PydanticCustomError:
    """A model validator's error that names its field (see format_validation_error)."""
    return PydanticCustomError("field_error", "{reason}", {"field": field, "reason": reason})


class DrivingWindow(StrictModel):
    open: dt.time = dt.time(8, 0)
    close: dt.time = dt.time(17, 0)

    @model_validator(mode="after")
    def _order(self):
        if self.open >= self.close:
            raise ValueError(f"open ({self.open}) must be before close ({self.close})")
        return self


class ControlStop(StrictModel):
    name: str
    km: Annotated[float, Field(ge=0)]
    duration_min: Annotated[float, Field(ge=0, le=24 * 60)] = 30.0
    closes: dt.datetime | None = None
    """Latest arrival, event local time (naive) or with an offset."""
    lat: Annotated[float, Field(ge=-90, le=90)] | None = None
    lon: Annotated[float, Field(ge=-180, le=180)] | None = None


class ReplanSchedule(StrictModel):
    """When the service re-plans by itself (besides POST /v1/replan)."""

    daily_times: list[dt.time] = [dt.time(7, 30)]
    """Local times of day (event time zone)."""
    on_control_stop_arrival: bool = True
    on_forecast: bool = True
    soc_deviation: Annotated[float, Field(gt=0, lt=1)] | None = None
    """Re-plan when the measured SoC strays this far from the plan (None: never)."""
    min_interval_min: Annotated[float, Field(ge=0)] = 15.0
    """Deviation re-plans come at most this often."""
    floor_guard: bool = True
    """Whatever the rest of the schedule, re-plan (at most every ``min_interval_min``) when
    the SoC has fallen below the plan by half the plan's margin over the floor there: a
    plan whose floor the error has already eaten into is replaced before the pack runs
    flat (strategist.controller.policy.Trigger.FLOOR_GUARD). False: only the rules above."""


class EventConfig(StrictModel):
    name: str
    timezone: str = "Australia/Darwin"
    start: dt.datetime
    """Start of the race, event local time."""
    last_day: dt.date
    """Last day on which driving is allowed."""
    driving_window: DrivingWindow = DrivingWindow()
    start_soc: Fraction | None = None
    """State of charge at the start; default: the vehicle's soc_max."""
    finish_km: Annotated[float, Field(gt=0)] | None = None
    """Finish line; default: the end of the route (or ``finish_lat``/``finish_lon``)."""
    finish_lat: Annotated[float, Field(ge=-90, le=90)] | None = None
    """Finish line by its coordinates (degrees WGS84, with ``finish_lon``; not with
    ``finish_km``): :func:`strategist.controller.pipeline.prepare` places it on whatever route is
    planned on (within 3 km), e.g. the timing line on Adelaide's outskirts."""
    finish_lon: Annotated[float, Field(ge=-180, le=180)] | None = None
    control_stops: list[ControlStop] = []
    replan: ReplanSchedule = ReplanSchedule()

    @field_validator("timezone")
    @classmethod
    def _known_zone(cls, value: str) -> str:
        try:
            ZoneInfo(value)
        except (ZoneInfoNotFoundError, ValueError) as exc:
            raise ValueError(f"unknown time zone {value!r} (use an IANA name such as 'Australia/Darwin')") from exc
        return value

    @model_validator(mode="after")
    def _consistent(self):
        if self.last_day < self.start.date():
            raise ValueError(f"last_day {self.last_day} is before the start {self.start.date()}")
        kms = [s.km for s in self.control_stops]
        if kms != sorted(kms):
            raise ValueError("control_stops must be listed in route order (increasing km)")
        if self.finish_km is not None and kms and kms[-1] >= self.finish_km:
            raise ValueError(f"control stop at km {kms[-1]} is not before finish_km {self.finish_km}")
        if (self.finish_lat is None) != (self.finish_lon is None):
            missing = "finish_lon" if self.finish_lon is None else "finish_lat"
            raise _field_error(missing, "give both finish_lat and finish_lon (degrees) or neither")
        if self.finish_lat is not None and self.finish_km is not None:
            raise _field_error("finish_km", "give the finish as finish_km or as finish_lat/finish_lon, not both")
        return self

    @property
    def tz(self) -> ZoneInfo:
        return ZoneInfo(self.timezone)

    def with_control_stops(self, stops: list["ControlStop"], source: str = "control stops", *,
                           finish_km: float | None = None) -> "EventConfig":
        """The same event with other control stops (validated like a file); a stop whose
        name matches one of this event's keeps that stop's duration and closing time.
        ``finish_km``: also move the finish there (replacing finish_lat/finish_lon)."""
        old = {s.name.casefold(): s for s in self.control_stops}
        merged = []
        for st in stops:
            prev = old.get(st.name.casefold())
            merged.append(st.model_copy(update={"duration_min": prev.duration_min, "closes": prev.closes})
                          if prev else st)
        data = {**self.model_dump(), "control_stops": [m.model_dump() for m in merged]}
        if finish_km is not None:
            data.update(finish_km=finish_km, finish_lat=None, finish_lon=None)
        return validate_model(EventConfig, data, source)

    def localize(self, value: dt.datetime) -> dt.datetime:
        """Event-local aware datetime from a naive (event local) or aware one."""
        if value.tzinfo is None:
            return value.replace(tzinfo=self.tz)
        return value.astimezone(self.tz)


# ----------------------------------------------------------------------------- route
class Waypoint(StrictModel):
    name: str
    lat: Annotated[float, Field(ge=-90, le=90)]
    lon: Annotated[float, Field(ge=-180, le=180)]
    km: Annotated[float, Field(ge=0)]
    elevation_m: Annotated[float, Field(ge=-100, le=9000)]
    town_zone_km: Annotated[float, Field(ge=0)] = 0.0
    """Length of the built-up zone centred on the place (0: no town zone)."""
    town_limit_kmh: Annotated[float, Field(gt=0, le=200)] | None = None
    """Limit inside this place's zone; default: the route's town_kmh."""


class SpeedZone(StrictModel):
    from_km: Annotated[float, Field(ge=0)]
    to_km: Annotated[float, Field(gt=0)]
    limit_kmh: Annotated[float, Field(gt=0, le=200)]
    reason: str = ""

    @model_validator(mode="after")
    def _order(self):
        if self.to_km <= self.from_km:
            raise ValueError(f"to_km ({self.to_km}) must exceed from_km ({self.from_km})")
        return self


class SpeedLimits(StrictModel):
    default_kmh: Annotated[float, Field(gt=0, le=200)] = 130.0
    town_kmh: Annotated[float, Field(gt=0, le=200)] = 60.0
    approach_kmh: Annotated[float, Field(gt=0, le=200)] = 80.0
    approach_km: Annotated[float, Field(ge=0)] = 1.0
    """Length of the reduced-limit approach on each side of a town zone."""
    zones: list[SpeedZone] = []
    """Explicit ranges; a later zone overrides an earlier one, town zones override all."""


class RouteConfig(StrictModel):
    """A route built from named waypoints (the embedded default is one)."""

    name: str
    description: str = ""
    finish_km: Annotated[float, Field(gt=0)] | None = None
    """Where the timed section ends; default: the last waypoint."""
    densify_km: Annotated[float, Field(gt=0, le=10)] = 0.5
    speed_limits: SpeedLimits = SpeedLimits()
    waypoints: list[Waypoint]

    @model_validator(mode="after")
    def _ordered(self):
        if len(self.waypoints) < 2:
            raise ValueError("a route needs at least two waypoints")
        kms = [w.km for w in self.waypoints]
        if any(b <= a for a, b in zip(kms, kms[1:])):
            raise ValueError("waypoints must have strictly increasing km")
        if self.finish_km is not None and self.finish_km > kms[-1]:
            raise ValueError(f"finish_km {self.finish_km} lies beyond the last waypoint (km {kms[-1]})")
        return self


# --------------------------------------------------------------------------- planner
NowcastWindowH = Annotated[float, Field(ge=0, le=12)]
"""Driving hours of measured array power behind the sun nowcast (0: no nowcast)."""
NowcastDecayH = Annotated[float, Field(ge=0, le=48)]
"""Time constant of the nowcast's return to the forecast, h (0: no nowcast)."""


class PlannerSettings(StrictModel):
    """How the NLP is discretised and solved (MODEL.md sections 1, 4, 7)."""

    step_km: Annotated[float, Field(ge=0.5, le=20)] = 3.0
    min_speed_kmh: Annotated[float, Field(gt=0, le=60)] = 10.0
    table_station_km: Annotated[float, Field(gt=0, le=50)] = 10.0
    """Spacing of the places where sun and wind are evaluated for the NLP's tables."""
    table_time_step_s: Annotated[float, Field(ge=60, le=3600)] = 600.0
    night_ramp_s: Annotated[float, Field(ge=300, le=7200)] = 900.0
    """Width t_delta of the smoothed overnight charging impulse in the dynamics (eq. 29-30).

    The ramp releases the night's charge over the first minutes of the next day's
    driving, each segment at its own row's overnight energy, so a wide ramp credits the
    energy of places the car reaches after its camp. Where that energy changes along the
    road (Linke turbidity, 1 % per 3 km south of Katherine) 30 min put the plan's SoC
    0.023 off the forward simulation; 15 min: 0.011, at the same solve time."""
    night_step_s: Annotated[float, Field(ge=10, le=1800)] = 120.0
    """Width of the near-step that puts the overnight charge at the camp in the SoC bounds."""
    slack_penalty: Positive = 1000.0
    """mu_eps of eq. 14, in hours of race clock per unit of SoC violation."""
    spill_smoothing_soc: Annotated[float, Field(gt=0, le=0.05)] = 0.002
    """Width of the softplus by which a full pack spills (curtails) charge in the NLP, SoC:
    the pack sits ``width * ln 2`` below soc_max where it is full."""
    final_soc_reward_h: Annotated[float, Field(ge=0, le=1)] = 0.01
    """mu_q, hours of race clock per unit of SoC left at the finish (36 s a pack): too
    small to move a plan whose SoC binds, it stops the NLP burning charge that has no use
    (by simultaneous drive and brake)."""
    slack_tolerance: Positive = 1e-4
    """Slack (SoC units) above which a plan counts as violating the SoC bounds."""
    refuse_shortfall_soc: Annotated[float, Field(gt=0, le=1)] = 0.2
    """A race's first plan is refused (``infeasible``, nothing solved) when the slowest
    constant speed that finishes in time ends this far below the floor, SoC: no speed
    profile of the same driving time wins back that much (the drive's energy is convex in
    its speed), so IPOPT would only run to its iteration limit."""
    max_iterations: Annotated[int, Field(ge=10)] = 1000
    tolerance: Positive = 1e-8
    max_grade: Annotated[float, Field(gt=0, le=0.3)] = 0.12
    """Segment slopes beyond this are treated as elevation faults and clipped."""
    forward_step_m: Annotated[float, Field(ge=5, le=100)] = 100.0
    nowcast_window_h: NowcastWindowH = 2.0
    """Driving hours of measured array power behind the sun nowcast (strategist.estimator.nowcast);
    0 turns the nowcast off (no measurement is kept)."""
    nowcast_decay_h: NowcastDecayH = 4.0
    """Time constant of the nowcast's return to the forecast, h; 0 turns the nowcast off."""
    risk_confidence: Annotated[float, Field(ge=0, lt=1)] = 0.0
    """Probability with which the plan keeps the SoC floor under the sun's error: the floor
    is raised at each node by the back-off that holds it so (strategist.controller.risk);
    0: the nominal plan (the floor as it is), its risk reported all the same."""
    risk_method: Literal["error_model", "members"] = "error_model"
    """Where the back-off takes the sun's error from: the error model (the forecast's P10,
    or the relative error where it has none; strategist.controller.risk), or, with an
    ensemble forecast, its members: the floor then holds in ``risk_confidence`` of them
    along the plan (their quantile, not a Gaussian's), the wind's and the car's error still
    the model's (strategist.controller.ensemble_risk.MemberSpread). A forecast without
    members keeps the error model."""
    risk_advice: bool = True
    """With an ensemble forecast whose members the plan fails in: find the least slowing
    on one driving day that holds the floor in them all (a dozen forward runs at most;
    strategist.controller.ensemble_risk.holding_change), said in the plan's risk."""
    risk_max_backoff_soc: Annotated[float, Field(ge=0, le=0.8)] = 0.5
    """The back-off of the floor is at most this, SoC."""
    risk_horizon_h: Annotated[float, Field(gt=0, le=240)] = 9.0
    """The back-off guards against the sun's error of this much race clock before each
    node (the race clock runs only while the car may drive): what came before, the closed
    loop's next re-plan has made up (9 h: a driving day, for a re-plan each morning;
    shorter for a loop that re-plans more often)."""
    risk_calibration_prior_n: Annotated[float, Field(ge=0)] | None = 3.0
    """A closed loop scales the back-off by how large the error of its plans' SoC has
    turned out against the size they stated (the root mean square of its normalised SoC
    innovations, shrunk to 1 by this many pseudo-observations;
    strategist.controller.risk.ErrorCalibration). None: the stated spread as it is."""
    risk_calibration_step_km: Annotated[float, Field(gt=0)] = 50.0
    """The estimator keeps the SoC every this many km driven, and the calibration takes
    the innovation of each step (against the plan followed there), not only those at
    re-plans: a loop that re-plans once a day learns its spread from the day's driving."""
    sun_error_rel: Annotated[float, Field(ge=0, le=0.5)] = 0.05
    """The error model's relative 1-sigma error of the sun at zero lead (a forecast without
    quantiles: clear sky, Open-Meteo, a Solcast file without ghi10)."""
    sun_error_rel_per_day: Annotated[float, Field(ge=0, le=0.5)] = 0.02
    """... and its growth per day of lead time."""
    sun_error_correlation_h: Annotated[float, Field(gt=0)] = 3.0
    """Correlation time of the sun's error, h: errors of two hours are correlated
    exp(-|dt| / this) (a cloud deck that the forecast misplaces lasts hours, not days);
    a very large value: every hour at its P10 together."""
    wind_error_ms: Annotated[float, Field(ge=0, le=10)] = 1.5
    """1-sigma error of the wind along the road where the weather has no wind (clear sky,
    a forecast without it), m/s: the drag the plan does not know."""
    wind_error_forecast_ms: Annotated[float, Field(ge=0, le=10)] = 1.0
    """... and where the forecast gives the wind."""
    wind_error_correlation_h: Annotated[float, Field(gt=0)] = 24.0
    """A wind error persists about this long (an Ornstein-Uhlenbeck time): a car that sends
    its air speed learns the error (strategist.estimator._wind), and the plans take it
    decayed over this time ahead."""
    learn_car: bool = True
    """A closed loop learns the car from its telemetry (strategist.estimator.learning) and
    plans with what it learned; False: the vehicle TOML as it is."""
    learn_sun: bool = True
    """... and the forecast's sun bias from the measured array power."""
    learn_drag_std: Annotated[float, Field(ge=0, le=1)] = 0.15
    """Prior 1-sigma of the drag area's relative error (the TOML's word on it)."""
    learn_rolling_std: Annotated[float, Field(ge=0, le=1)] = 0.2
    """Prior 1-sigma of C_r's relative error."""
    learn_rolling_c1_std: Annotated[float, Field(ge=0, le=1e-3)] = 1e-5
    """Prior 1-sigma of an extra speed term of C_r, per km/h."""
    learn_auxiliary_std_w: Annotated[float, Field(ge=0, le=2000)] = 30.0
    """Prior 1-sigma of an extra standing load, W."""
    learn_array_std: Annotated[float, Field(ge=0, le=1)] = 0.08
    """Prior 1-sigma of the array efficiency's relative error (log)."""
    learn_sun_bias_std: Annotated[float, Field(ge=0, le=1)] = 0.15
    """Prior 1-sigma of a forecast's persistent sun bias (log)."""
    learn_sun_now_std: Annotated[float, Field(ge=0, le=1)] = 0.15
    """Prior 1-sigma of the sun's hour-to-hour error about the biased forecast (log;
    correlated over ``sun_error_correlation_h``; the race's own scatter replaces it within
    hours). The prior splits the first hours' error between clouds and a bias for days:
    at 0.1 an unbiased cloud forecast's first morning was learned as a bias 17 % dark for
    the week; at 0.25 a sky uniformly 20 % darker took two days to learn."""
    learn_sun_bias_carryover: Annotated[float, Field(ge=0, le=1)] = 0.5
    """Share of a source's learned bias a new forecast keeps (1: all; 0: a new forecast
    starts unbiased)."""
    learn_sun_bias_drift_per_day: Annotated[float, Field(ge=0, le=1)] = 0.03
    """How fast a forecast's bias may change, 1-sigma per day (log)."""
    learn_car_drift_per_day: Annotated[float, Field(ge=0, le=1)] = 0.03
    """How fast the car's effective drag and rolling resistance may change while racing,
    1-sigma per day (relative): a wind the forecast lacks, tyres, dirt."""
    learn_energy_std: Annotated[float, Field(ge=0, le=1)] = 0.1
    """Prior 1-sigma of the pack's usable energy's relative error."""
    learn_resistance_std: Annotated[float, Field(ge=0, le=5)] = 0.5
    """Prior 1-sigma of the pack's resistance's relative error."""


# ----------------------------------------------------------------------------- loading
_CONFIG_DIRS = (
    Path(__file__).resolve().parent / "_configs",  # installed wheel
    Path(__file__).resolve().parent.parent / "configs",  # source checkout / editable install
)

_DEFAULTS = {
    "vehicle": "vehicles/montalto-2026.toml",
    # The seed paper's case (Table 1: its car, BWSC 2025 with the paper's control stops):
    # what the planner reproduces and the tests check. The real events: events/bwsc-*.toml.
    "event": "events/montalto-2026.toml",
    "route": "routes/stuart-highway.toml",
    "evpcm_vehicle": "vehicles/evpcm-toyota-coms.toml",
}


def default_config(kind: Literal["vehicle", "event", "route", "evpcm_vehicle"]) -> Path:
    """Path of the embedded default configuration of a kind."""
    rel = _DEFAULTS[kind]
    for base in _CONFIG_DIRS:
        if (base / rel).is_file():
            return base / rel
    raise InputError(f"embedded default {kind} config {rel} not found in {', '.join(map(str, _CONFIG_DIRS))}")


def is_default_config(kind: Literal["vehicle", "event", "route", "evpcm_vehicle"], path) -> bool:
    """Whether ``path`` (None: not given) names the embedded default config of a kind."""
    if path is None:
        return True
    try:
        return Path(path).resolve() == default_config(kind).resolve()
    except (OSError, InputError):
        return False


def format_validation_error(exc: ValidationError) -> list[tuple[str, str]]:
    """(dotted field path, reason) for every problem pydantic found."""
    out = []
    for err in exc.errors():
        loc = ".".join(str(p) for p in err.get("loc", ()))
        named = (err.get("ctx") or {}).get("field") if err.get("type") == "field_error" else None
        if named:  # a model validator's error about one field (_field_error)
            loc = f"{loc}.{named}" if loc else named
        loc = loc or "(top level)"
        msg = err.get("msg", "invalid")
        if err.get("type") == "extra_forbidden":
            msg = "unknown field (check the spelling; see the configs/ examples)"
        elif err.get("type") == "missing":
            msg = "required field is missing"
        if msg.startswith("Value error, "):
            msg = msg[len("Value error, "):]
        out.append((loc, msg))
    return out


def read_toml(path: str | Path) -> dict[str, Any]:
    """A TOML file's content, or an InputError naming the file."""
    from .iotools import read_text_file

    try:
        return tomllib.loads(read_text_file(path, "a UTF-8 TOML file"))
    except tomllib.TOMLDecodeError as exc:
        raise InputError(f"not valid TOML ({exc})", source=str(path)) from None


def validate_model(model: type[BaseModel], data: dict[str, Any], source: str):
    try:
        return model.model_validate(data)
    except ValidationError as exc:
        problems = format_validation_error(exc)
        field, reason = problems[0]
        extra = "" if len(problems) == 1 else "; also " + "; ".join(f"'{f}': {r}" for f, r in problems[1:])
        raise InputError(reason + extra, source=source, field=field) from None


VEHICLE_TABLES = {("array", "table"): "array", ("body", "rolling_table"): "rolling", ("body", "tyre_table"): "tyres",
                  ("body", "yaw_table"): "yaw", ("motor", "map"): "motor", ("motor", "regen_table"): "regen",
                  ("battery", "table"): "battery"}
"""(section, key) of a vehicle TOML that names a table file -> its kind (iotools.vehicle_tables)."""


def resolve_vehicle_tables(data: dict[str, Any], base: Path) -> dict[str, Any]:
    """The vehicle TOML's table file names replaced by the tables' data (TableData)."""
    from .iotools.vehicle_tables import read_vehicle_table

    out = {k: (dict(v) if isinstance(v, dict) else v) for k, v in data.items()}
    rpm_to_ms = 2.0 * 3.141592653589793 / 60.0  # rev/min to rad/s; times the radius: m/s
    for (section, key), kind in VEHICLE_TABLES.items():
        sec = out.get(section)
        if not isinstance(sec, dict) or not isinstance(sec.get(key), str):
            continue  # absent, or not a file name (validation says what is wrong)
        path = Path(sec[key])
        path = path if path.is_absolute() else base / path
        table = read_vehicle_table(path, kind)
        cols = dict(table.columns)
        radius = (out.get("motor") or {}).get("wheel_radius_m")
        for name, convert in (("torque_nm", lambda r, cols=cols: ("force_n", cols["torque_nm"] / r)),
                              ("speed_rpm", lambda r, cols=cols: ("speed_ms", cols["speed_rpm"] * rpm_to_ms * r))):
            if name in cols:
                if not isinstance(radius, (int, float)) or radius <= 0:
                    raise InputError(f"a {name} column needs motor.wheel_radius_m (m) in the vehicle file",
                                     source=str(path), field=table.header[name])
                new, values = convert(float(radius))
                cols[new] = values
                del cols[name]
        sec[key] = {"source": str(path), "columns": {k: [float(x) for x in v] for k, v in cols.items()}}
    return out


def load_vehicle(path: str | Path | None = None) -> VehicleConfig:
    """Load a vehicle TOML file (default: the seed paper's car, Table 1). Table files it
    names (relative to its own directory) are read and checked here; the smooth
    functions fitted to them are checked too (a table no smooth fit follows is an error
    naming the file and column)."""
    path = Path(path) if path is not None else default_config("vehicle")
    vehicle = validate_model(VehicleConfig, resolve_vehicle_tables(read_toml(path), path.resolve().parent), str(path))
    from .model.vehicle_tables import check_fits

    check_fits(vehicle)
    return vehicle


def load_event(path: str | Path | None = None) -> EventConfig:
    """Load an event TOML file (default: BWSC 2025 with the seed paper's control stops,
    ``configs/events/montalto-2026.toml``; the real events are ``configs/events/bwsc-*.toml``)."""
    path = Path(path) if path is not None else default_config("event")
    return validate_model(EventConfig, read_toml(path), str(path))


def load_route_config(path: str | Path | None = None) -> RouteConfig:
    """Load a waypoint route TOML file (default: the embedded Stuart Highway)."""
    path = Path(path) if path is not None else default_config("route")
    return validate_model(RouteConfig, read_toml(path), str(path))


def load_planner_settings(data: dict[str, Any] | None = None, source: str = "planner settings") -> PlannerSettings:
    """Planner settings from a mapping (e.g. CLI overrides), validated like a file."""
    return validate_model(PlannerSettings, data or {}, source)
