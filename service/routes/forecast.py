"""Forecasts in: ``POST /v1/forecast`` (Solcast or Open-Meteo; write token)."""

from __future__ import annotations

from typing import Any

from fastapi import APIRouter, Body, Depends, Request

from ..auth import require_write

router = APIRouter(prefix="/v1", tags=["forecast"])


@router.post("/forecast", dependencies=[Depends(require_write)],
             summary="Upload a Solcast- or Open-Meteo-shaped forecast (format detected from the content)")
def post_forecast(request: Request, body: Any = Body(...)) -> dict:
    return request.app.state.runtime.upload_forecast(body)
