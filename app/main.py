"""The HTTP API and the static page. Never imports Mitsuba: designs run in the worker."""

from __future__ import annotations

from pathlib import Path

from fastapi import FastAPI
from fastapi.staticfiles import StaticFiles

from app.api.routes import health, jobs, options

FRONTEND_DIR = Path(__file__).resolve().parent.parent / "frontend"


def create_app() -> FastAPI:
    app = FastAPI(
        title="Edible Caustics",
        summary="Design a jelly whose top surface refracts a lamp's light into your picture.",
        version="0.1.0",
    )
    app.include_router(health.router)
    app.include_router(jobs.router)
    app.include_router(options.router)
    if FRONTEND_DIR.is_dir():
        app.mount("/", StaticFiles(directory=FRONTEND_DIR, html=True), name="frontend")
    return app


app = create_app()
