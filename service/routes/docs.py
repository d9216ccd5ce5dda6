"""API documentation from the package's own files: ``/docs`` (Swagger UI) and ``/redoc``.

FastAPI's defaults load Swagger UI and ReDoc (scripts and fonts) from third-party CDNs: code
from another host on the API's origin, and blank pages offline in the outback. These pages
load only ``service/static/docs/`` (swagger-ui-dist 5.36.0, Apache-2.0; redoc 2.5.4, MIT:
their licences beside them) and say so to the browser (Content-Security-Policy: scripts
from this service only; styles inline too, as both inject theirs; ReDoc's search worker
from a blob). Off with ``docs = false``.
"""

from __future__ import annotations

from fastapi import APIRouter, HTTPException, status
from fastapi.responses import FileResponse

from ..dashboard import STATIC_DIR

router = APIRouter(include_in_schema=False)

DOCS_DIR = STATIC_DIR / "docs"
_JS = "text/javascript; charset=utf-8"
_ASSETS = {"swagger-ui-bundle.js": _JS, "swagger-init.js": _JS,
           "swagger-ui.css": "text/css; charset=utf-8", "redoc.standalone.js": _JS}
HEADERS = {
    "Content-Security-Policy": "default-src 'none'; script-src 'self'; style-src 'self' 'unsafe-inline'; "
                               "img-src 'self' data:; font-src 'self'; connect-src 'self'; worker-src 'self' blob:; "
                               "base-uri 'none'; form-action 'none'; frame-ancestors 'none'",
    "Referrer-Policy": "no-referrer",
    "X-Content-Type-Options": "nosniff",
}


@router.get("/docs")
def swagger() -> FileResponse:
    return FileResponse(DOCS_DIR / "swagger.html", media_type="text/html; charset=utf-8", headers=HEADERS)


@router.get("/redoc")
def redoc() -> FileResponse:
    return FileResponse(DOCS_DIR / "redoc.html", media_type="text/html; charset=utf-8", headers=HEADERS)


@router.get("/docs/assets/{name}")
def asset(name: str) -> FileResponse:
    if name not in _ASSETS:
        raise HTTPException(status.HTTP_404_NOT_FOUND, "no such file")
    return FileResponse(DOCS_DIR / name, media_type=_ASSETS[name],
                        headers={**HEADERS, "Cache-Control": "max-age=86400"})
