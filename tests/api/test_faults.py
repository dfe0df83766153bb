"""Faults with the real parts (issue 26): SeaweedFS as S3, the test Redis, an API under
uvicorn and two worker processes, each worker with its own storage and scratch folder.

- The store SIGKILLed while a design runs: every answer meanwhile is 503 with Retry-After
  (never a 500, never a reset connection) but a running job's status poll, which Redis
  answers (200), /api/health names the storage as down and still
  counts both workers (one of them idle), and once the store is back the design ends
  succeeded in its first attempt, its files downloadable.
- A worker SIGKILLed with its work horse in the middle of a design: the job is abandoned
  within three 5 s beats, re-queued by RQ's own clean-up and resumed by the other worker
  from the checkpoint in the bucket (it starts from an iteration > 0); health stops counting
  the dead worker; a restarted worker sweeps the dead horse's scratch folder.
- After each job is deleted, none of its keys is in the bucket and no byte of it in any
  worker's scratch folder.
- With no retries left, a killed worker's job fails with a reason that says so.
- Health counts a worker idle for many beats, and drops a SIGKILLed one within three.
"""

from __future__ import annotations

import time

import httpx
import pytest

from tests.api.cluster import PRESET, Cluster, alive
from tests.conftest import TEST_REDIS_URL, target_png, wait_for

pytestmark = pytest.mark.slow


@pytest.fixture
def cluster(tmp_path, redis_conn):
    c = Cluster(tmp_path, TEST_REDIS_URL, extra_env={"EDIBLE_CAUSTICS_STATUS_CACHE_S": "0"})
    c.start_s3()
    try:
        yield c
    finally:
        c.stop()
        import sys

        for name in ["api", *(f"worker-{n}" for n in c.workers)]:
            sys.stderr.write(f"--- {name}.log (tail) ---\n{c.tail(name)}\n")


def _submit(base: str, **fields: str) -> tuple[str, dict]:
    r = httpx.post(f"{base}/api/jobs", data={**PRESET, **fields},
                   files={"image": ("ring.png", target_png(), "image/png")}, timeout=30)
    assert r.status_code == 202, r.text
    return r.json()["id"], {"Authorization": f"Bearer {r.json()['token']}"}


def _info(base: str, job_id: str, auth: dict) -> dict | None:
    r = httpx.get(f"{base}/api/jobs/{job_id}", headers=auth, timeout=30)
    return r.json() if r.status_code == 200 else None


def _ended(base: str, job_id: str, auth: dict) -> dict | None:
    info = _info(base, job_id, auth)
    return info if info and info["status"] in ("succeeded", "failed", "cancelled") else None


def _health(base: str) -> dict:
    return httpx.get(f"{base}/api/health", timeout=30).json()


def _has_checkpoint(c: Cluster, job_id: str) -> bool:
    return any(k.endswith(f"{job_id}/checkpoint.npz") for k in c.bucket_keys())


def _deleted_leaves_nothing(c: Cluster, base: str, job_id: str, auth: dict) -> None:
    r = httpx.delete(f"{base}/api/jobs/{job_id}", headers=auth, timeout=30)
    assert r.status_code == 204, r.text
    wait_for(lambda: not [k for k in c.bucket_keys() if job_id in k], 30, 0.5,
             what="the job's keys to leave the bucket")
    wait_for(lambda: c.scratch_bytes() == 0, 30, 0.5,
             what="the workers' scratch folders to be empty")


def test_store_outage_mid_design(cluster):
    c = cluster
    base = c.start_api()
    c.start_worker("a")
    c.start_worker("b")
    wait_for(lambda: _health(base)["workers"] == 2, 60, 0.5, what="both workers to count")
    job_id, auth = _submit(base, iterations="400", checkpoint_every="10")
    wait_for(lambda: _has_checkpoint(c, job_id), 240, 0.3, what="the first checkpoint")
    running = _info(base, job_id, auth)
    assert running["status"] == "running", running

    c.kill_s3()
    codes: dict[str, set[int]] = {}
    files = {"image": ("ring.png", target_png(), "image/png")}
    t_end = time.monotonic() + 12  # the outage: a dozen seconds of requests
    while time.monotonic() < t_end:
        answers = {
            "status": httpx.get(f"{base}/api/jobs/{job_id}", headers=auth, timeout=30),
            "preview": httpx.get(f"{base}/api/jobs/{job_id}/preview.png", headers=auth,
                                 timeout=30),
            "file": httpx.get(f"{base}/api/jobs/{job_id}/files/loss.csv", headers=auth,
                              timeout=30),
            "submit": httpx.post(f"{base}/api/jobs", data=PRESET, files=files, timeout=30),
            "health": httpx.get(f"{base}/api/health", timeout=30),
        }
        for what, r in answers.items():
            codes.setdefault(what, set()).add(r.status_code)
            if what == "status" and r.status_code == 200:
                # a running job's poll is answered from Redis and the files listed before
                assert r.json()["status"] == "running", r.json()
                continue
            assert r.status_code == 503, (what, r.status_code, r.text)
            assert int(r.headers["retry-after"]) > 0, (what, r.headers)
            assert "unreachable" in r.text, r.text
        h = answers["health"].json()
        assert h["storage"] == "unreachable" and h["redis"] == "ok", h
        # the busy worker and the idle one both count while the store is down
        assert h["workers"] == 2, h
        time.sleep(0.5)
    assert codes["status"] <= {200, 503}, codes
    assert answers["file"].json() == {
        "detail": "The job storage is unreachable; try again shortly"}

    c.start_s3()
    wait_for(lambda: _health(base)["status"] == "ok", 60, 0.5, what="health to say ok")
    info = wait_for(lambda: _ended(base, job_id, auth), 300, 0.5, what="the design to end")
    assert info["status"] == "succeeded", info
    assert info["attempt"] == 1, info  # it waited for the store, it was not restarted
    mold = httpx.get(f"{base}/api/jobs/{job_id}/files/mold.stl", headers=auth, timeout=60)
    assert mold.status_code == 200 and len(mold.content) > 10_000
    result = httpx.get(f"{base}/api/jobs/{job_id}/files/result.json", headers=auth,
                       timeout=30).json()
    assert result["resumed_from_iteration"] is None  # one run from start to end
    _deleted_leaves_nothing(c, base, job_id, auth)


def _worker_of(c: Cluster, horse_pid: int) -> str:
    from pathlib import Path

    ppid = int(Path(f"/proc/{horse_pid}/stat").read_text().rsplit(")", 1)[1].split()[1])
    return next(n for n, p in c.workers.items() if p.pid == ppid)


def test_killed_worker_job_resumes_on_the_other(cluster):
    from redis import Redis
    from rq.job import Job

    c = cluster
    base = c.start_api()
    c.start_worker("a")
    c.start_worker("b")
    wait_for(lambda: _health(base)["workers"] == 2, 60, 0.5, what="both workers to count")
    job_id, auth = _submit(base, iterations="1500", checkpoint_every="10")
    wait_for(lambda: _has_checkpoint(c, job_id), 240, 0.3, what="the first checkpoint")
    conn = Redis.from_url(TEST_REDIS_URL)
    first = Job.fetch(job_id, connection=conn)
    horse, worker_rq = first.meta["pid"], first.meta["ran_on"]["worker"]
    name = _worker_of(c, horse)
    other = "b" if name == "a" else "a"

    killed_at = time.monotonic()
    c.kill_worker(name, horse)
    wait_for(lambda: not alive(horse), 10, 0.05, what="the killed work horse to die")

    def resumed():
        info = _info(base, job_id, auth)
        return info if info and info["status"] == "running" and info.get("attempt") == 2 \
            else None

    # three missed 5 s beats, then RQ's clean-up re-queues it (the old 30 s beat: 116 s)
    info = wait_for(resumed, 60, 0.25, what="the job to run again on the other worker")
    import sys

    sys.stderr.write(f"job ran again {time.monotonic() - killed_at:.1f} s after its worker "
                     "died\n")
    assert info["ran_on"]["worker"] != worker_rq, info
    # the dead worker stops counting, the live one counts
    wait_for(lambda: _health(base)["workers"] == 1, 30, 0.5, what="health to drop the dead")

    # a restarted worker (same machine, same scratch folder) sweeps the dead horse's folder
    assert (c.scratch(name) / job_id).is_dir()
    c.start_worker(name)
    wait_for(lambda: not (c.scratch(name) / job_id).exists(), 60, 0.5,
             what="the restarted worker to sweep the dead horse's scratch folder")

    info = wait_for(lambda: _ended(base, job_id, auth), 400, 0.5, what="the resumed design")
    assert info["status"] == "succeeded", info
    assert info["attempt"] == 2 and info["ran_on"]["worker"] != worker_rq, info
    result = httpx.get(f"{base}/api/jobs/{job_id}/files/result.json", headers=auth,
                       timeout=30).json()
    assert (result["resumed_from_iteration"] or 0) >= 10, result["resumed_from_iteration"]
    assert c.workers[other].poll() is None
    _deleted_leaves_nothing(c, base, job_id, auth)


def test_job_that_fails_every_attempt_says_why(tmp_path, redis_conn):
    """With no retries allowed, a worker SIGKILLed mid-design fails its job within three
    beats and a clean-up, with the reason a user can act on (not 'running' forever)."""
    from redis import Redis
    from rq.job import Job

    from core.contract import WORKER_DIED

    c = Cluster(tmp_path, TEST_REDIS_URL, extra_env={"EDIBLE_CAUSTICS_KILL_RETRIES": "0",
                                                     "EDIBLE_CAUSTICS_STATUS_CACHE_S": "0"})
    c.start_s3()
    try:
        base = c.start_api()
        c.start_worker("a")
        job_id, auth = _submit(base, iterations="1500", checkpoint_every="10")
        wait_for(lambda: _has_checkpoint(c, job_id), 240, 0.3, what="the first checkpoint")
        horse = Job.fetch(job_id, connection=Redis.from_url(TEST_REDIS_URL)).meta["pid"]
        c.kill_worker("a", horse)
        info = wait_for(lambda: _ended(base, job_id, auth), 60, 0.5, what="the job to fail")
        assert info["status"] == "failed" and info["error"] == WORKER_DIED, info
        assert info["attempt"] == 1
    finally:
        c.stop()


def test_health_counts_an_idle_worker_and_drops_a_dead_one(client, start_worker, monkeypatch):
    """With a 1 s beat, a worker that has been idle for many beats still counts (RQ's own
    idle loop beats only every 405 s, and a fixed 120 s window dropped idle workers); once
    SIGKILLed it stops counting within three beats and the slack."""
    import os
    import signal

    monkeypatch.setenv("EDIBLE_CAUSTICS_WORKER_HEARTBEAT_S", "1")
    worker = start_worker(burst=False)
    wait_for(lambda: client.get("/api/health").json()["workers"] == 1, 60, 0.25,
             what="the worker to count")
    seen = []
    t_end = time.monotonic() + 3 * 1 + 5 + 6  # idle for longer than its window
    while time.monotonic() < t_end:
        seen.append(client.get("/api/health").json()["workers"])
        time.sleep(0.5)
    assert set(seen) == {1}, seen
    os.killpg(worker.pid, signal.SIGKILL)
    worker.wait(10)
    wait_for(lambda: client.get("/api/health").json()["workers"] == 0, 30, 0.5,
             what="the dead worker to stop counting")
