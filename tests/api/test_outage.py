"""Redis outages: the API answers 503 with Retry-After and a plain reason (never 500) and
writes nothing for a request it cannot queue. Each test runs its own redis-server on a free
port and kills only that one."""

from __future__ import annotations

import shutil
import subprocess

import pytest

from tests.conftest import bearer, free_port, target_png, wait_for


@pytest.fixture
def own_redis(tmp_path):
    exe = shutil.which("redis-server")
    if exe is None:
        pytest.skip("no redis-server binary (apt-get install redis-server)")
    port = free_port()
    proc = subprocess.Popen([exe, "--port", str(port), "--bind", "127.0.0.1", "--save", "",
                             "--appendonly", "no", "--dir", str(tmp_path)],
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    from redis import Redis

    conn = Redis(port=port, socket_connect_timeout=1)
    wait_for(lambda: _ping(conn), 10, 0.1, what="our redis-server")
    yield proc, f"redis://127.0.0.1:{port}/0"
    if proc.poll() is None:
        proc.kill()
        proc.wait(5)


def _ping(conn) -> bool:
    try:
        return bool(conn.ping())
    except Exception:
        return False


def test_api_answers_503_while_redis_is_down(client, settings, own_redis):
    from core.config import get_settings

    proc, url = own_redis
    s = settings.model_copy(update={"redis_url": url})
    client.app.dependency_overrides[get_settings] = lambda: s
    files = {"image": ("t.png", target_png(), "image/png")}
    r = client.post("/api/jobs", data={"preset": "draft"}, files=files)
    assert r.status_code == 202
    job_id, auth = r.json()["id"], bearer(r.json()["token"])
    proc.kill()
    proc.wait(5)
    answers = [client.get(f"/api/jobs/{job_id}", headers=auth),
               client.post(f"/api/jobs/{job_id}/cancel", headers=auth),
               client.delete(f"/api/jobs/{job_id}", headers=auth),
               client.post("/api/jobs", data={"preset": "draft"}, files=files),
               client.post("/api/jobs", data={"preset": "draft"}, files=files,
                           headers={"Idempotency-Key": "k1"})]
    for r in answers:
        assert r.status_code == 503, (r.request.method, r.request.url, r.status_code, r.text)
        assert int(r.headers["retry-after"]) > 0
        assert r.json() == {"detail": "The job store (Redis) is unreachable; try again shortly"}
    assert client.get("/api/health").status_code == 503
    assert "edible_caustics_redis_up 0.0" in client.get("/metrics").text
    # nothing was written for the refused submissions: only the first job's folder is there
    assert [p.name for p in s.storage_dir.iterdir() if p.is_dir()] == [job_id]
    # the job itself is still there (DELETE was refused, not half done)
    assert (s.storage_dir / job_id / "params.json").is_file()


def test_a_poll_gives_up_on_a_frozen_redis_by_its_deadline(client, settings, own_redis,
                                                           monkeypatch):
    """A status poll whose Redis read hangs (the server stopped, SIGSTOP: it answers nothing)
    is a 503 with Retry-After by ``POLL_DEADLINE_S``, whatever the client's own socket
    timeout: here the deadline is set under it, 1 s against 5 s."""
    import os
    import signal
    import time

    from app.api.routes import jobs
    from core.config import get_settings

    proc, url = own_redis
    s = settings.model_copy(update={"redis_url": url, "status_cache_s": 0.0})
    client.app.dependency_overrides[get_settings] = lambda: s
    r = client.post("/api/jobs", data={"preset": "draft"},
                    files={"image": ("t.png", target_png(), "image/png")})
    assert r.status_code == 202
    job_id, auth = r.json()["id"], bearer(r.json()["token"])
    assert client.get(f"/api/jobs/{job_id}", headers=auth).status_code == 200
    monkeypatch.setattr(jobs, "POLL_DEADLINE_S", 1.0)
    os.kill(proc.pid, signal.SIGSTOP)
    try:
        t0 = time.monotonic()
        frozen = client.get(f"/api/jobs/{job_id}", headers=auth)
        took = time.monotonic() - t0
    finally:
        os.kill(proc.pid, signal.SIGCONT)
    assert frozen.status_code == 503 and int(frozen.headers["retry-after"]) > 0
    assert "Redis" in frozen.json()["detail"]
    assert took < 4.0, took  # the deadline's 1 s, not the socket's 5 s
