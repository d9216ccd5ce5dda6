"""Forecasts in: ``POST /v1/forecast`` (Solcast or Open-Meteo; write token)."""

from __future__ import annotations

from fastapi import APIRouter, Depends, Request
from starlette.concurrency import run_in_threadpool

from ..auth import require_write
from ..body import raw_body
from ..openapi import AUTH, BODY, FORECAST_BODY, errors
from ..responses import ForecastAnswer

router = APIRouter(prefix="/v1", tags=["forecast"])


@router.post("/forecast", dependencies=[Depends(require_write)], response_model=ForecastAnswer,
             responses=errors(*AUTH, *BODY, 503), openapi_extra=FORECAST_BODY,
             summary="Upload a Solcast- or Open-Meteo-shaped forecast (format detected from the content); "
                     "answered at once, also while a re-plan runs (the next re-plan uses it)")
async def post_forecast(request: Request, raw: bytes = Depends(raw_body)) -> dict:
    """Read in a worker process (service.forecast_reader): its parsing never holds the
    API's GIL. 422 naming the field for a forecast the service cannot use."""
    return await run_in_threadpool(request.app.state.runtime.upload_forecast, raw)
