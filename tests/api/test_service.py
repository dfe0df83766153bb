"""`serve` as a user runs it: embedded Redis (no REDIS_URL), one worker, the API; stopped
with SIGTERM it leaves no process behind, and its jobs survive a restart."""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys

import pytest

from tests.conftest import ROOT, target_png, wait_for

pytestmark = pytest.mark.slow


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _start(storage, port, log):
    env = {k: v for k, v in os.environ.items() if k not in ("REDIS_URL",)}
    env.update(EDIBLE_CAUSTICS_STORAGE_DIR=str(storage), PYTHONUNBUFFERED="1")
    return subprocess.Popen([sys.executable, "-m", "worker.service", "serve", "--port",
                             str(port)], cwd=ROOT, env=env, stdout=log,
                            stderr=subprocess.STDOUT)


def _children(pid: int) -> list[int]:
    out = subprocess.run(["ps", "-eo", "pid=,ppid=,sid="], capture_output=True, text=True)
    rows = [tuple(map(int, line.split())) for line in out.stdout.splitlines()]
    kids, frontier = [], [pid]
    while frontier:
        p = frontier.pop()
        for c, pp, _ in rows:
            if pp == p:
                kids.append(c)
                frontier.append(c)
    return kids


def test_serve_embedded_redis_and_restart(tmp_path):
    import httpx

    storage = tmp_path / "storage"
    port = _free_port()
    base = f"http://127.0.0.1:{port}"
    log = open(tmp_path / "serve.log", "wb")

    def healthy():
        try:
            h = httpx.get(f"{base}/api/health", timeout=2).json()
        except httpx.HTTPError:
            return None
        return h if h["redis"] == "ok" and h["workers"] == 1 else None

    proc = _start(storage, port, log)
    try:
        wait_for(healthy, 60, 0.5, what="serve to be up with one worker")
        kids = _children(proc.pid)
        assert len(kids) >= 2  # redis-server and the worker
        assert (storage / "redis" / "redis.conf").is_file()
        r = httpx.post(f"{base}/api/jobs", data={"preset": "draft"},
                       files={"image": ("t.png", target_png(), "image/png")})
        assert r.status_code == 202, r.text
        job_id = r.json()["id"]
        info = wait_for(lambda: (lambda i: i if i["status"] in ("succeeded", "failed") else
                                 None)(httpx.get(f"{base}/api/jobs/{job_id}").json()),
                        240, 0.5, what="the design")
        assert info["status"] == "succeeded", info
    finally:
        proc.send_signal(signal.SIGTERM)
        proc.wait(60)
    wait_for(lambda: not any(os.path.exists(f"/proc/{k}") and
                             open(f"/proc/{k}/stat").read().split()[2] != "Z" for k in kids),
             20, what="the children to exit")

    proc = _start(storage, port, log)
    try:
        wait_for(healthy, 60, 0.5, what="serve to come back")
        info = httpx.get(f"{base}/api/jobs/{job_id}").json()
        assert info["status"] == "succeeded" and "mold.stl" in info["links"]["files"]
        assert [j["id"] for j in httpx.get(f"{base}/api/jobs").json()["jobs"]] == [job_id]
    finally:
        proc.send_signal(signal.SIGTERM)
        proc.wait(60)
