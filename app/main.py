"""The HTTP API and the static page. Never imports Mitsuba: designs run in the worker."""

from __future__ import annotations

from contextlib import asynccontextmanager
from pathlib import Path

from fastapi import FastAPI
from fastapi.staticfiles import StaticFiles
from starlette.routing import Match, Mount

from app.api import docs, errors
from app.api.routes import health, jobs, metrics, options, tag
from app.core.maintenance import Maintenance
from app.core.security import SecurityMiddleware
from core.config import get_settings

FRONTEND_DIR = Path(__file__).resolve().parent.parent / "frontend"


class PageMount(Mount):
    """The page at /, but never for /api/...: a wrong method on an API route then gets that
    route's 405 and Allow header, not the static files' 'GET, HEAD'."""

    def matches(self, scope):  # type: ignore[no-untyped-def]
        if scope["type"] == "http" and scope["path"].startswith(("/api/", "/metrics")):
            return Match.NONE, {}
        return super().matches(scope)


def _optional_auth(app: FastAPI) -> None:
    """Say in the OpenAPI that the bearer is optional (``{}`` is the alternative): a job
    route without it answers 404 like any job that is not yours, not 401."""
    plain = app.openapi

    def openapi() -> dict:
        if app.openapi_schema is None:
            schema = plain()
            for item in schema.get("paths", {}).values():
                for op in item.values():
                    if isinstance(op, dict) and op.get("security"):
                        op["security"] = [{}, *op["security"]]
            app.openapi_schema = schema
        return app.openapi_schema

    app.openapi = openapi  # type: ignore[method-assign]


def create_app() -> FastAPI:
    @asynccontextmanager
    async def lifespan(app: FastAPI):
        chores = Maintenance(lambda: app.dependency_overrides.get(get_settings, get_settings)())
        chores.start()
        yield
        chores.stop()

    app = FastAPI(
        title="Edible Caustics",
        summary="Design a jelly whose top surface refracts a lamp's light into your picture.",
        version="0.2.0", lifespan=lifespan, docs_url=None, redoc_url=None,
    )
    errors.install(app)
    app.add_middleware(SecurityMiddleware, index_html=FRONTEND_DIR / "index.html",
                       path_csp=docs.install(app))
    for module in (health, jobs, options, metrics, tag):
        app.include_router(module.router)
    _optional_auth(app)
    if FRONTEND_DIR.is_dir():
        app.router.routes.append(PageMount("/", StaticFiles(directory=FRONTEND_DIR, html=True),
                                           name="frontend"))
    return app


app = create_app()
