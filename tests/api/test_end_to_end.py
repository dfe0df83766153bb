"""A real worker process runs real designs (draft preset) submitted through the API."""

from __future__ import annotations

import os
import signal
import time

import pytest

from tests.conftest import bearer, target_png, wait_for

pytestmark = pytest.mark.slow

DRAFT = {"preset": "draft", "shape": "hemisphere", "size_mm": "80"}


TOKENS: dict[str, dict[str, str]] = {}


def _submit(client, **overrides):
    r = client.post("/api/jobs", data={**DRAFT, **overrides},
                    files={"image": ("ring.png", target_png(), "image/png")})
    assert r.status_code == 202, r.text
    TOKENS[r.json()["id"]] = bearer(r.json()["token"])
    return r.json()["id"]


def _status(client, job_id):
    r = client.get(f"/api/jobs/{job_id}", headers=TOKENS[job_id])
    assert r.status_code == 200
    return r.json()


def _ended(client, job_id):
    info = _status(client, job_id)
    return info if info["status"] in ("succeeded", "failed", "cancelled") else None


def test_draft_design_end_to_end(client, start_worker, settings, redis_conn, monkeypatch):
    import json

    import trimesh

    from core.config import get_settings
    from tests.api.test_webhooks import Receiver, verify

    receiver = Receiver()
    monkeypatch.setenv("EDIBLE_CAUSTICS_WEBHOOK_ALLOW_PRIVATE", "true")
    monkeypatch.setenv("EDIBLE_CAUSTICS_WEBHOOK_PORTS", "[]")  # the receiver's random port
    client.app.dependency_overrides[get_settings] = lambda: settings.model_copy(
        update={"webhook_allow_private": True, "webhook_ports": ()})
    r = client.post("/api/jobs", data={**DRAFT, "callback_url": receiver.url},
                    files={"image": ("ring.png", target_png(), "image/png")})
    assert r.status_code == 202, r.text
    job_id, secret = r.json()["id"], r.json()["webhook_secret"]
    TOKENS[job_id] = bearer(r.json()["token"])
    worker = start_worker(burst=True)
    seen_running = wait_for(lambda: _status(client, job_id)["status"] != "queued", 60,
                            what="the worker to take the job")
    assert seen_running
    info = wait_for(lambda: _ended(client, job_id), 240, 0.5, what="the design to end")
    assert info["status"] == "succeeded", info
    assert info["percent"] == 100.0 and info["error"] is None
    files = info["links"]["files"]
    for name in ("mold.stl", "jelly.stl", "caustic.png", "recipe.md", "result.json"):
        assert name in files, (name, files)
    auth = TOKENS[job_id]
    r = client.get(files["mold.stl"], headers=auth)
    assert r.status_code == 200
    assert f"mold-{job_id[:8]}.stl" in r.headers["content-disposition"]
    # stored gzipped (storage.compressed), sent as stored to a client that accepts gzip
    assert r.headers["content-encoding"] == "gzip"
    import gzip
    assert r.content == gzip.decompress(
        (settings.storage_dir / job_id / "mold.stl.gz").read_bytes())
    assert not (settings.storage_dir / job_id / "mold.stl").exists()
    mold = trimesh.load(trimesh.util.wrap_as_stream(r.content), file_type="stl")
    assert len(mold.faces) > 100 and mold.area > 0
    pv = client.get(f"/api/jobs/{job_id}/preview.png", headers=auth)
    assert pv.status_code == 200 and pv.content[:8] == b"\x89PNG\r\n\x1a\n"
    assert (settings.storage_dir / job_id / "status.json").is_file()
    # the checkpoint goes when the design succeeds (only a stopped one resumes)
    assert not (settings.storage_dir / job_id / "checkpoint.npz").exists()
    worker.wait(30)
    # the worker told the callback, signed (a burst worker delivers before it leaves)
    receiver.close()
    assert len(receiver.got) == 1, receiver.got
    headers, body, _ = receiver.got[0]
    assert verify(secret, headers, body)
    assert json.loads(body)["type"] == "job.succeeded" and json.loads(body)["data"]["id"] == job_id
    # the metrics counted it (the worker writes them to Redis; the API reads them)
    text = client.get("/metrics").text
    assert "edible_caustics_queue_depth 0.0" in text
    assert 'edible_caustics_jobs_ended_total{state="succeeded"} 1.0' in text
    assert "edible_caustics_job_duration_seconds_count 1.0" in text
    # Finished jobs are still known (from status.json) once Redis has forgotten them.
    redis_conn.flushdb()
    assert _status(client, job_id)["status"] == "succeeded"
    assert mold.is_watertight and mold.is_volume
    # DELETE removes the job and its files
    assert client.delete(f"/api/jobs/{job_id}", headers=auth).status_code == 204
    assert not (settings.storage_dir / job_id).exists()
    assert client.get(f"/api/jobs/{job_id}", headers=auth).status_code == 404


def test_cancel_running_job(client, start_worker):
    job_id = _submit(client, iterations="5000")
    start_worker(burst=True)
    wait_for(lambda: _status(client, job_id).get("stage") == "optimize", 120,
             what="the optimisation to start")
    r = client.post(f"/api/jobs/{job_id}/cancel", headers=TOKENS[job_id])
    # taken: still stopping, or stopped already (a draft iteration checks the flag, so the
    # design can end before this very answer is made)
    assert r.status_code == 200
    assert r.json()["cancel_requested"] is True or r.json()["status"] == "cancelled", r.json()
    info = wait_for(lambda: _ended(client, job_id), 60, what="the cancel to take effect")
    assert info["status"] == "cancelled" and info["error"] is None


def test_killed_work_horse_is_requeued_then_fails(client, start_worker, settings):
    """SIGKILL the work horse on every attempt: each time but the last RQ's Retry re-queues
    the job and it resumes from the checkpoint in the storage (the scratch folder's copy is
    removed after each kill, as on another machine: only the stored one can resume it), the
    last time it ends as failed with a plain reason."""
    from rq.job import Job

    job_id = _submit(client, iterations="5000")
    start_worker(burst=True)
    from redis import Redis

    conn = Redis.from_url(settings.effective_redis_url)
    stored = settings.storage_dir / job_id
    pids = []
    last = settings.kill_retries + 1
    assert last >= 2
    for attempt in range(1, last + 1):
        def horse(attempt=attempt):
            meta = Job.fetch(job_id, connection=conn).meta
            ok = (meta.get("attempt") == attempt and meta.get("stage") == "optimize"
                  and (meta.get("iteration") or 0) >= 40)  # a checkpoint every 20 (draft)
            return meta if ok else None

        meta = wait_for(horse, 120, what=f"attempt {attempt} to optimise")
        if attempt > 1:  # it read the stored checkpoint of the attempt before
            assert "resumed from its checkpoint at iteration" in meta["notice"], meta
            assert meta["figures"]["resumed_from_iteration"] >= 20, meta
        wait_for(lambda: (stored / "checkpoint.npz").is_file(), 60,
                 what="the checkpoint to be stored")
        pids.append(meta["pid"])
        os.kill(meta["pid"], signal.SIGKILL)
        # at once: the next attempt's horse is forked only after RQ has reaped this one
        (settings.effective_scratch_dir / job_id / "checkpoint.npz").unlink(missing_ok=True)
        if attempt < last:
            info = wait_for(lambda a=attempt: _status(client, job_id)["attempt"] == a + 1 and
                            _status(client, job_id), 60, what="the job to be re-queued")
            assert info["status"] in ("queued", "running")
    info = wait_for(lambda: _ended(client, job_id), 60, what="the job to fail")
    assert info["status"] == "failed"
    assert "stopped unexpectedly" in info["error"] and "Traceback" not in info["error"]
    assert len(set(pids)) == last
    time.sleep(0.5)
    assert _status(client, job_id)["status"] == "failed"


def test_designs_run_at_batch_priority(client, start_worker, settings):
    """The worker, its work horse and every thread of the horse (Dr.Jit's pool among them)
    run niced and in SCHED_IDLE while a design optimises, so the API's polls preempt them."""
    from redis import Redis
    from rq.job import Job

    assert settings.worker_nice >= 1 and settings.worker_idle_class
    job_id = _submit(client, iterations="5000")
    worker = start_worker(burst=True)
    conn = Redis.from_url(settings.effective_redis_url)

    def horse():
        meta = Job.fetch(job_id, connection=conn).meta
        return meta.get("pid") if meta.get("stage") == "optimize" else None

    pid = wait_for(horse, 120, what="the design to optimise")
    threads = [int(t) for t in os.listdir(f"/proc/{pid}/task")]
    assert len(threads) > 2  # the horse's own, its cancel watcher, Dr.Jit's pool
    for tid in [worker.pid, *threads]:
        assert os.sched_getscheduler(tid) == os.SCHED_IDLE, tid
        assert os.getpriority(os.PRIO_PROCESS, tid) >= settings.worker_nice, tid
    assert os.sched_getscheduler(os.getpid()) == os.SCHED_OTHER  # the test (the API's side)
    client.post(f"/api/jobs/{job_id}/cancel", headers=TOKENS[job_id])
    wait_for(lambda: _ended(client, job_id), 60, what="the cancel")


def test_cancel_inside_a_long_render(client, start_worker, api_key, redis_conn):
    """Cancel while the design sits in one long call that never returns to the iteration
    loop (the verification render, 65536 rays a pixel): the work horse's watcher stops it
    inside that call, the job ends cancelled (not re-queued, not failed), the worker lives.
    Judged by what was done, not by the clock: the optimisation and the export had ended, the
    verification never did, and RQ stopped the job (a design that reached its own cancel
    check after the render would end RQ's job as finished)."""
    from rq.job import Job, JobStatus

    r = client.post("/api/jobs", data={**DRAFT, "verify_spp": "65536", "iterations": "2"},
                    headers=bearer(api_key[1]),
                    files={"image": ("ring.png", target_png(), "image/png")})
    assert r.status_code == 202, r.text
    job_id = r.json()["id"]
    TOKENS[job_id] = bearer(api_key[1])
    worker = start_worker(burst=False)
    wait_for(lambda: _status(client, job_id).get("stage") == "verify", 180,
             what="the verification render to start")
    time.sleep(1.0)  # into the render
    assert client.post(f"/api/jobs/{job_id}/cancel", headers=TOKENS[job_id]).status_code == 200
    # bounded far below the render's own time (minutes at 65536 rays a pixel)
    info = wait_for(lambda: _ended(client, job_id), 60, 0.2, what="the cancel to take effect")
    assert info["status"] == "cancelled" and info["error"] is None, info
    assert info["stage"] == "verify" and info["iteration"] == info["iterations"] == 2, info
    assert {"jelly.stl", "mold.stl"} <= set(info["final_files"]), info["final_files"]
    assert "caustic.png" not in info["final_files"] and "result.json" not in \
        info["final_files"], info["final_files"]  # the render never ended
    rq_job = Job.fetch(job_id, connection=redis_conn)
    wait_for(lambda: rq_job.get_status(refresh=True) == JobStatus.STOPPED, 60,
             what="RQ to record the job as stopped")
    assert _status(client, job_id)["status"] == "cancelled"  # not re-queued
    assert worker.poll() is None, "the worker itself must survive"
