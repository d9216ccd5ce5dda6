"""Service settings: a TOML file, ``STRATEGIST_*`` environment variables, the command line.

Environment variables win over the file (so tokens can stay out of files), command-line
flags over both. Unknown keys in the file are errors naming the key.
"""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Any, Literal

from pydantic import Field, SecretStr, ValidationError
from pydantic_settings import BaseSettings, EnvSettingsSource, PydanticBaseSettingsSource, SettingsConfigDict

from strategist.config import NowcastDecayH, NowcastWindowH, format_validation_error, read_toml
from strategist.errors import InputError

__all__ = ["ServiceSettings", "load_settings"]


class ServiceSettings(BaseSettings):
    model_config = SettingsConfigDict(env_prefix="STRATEGIST_", extra="forbid")

    write_token: SecretStr | None = None
    """Bearer token for POST /v1/telemetry, /v1/forecast, /v1/replan."""
    read_token: SecretStr | None = None
    """Bearer token for GET /v1/plan, /v1/advice, /v1/state, /metrics."""
    log_dir: Path = Path("strategist-logs")
    event: Path | None = None
    vehicle: Path | None = None
    route: Path | None = None
    stops: Path | None = None
    speed_limits: Path | None = None
    forecast: Path | None = None
    step_km: Annotated[float, Field(ge=0.5, le=20)] = 3.0
    nowcast_window_h: NowcastWindowH | None = None
    """The sun nowcast's window, h (PlannerSettings; None: its default, 0: no nowcast)."""
    nowcast_decay_h: NowcastDecayH | None = None
    """The nowcast's return to the forecast, h (PlannerSettings; None: its default)."""
    risk_confidence: Annotated[float, Field(ge=0, lt=1)] = 0.95
    """Confidence with which the closed loop's plans keep the SoC floor under the error of
    sun and wind (PlannerSettings.risk_confidence; 0: the nominal plan). A race re-plans
    from what the car measures: it needs the floor held until then, not the fastest plan
    on paper (docs/CLOSED_LOOP.md)."""
    learn: bool = True
    """The loop learns the car and the forecast's sun bias from the telemetry and plans with
    them (PlannerSettings.learn_car, learn_sun); False: the vehicle TOML and the forecast
    as they are."""
    forecast_scenario: Literal["p50", "p10", "p90"] = "p50"
    """Which sun of an uploaded forecast to plan on (p10/p90 need the forecast's quantiles)."""
    solve_time_limit_s: Annotated[float, Field(gt=0)] = 120.0
    max_body_bytes: Annotated[int, Field(gt=1024)] = 8 * 1024 * 1024
    max_future_s: Annotated[float, Field(ge=0)] = 300.0
    """Records timed further in the future than this (server clock) are refused."""
    rotate_bytes: Annotated[int, Field(gt=1024)] = 256 * 1024 * 1024
    request_deadline_s: Annotated[float, Field(gt=0)] = 30.0
    """Every request is answered within this (503 with Retry-After when its handler has not
    answered by then; a stream's own lifetime bounds it once it has begun)."""
    stream_lifetime_s: Annotated[float, Field(gt=0, le=3600)] = 60.0
    """A GET /v1/stream ends after this (the dashboard reconnects)."""
    docs: bool = True
    """Serve /docs and /redoc (from the package's own copies of Swagger UI and ReDoc)."""
    solver_process: bool = True
    """Solve in a worker process and read forecasts in another (the API stays responsive
    while they run); False: in the service's own process (the library's closed loop)."""
    replan_on_start: bool = True
    check_plans: bool = True
    """Forward-simulate every plan (adds about half a second per re-plan)."""
    mqtt: str | None = None
    """The team's MQTT broker, HOST:PORT: the service publishes its advice and plans there,
    retained, QoS 1 (service.mqtt, docs/MQTT.md)."""
    mqtt_prefix: str = "solar"
    mqtt_advice_topic: str | None = None
    """Default PREFIX/advice (GET /v1/advice's body)."""
    mqtt_plan_topic: str | None = None
    """Default PREFIX/plan (the served plan: id, status, totals, stops, speed and SoC by km)."""
    mqtt_username: str | None = None
    mqtt_password: SecretStr | None = None
    mqtt_cafile: Path | None = None
    """TLS to the broker, its certificate checked against this CA."""
    mqtt_advice_period_s: Annotated[float, Field(gt=0)] = 5.0
    """How often the advice is published (also at once when a plan is served)."""

    @classmethod
    def settings_customise_sources(cls, settings_cls, init_settings: PydanticBaseSettingsSource,
                                   env_settings: PydanticBaseSettingsSource, dotenv_settings, file_secret_settings):
        # Explicit values (a command-line flag, the simulator's own choices) beat the
        # environment; load_settings puts the environment over the file itself.
        return init_settings, env_settings

    def planner_overrides(self) -> dict[str, Any]:
        """The PlannerSettings this service sets (the rest keep the planner's defaults)."""
        out = {k: v for k in ("nowcast_window_h", "nowcast_decay_h", "risk_confidence")
               if (v := getattr(self, k)) is not None}
        return out if self.learn else {**out, "learn_car": False, "learn_sun": False}

    def configured_tokens(self) -> None:
        missing = [n for n in ("write_token", "read_token") if getattr(self, n) is None]
        if missing:
            raise InputError("set " + " and ".join(f"STRATEGIST_{m.upper()}" for m in missing)
                             + " (or write_token/read_token in the config file): the service refuses to run open",
                             field=missing[0])


def load_settings(path: str | Path | None = None, **overrides: Any) -> ServiceSettings:
    """Settings from an optional TOML file (a ``[service]`` table or top-level keys),
    the environment, and explicit overrides (e.g. from the command line; None: not
    given), each winning over the one before."""
    data: dict[str, Any] = {}
    if path is not None:
        raw = read_toml(path)
        data = dict(raw.get("service", raw))
        base = Path(path).resolve().parent
        for key in ("event", "vehicle", "route", "stops", "speed_limits", "forecast", "log_dir", "mqtt_cafile"):
            if key in data and not Path(data[key]).is_absolute():
                data[key] = str(base / data[key])  # relative to the config file
    data.update(EnvSettingsSource(ServiceSettings)())
    data.update({k: v for k, v in overrides.items() if v is not None})
    try:
        return ServiceSettings(**data)
    except ValidationError as exc:
        field, reason = format_validation_error(exc)[0]
        raise InputError(reason, source=str(path) if path else "service settings", field=field) from None
