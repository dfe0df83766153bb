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
