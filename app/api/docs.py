"""/docs (Swagger UI 5) and /redoc (ReDoc 2) from assets the service ships itself
(frontend/vendor/swagger-ui, frontend/vendor/redoc), so the OpenAPI pages work offline, each
under a CSP that allows only this origin plus the hash of its page's one inline script."""

from __future__ import annotations

import base64
import hashlib
import re

from fastapi import FastAPI
from fastapi.openapi.docs import get_redoc_html, get_swagger_ui_html
from fastapi.responses import HTMLResponse

_INLINE_SCRIPT = re.compile(r"<script>(.*?)</script>", re.S)
_BASE = ("default-src 'self'; img-src 'self' data:; connect-src 'self'; font-src 'self' data:;"
         " object-src 'none'; base-uri 'none'; form-action 'self'; frame-ancestors 'none'")


def _hashes(html: str) -> str:
    return " ".join(
        "'sha256-" + base64.b64encode(hashlib.sha256(s.encode()).digest()).decode() + "'"
        for s in _INLINE_SCRIPT.findall(html))


def install(app: FastAPI) -> dict[str, str]:
    """Add the two pages to ``app`` (made with ``docs_url=None, redoc_url=None``); returns
    the CSP of each path, for the security middleware."""
    openapi_url = app.openapi_url or "/openapi.json"
    swagger = get_swagger_ui_html(
        openapi_url=openapi_url, title=f"{app.title} - API",
        swagger_js_url="/vendor/swagger-ui/swagger-ui-bundle.js",
        swagger_css_url="/vendor/swagger-ui/swagger-ui.css",
        swagger_favicon_url="/vendor/swagger-ui/favicon-32x32.png").body.decode()
    redoc = get_redoc_html(
        openapi_url=openapi_url, title=f"{app.title} - API",
        redoc_js_url="/vendor/redoc/redoc.standalone.js",
        redoc_favicon_url="/vendor/swagger-ui/favicon-32x32.png",
        with_google_fonts=False).body.decode()

    @app.get("/docs", include_in_schema=False)
    async def docs() -> HTMLResponse:
        return HTMLResponse(swagger)

    @app.get("/redoc", include_in_schema=False)
    async def redoc_page() -> HTMLResponse:
        return HTMLResponse(redoc)

    return {
        "/docs": f"{_BASE}; script-src 'self' {_hashes(swagger)}; style-src 'self'",
        # ReDoc styles with styled-components (inline <style>) and searches in a blob worker
        "/redoc": f"{_BASE}; script-src 'self'; style-src 'self' 'unsafe-inline'; "
                  "worker-src 'self' blob:",
    }
