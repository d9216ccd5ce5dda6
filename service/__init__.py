"""The strategist service: FastAPI + uvicorn, telemetry in, forecasts in, plans out."""

from .app import create_app
from .settings import ServiceSettings, load_settings

__all__ = ["create_app", "ServiceSettings", "load_settings"]
