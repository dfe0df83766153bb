"""Fixtures for the API and browser tiers: a real Redis (DB 15, flushed per test), storage in
tmp_path, real worker processes started as subprocesses. Every wait is bounded."""

from __future__ import annotations

import io
import os
import subprocess
import sys
import time
from collections.abc import Callable, Iterator
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
TEST_REDIS_URL = os.environ.get("EDIBLE_CAUSTICS_TEST_REDIS_URL", "redis://127.0.0.1:6379/15")


def _redis():
    from redis import Redis

    return Redis.from_url(TEST_REDIS_URL, socket_connect_timeout=2)


@pytest.fixture
def redis_conn():
    from redis.exceptions import ConnectionError as RedisConnectionError

    conn = _redis()
    try:
        conn.ping()
    except (RedisConnectionError, OSError) as exc:
        # CI starts redis-server before the tests (.ci/run); this only fires elsewhere.
        pytest.skip(f"no Redis server at {TEST_REDIS_URL}: {exc}")
    conn.flushdb()
    yield conn
    conn.flushdb()


@pytest.fixture
def settings(tmp_path, redis_conn, monkeypatch):
    from core.config import Settings, get_settings

    env = {"REDIS_URL": TEST_REDIS_URL, "EDIBLE_CAUSTICS_STORAGE_DIR": str(tmp_path / "storage"),
           "EDIBLE_CAUSTICS_QUEUE_NAME": "test-designs"}
    for k, v in env.items():
        monkeypatch.setenv(k, v)
    get_settings.cache_clear()
    s = Settings()
    s.storage_dir.mkdir(parents=True)
    yield s
    get_settings.cache_clear()


def app_client(settings):
    """A TestClient of a fresh app that reads ``settings`` (enter it to run the app's
    start-up and shut-down)."""
    from fastapi.testclient import TestClient

    from app.main import create_app
    from core.config import get_settings

    app = create_app()
    app.dependency_overrides[get_settings] = lambda: settings
    return TestClient(app)


@pytest.fixture
def client(settings):
    with app_client(settings) as c:
        yield c


def worker_env(settings) -> dict[str, str]:
    env = dict(os.environ)
    env.update(REDIS_URL=TEST_REDIS_URL, EDIBLE_CAUSTICS_STORAGE_DIR=str(settings.storage_dir),
               EDIBLE_CAUSTICS_QUEUE_NAME=settings.queue_name, PYTHONUNBUFFERED="1")
    return env


@pytest.fixture
def start_worker(settings, tmp_path) -> Iterator[Callable[..., subprocess.Popen]]:
    """Start `python -m worker.service worker [--burst]`; all are stopped after the test."""
    procs: list[subprocess.Popen] = []

    def start(burst: bool = True) -> subprocess.Popen:
        log = open(tmp_path / f"worker-{len(procs)}.log", "wb")
        cmd = [sys.executable, "-m", "worker.service", "worker"] + (["--burst"] if burst else [])
        p = subprocess.Popen(cmd, cwd=ROOT, env=worker_env(settings), stdout=log,
                             stderr=subprocess.STDOUT, start_new_session=True)
        procs.append(p)
        return p

    yield start
    for p in procs:
        if p.poll() is None:
            p.terminate()  # an idle worker may sit in its blocking dequeue: don't wait long
            try:
                p.wait(3)
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait(5)
    for f in sorted(tmp_path.glob("worker-*.log")):
        sys.stderr.write(f"--- {f.name} (tail) ---\n{f.read_text(errors='replace')[-3000:]}\n")


def wait_for(predicate: Callable[[], object], timeout_s: float, interval_s: float = 0.25,
             what: str = "condition"):
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        value = predicate()
        if value:
            return value
        time.sleep(interval_s)
    raise AssertionError(f"timed out after {timeout_s:g} s waiting for {what}")


def target_png(size: int = 96) -> bytes:
    """A small grayscale target: a bright ring on a dark background."""
    import numpy as np
    from PIL import Image

    yy, xx = np.mgrid[:size, :size]
    r = np.hypot(xx - size / 2, yy - size / 2) / (size / 2)
    img = (np.clip(1.0 - np.abs(r - 0.55) / 0.2, 0, 1) * 220 + 20).astype("uint8")
    buf = io.BytesIO()
    Image.fromarray(img, mode="L").save(buf, format="PNG")
    return buf.getvalue()


def bearer(token: str) -> dict[str, str]:
    return {"Authorization": f"Bearer {token}"}


def submit(client, data: dict | None = None, image: bytes | None = None, headers=None):
    """POST a job; returns (id, headers that reach it). Asserts the 202."""
    r = client.post("/api/jobs", data=data or {}, headers=headers or {},
                    files={"image": ("t.png", image or target_png(), "image/png")})
    assert r.status_code == 202, r.text
    body = r.json()
    return body["id"], bearer(body["token"])


@pytest.fixture
def api_key(settings):
    """A fresh API key (large budgets allowed) in the test's storage: (name, key)."""
    from core import keys

    return "tester", keys.create(settings.storage_dir, "tester", max_active=4, large=True)


def free_port() -> int:
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture
def live_api(settings, tmp_path):
    """A real uvicorn serving the app on a free port (no worker); yields a function that
    starts it with extra environment and returns its base URL."""
    import httpx

    procs: list[subprocess.Popen] = []

    def start(**env_extra: str) -> str:
        port = free_port()
        log = open(tmp_path / f"uvicorn-{len(procs)}.log", "wb")
        env = {**worker_env(settings), **env_extra}
        proc = subprocess.Popen([sys.executable, "-m", "uvicorn", "app.main:app", "--host",
                                 "127.0.0.1", "--port", str(port), "--no-proxy-headers"],
                                cwd=ROOT, env=env,
                                stdout=log, stderr=subprocess.STDOUT, start_new_session=True)
        procs.append(proc)
        base = f"http://127.0.0.1:{port}"

        def up():
            try:
                return httpx.get(f"{base}/api/options", timeout=2).status_code == 200
            except httpx.HTTPError:
                return False

        wait_for(up, 30, what="uvicorn to answer")
        return base

    start.procs = procs  # type: ignore[attr-defined]
    yield start
    for p in procs:
        p.terminate()
        try:
            p.wait(10)
        except subprocess.TimeoutExpired:
            p.kill()
            p.wait(5)
