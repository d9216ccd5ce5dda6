"""Forecasts in: ``POST /v1/forecast`` (Solcast or Open-Meteo; write token)."""

from __future__ import annotations

from typing import Any

from fastapi import APIRouter, Depends, Request

from ..auth import require_write
from ..body import json_body
from ..openapi import AUTH, BODY, FORECAST_BODY, errors
from ..responses import ForecastAnswer

router = APIRouter(prefix="/v1", tags=["forecast"])


@router.post("/forecast", dependencies=[Depends(require_write)], response_model=ForecastAnswer,
             responses=errors(*AUTH, *BODY), openapi_extra=FORECAST_BODY,
             summary="Upload a Solcast- or Open-Meteo-shaped forecast (format detected from the content); "
                     "answered at once, also while a re-plan runs (the next re-plan uses it)")
def post_forecast(request: Request, body: Any = Depends(json_body)) -> dict:
    return request.app.state.runtime.upload_forecast(body)
