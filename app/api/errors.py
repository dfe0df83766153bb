"""Error answers: Redis and job-storage outages become 503 with Retry-After (never 500), and
422 bodies are always JSON (FastAPI's shape, with non-finite inputs such as NaN written as text)."""

from __future__ import annotations

import logging
import math
import re
from typing import Any

from fastapi import FastAPI, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse
from redis.exceptions import RedisError
from rq.exceptions import NoSuchJobError
from starlette.exceptions import HTTPException as StarletteHTTPException

from core.storage import StorageUnavailable

log = logging.getLogger("edible_caustics.api")
REDIS_DOWN = "The job store (Redis) is unreachable; try again shortly"
REDIS_RETRY_AFTER_S = 5
STORAGE_DOWN = "The job storage is unreachable; try again shortly"
STORAGE_RETRY_AFTER_S = 5


def _safe(value: Any) -> Any:
    if isinstance(value, float) and not math.isfinite(value):
        return str(value)
    if isinstance(value, (str, int, float, bool)) or value is None:
        return value
    if isinstance(value, (list, tuple)):
        return [_safe(v) for v in value]
    if isinstance(value, dict):
        return {str(k): _safe(v) for k, v in value.items()}
    return str(value)


async def _invalid(_request: Request, exc: RequestValidationError) -> JSONResponse:
    detail = []
    for e in exc.errors():
        item = {"loc": [p if isinstance(p, (str, int)) else str(p) for p in e.get("loc", ())],
                "msg": str(e.get("msg", "invalid")), "type": str(e.get("type", "value_error"))}
        if "input" in e:
            item["input"] = _safe(e["input"])
        detail.append(item)
    return JSONResponse({"detail": detail}, status_code=422)


async def _redis_down(_request: Request, exc: Exception) -> JSONResponse:
    log.warning("Redis unreachable: %s", exc)
    return JSONResponse({"detail": REDIS_DOWN}, status_code=503,
                        headers={"Retry-After": str(REDIS_RETRY_AFTER_S)})


async def _storage_down(_request: Request, exc: Exception) -> JSONResponse:
    log.warning("job storage unreachable: %s", exc)
    return JSONResponse({"detail": STORAGE_DOWN}, status_code=503,
                        headers={"Retry-After": str(STORAGE_RETRY_AFTER_S)})


async def _job_vanished(_request: Request, _exc: Exception) -> JSONResponse:
    return JSONResponse({"detail": "Job not found"}, status_code=404)


def _allow_all_methods(app: FastAPI):
    """405 with the methods the OpenAPI documents for the path (Starlette names only the
    first route's, and GET /api/jobs and POST /api/jobs are two routes)."""
    from fastapi.exception_handlers import http_exception_handler

    table: list[tuple[re.Pattern[str], str]] = []

    async def handler(request: Request, exc: StarletteHTTPException):
        if exc.status_code != 405:
            return await http_exception_handler(request, exc)
        if not table:
            for path, item in app.openapi()["paths"].items():
                pattern = re.sub(r"\\\{[^}]+\\\}", "[^/]+", re.escape(path))
                methods = ", ".join(sorted(m.upper() for m in item if m != "parameters"))
                table.append((re.compile(f"^{pattern}$"), methods))
        allow = next((m for rx, m in table if rx.match(request.url.path)),
                     (exc.headers or {}).get("Allow", ""))
        return JSONResponse({"detail": "Method Not Allowed"}, status_code=405,
                            headers={"Allow": allow})

    return handler


def install(app: FastAPI) -> None:
    app.add_exception_handler(StarletteHTTPException, _allow_all_methods(app))
    app.add_exception_handler(RequestValidationError, _invalid)  # type: ignore[arg-type]
    app.add_exception_handler(RedisError, _redis_down)
    app.add_exception_handler(StorageUnavailable, _storage_down)
    app.add_exception_handler(NoSuchJobError, _job_vanished)
