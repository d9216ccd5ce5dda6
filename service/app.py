"""The FastAPI application factory."""

from __future__ import annotations

from contextlib import asynccontextmanager

from fastapi import FastAPI, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse

from .access_log import install_access_log_redaction
from .errors import BadRecord
from .limits import RequestDeadline
from .mqtt import MqttPublisher
from .openapi import install_openapi
from .routes import dashboard, docs, forecast, plan, state, telemetry
from .runtime import ServiceRuntime
from .settings import ServiceSettings

__all__ = ["create_app"]


def create_app(settings: ServiceSettings | None = None, *, runtime: ServiceRuntime | None = None) -> FastAPI:
    runtime = runtime or ServiceRuntime(settings or ServiceSettings())
    runtime.metrics.watch(runtime)
    publisher = MqttPublisher(runtime) if runtime.settings.mqtt else None

    @asynccontextmanager
    async def lifespan(app: FastAPI):
        # Here, not at import: uvicorn configures its loggers before the app starts.
        tokens = [t.get_secret_value() for t in (runtime.settings.write_token, runtime.settings.read_token) if t]
        install_access_log_redaction(tokens)
        runtime.start()
        if publisher is not None:
            publisher.start()
        yield
        if publisher is not None:
            publisher.close()
        runtime.close()

    # /docs and /redoc from the package's own copies (routes/docs.py), not FastAPI's CDN pages.
    app = FastAPI(title="solar-strategist", version="1", lifespan=lifespan, docs_url=None, redoc_url=None,
                  description="Race strategist service: telemetry in, forecasts in, re-planned speed plan out.")
    app.state.runtime = runtime
    routers = [telemetry.router, forecast.router, plan.router, state.router, dashboard.router]
    for r in routers + ([docs.router] if runtime.settings.docs else []):
        app.include_router(r)
    install_openapi(app)

    @app.exception_handler(BadRecord)
    async def bad_record(request: Request, exc: BadRecord):
        runtime.metrics.requests_rejected.labels(endpoint=request.url.path).inc()
        detail = [{"loc": ["body", *loc] if not loc or loc[0] != "body" else loc, "msg": msg, "type": "value_error"}
                  for loc, msg in exc.errors]
        return JSONResponse({"detail": detail}, status_code=422)

    @app.exception_handler(RequestValidationError)
    async def invalid(request: Request, exc: RequestValidationError):
        runtime.metrics.requests_rejected.labels(endpoint=request.url.path).inc()
        errors = [{k: v for k, v in e.items() if k in ("loc", "msg", "type")} for e in exc.errors()]
        return JSONResponse({"detail": errors}, status_code=422)

    # Bodies are read (and counted) only after the token is checked: service.body.raw_body.
    app.add_middleware(RequestDeadline, deadline_s=runtime.settings.request_deadline_s,
                       on_timeout=runtime.metrics.requests_timed_out.inc)
    return app
