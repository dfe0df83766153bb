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


def _start(storage, port, log, **extra):
    env = {k: v for k, v in os.environ.items() if k not in ("REDIS_URL",)}
    env.update(EDIBLE_CAUSTICS_STORAGE_DIR=str(storage), PYTHONUNBUFFERED="1", **extra)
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
        job_id, auth = r.json()["id"], {"Authorization": f"Bearer {r.json()['token']}"}
        info = wait_for(lambda: (lambda i: i if i["status"] in ("succeeded", "failed") else
                                 None)(httpx.get(f"{base}/api/jobs/{job_id}",
                                                 headers=auth).json()),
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
        info = httpx.get(f"{base}/api/jobs/{job_id}", headers=auth).json()
        assert info["status"] == "succeeded" and "mold.stl" in info["links"]["files"]
    finally:
        proc.send_signal(signal.SIGTERM)
        proc.wait(60)


def test_redis_killed_mid_design_under_serve(tmp_path):
    """Freeze, then SIGKILL serve's embedded redis-server while a design optimises: every
    answer meanwhile is 200 or 503 (never 500), serve starts Redis again by itself (its
    append-only file keeps the job), and the design finishes."""
    import httpx

    storage = tmp_path / "storage"
    port = _free_port()
    base = f"http://127.0.0.1:{port}"
    log = open(tmp_path / "serve.log", "wb")
    # every poll reads Redis (no status cache), so the outage cannot hide behind the cache
    proc = _start(storage, port, log, EDIBLE_CAUSTICS_STATUS_CACHE_S="0")
    try:
        wait_for(lambda: _health(base), 60, 0.5, what="serve to be up with one worker")
        r = httpx.post(f"{base}/api/jobs", data={"preset": "draft", "iterations": "300"},
                       files={"image": ("t.png", target_png(), "image/png")})
        assert r.status_code == 202, r.text
        job_id, auth = r.json()["id"], {"Authorization": f"Bearer {r.json()['token']}"}
        url = f"{base}/api/jobs/{job_id}"
        wait_for(lambda: httpx.get(url, headers=auth).json().get("stage") == "optimize", 120,
                 0.3, what="the optimisation to start")
        redis_pid = next(k for k in _children(proc.pid)
                         if b"redis-server" in open(f"/proc/{k}/cmdline", "rb").read())
        # Frozen first (a deterministic outage: it answers nothing, and serve cannot tell),
        # then killed (serve starts it again within a second or so).
        os.kill(redis_pid, signal.SIGSTOP)
        try:
            frozen = httpx.get(url, headers=auth, timeout=30)
            assert frozen.status_code == 503 and int(frozen.headers["retry-after"]) > 0
            assert "Redis" in frozen.json()["detail"]
        finally:
            os.kill(redis_pid, signal.SIGKILL)
        codes = []

        def ended():
            try:
                r = httpx.get(url, headers=auth, timeout=10)
            except httpx.HTTPError:
                return None
            codes.append(r.status_code)
            return r.json() if r.status_code == 200 and r.json()["status"] in (
                "succeeded", "failed", "cancelled") else None

        info = wait_for(ended, 240, 0.1, what="the design to end after the outage")
        assert 500 not in codes and set(codes) <= {200, 503}, codes
        assert info["status"] == "succeeded", info
        new_pid = next(k for k in _children(proc.pid)
                       if b"redis-server" in open(f"/proc/{k}/cmdline", "rb").read())
        assert new_pid != redis_pid
    finally:
        proc.send_signal(signal.SIGTERM)
        proc.wait(60)


def _health(base):
    import httpx

    try:
        h = httpx.get(f"{base}/api/health", timeout=2).json()
    except (httpx.HTTPError, ValueError):
        return None
    return h if h["redis"] == "ok" and h["workers"] == 1 else None


LONG_DRAFT = 20000  # iterations: longer than serve's warm shutdown on an idle machine


def test_restart_serve_with_jobs_queued_and_running(tmp_path):
    """SIGTERM serve while one design runs and another waits: after the restart both end
    succeeded, none is lost or stuck, and the running one resumed from its checkpoint. It is
    LONG_DRAFT draft iterations, 1.1 ms each on an idle 2-core machine (22 s) and about 4 ms
    under load, so it outlasts serve's 10 s warm shutdown either way."""
    import httpx

    storage = tmp_path / "storage"
    port = _free_port()
    base = f"http://127.0.0.1:{port}"
    log = open(tmp_path / "serve.log", "wb")
    proc = _start(storage, port, log)
    jobs = {}
    try:
        wait_for(lambda: _health(base), 60, 0.5, what="serve to be up with one worker")
        for iterations in (str(LONG_DRAFT), "40"):
            r = httpx.post(f"{base}/api/jobs", data={"preset": "draft", "iterations": iterations},
                           files={"image": ("t.png", target_png(), "image/png")})
            assert r.status_code == 202, r.text
            jobs[r.json()["id"]] = {"Authorization": f"Bearer {r.json()['token']}"}
        first, second = jobs
        wait_for(lambda: (httpx.get(f"{base}/api/jobs/{first}", headers=jobs[first]).json()
                          .get("iteration") or 0) >= 30, 120, 0.3,
                 what="the first design to be under way")
        assert httpx.get(f"{base}/api/jobs/{second}", headers=jobs[second]).json()[
            "status"] == "queued"
    finally:
        proc.send_signal(signal.SIGTERM)
        proc.wait(90)
    proc = _start(storage, port, log)
    try:
        wait_for(lambda: _health(base), 60, 0.5, what="serve to come back")

        def both_ended():
            infos = [httpx.get(f"{base}/api/jobs/{j}", headers=h).json()
                     for j, h in jobs.items()]
            return infos if all(i["status"] in ("succeeded", "failed", "cancelled")
                                for i in infos) else None

        infos = wait_for(both_ended, 300, 1.0, what="both designs to end after the restart")
        assert [i["status"] for i in infos] == ["succeeded", "succeeded"], infos
        assert "resumed from its checkpoint at iteration" in infos[0]["notice"], infos[0]
        result = httpx.get(f"{base}/api/jobs/{first}/files/result.json",
                           headers=jobs[first]).json()
        assert result["resumed_from_iteration"] >= 30, result["resumed_from_iteration"]
        assert result["iterations"] == LONG_DRAFT
    finally:
        proc.send_signal(signal.SIGTERM)
        proc.wait(90)
