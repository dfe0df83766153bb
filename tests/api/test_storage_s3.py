"""The service on object storage: a real SeaweedFS S3 server, one Redis, an API and two
workers, each with its own storage folder and scratch folder (nothing shared on disk).

Checks what issue 18 asks: jobs designed by workers on other folders succeed, mold.stl
downloads through the API (streamed gzip and presigned), the bucket's keys carry the job's
id, the API's folder holds no copy of the mold, and a worker SIGKILLed in the middle of a
design leaves its job resumed by the other worker from the checkpoint in S3."""

from __future__ import annotations

import gzip
import json
import os
import signal
import subprocess
import sys
import uuid
from pathlib import Path

import pytest

from tests.api import seaweed
from tests.conftest import ROOT, TEST_REDIS_URL, app_client, bearer, target_png, wait_for

DRAFT = {"shape": "hemisphere", "preset": "draft", "size_mm": "60", "printer": "fdm-0.1"}


@pytest.fixture(scope="module")
def s3(tmp_path_factory):
    server = seaweed.start(tmp_path_factory.mktemp("seaweedfs"))
    yield server
    server.stop()


@pytest.fixture
def s3_settings(s3, redis_conn, tmp_path, monkeypatch):
    """Settings of an API whose storage is the bucket, under a prefix of this test's own."""
    from core import storage
    from core.config import Settings, get_settings

    prefix = f"t-{uuid.uuid4().hex[:8]}"
    env = {**s3.env, "REDIS_URL": TEST_REDIS_URL, "EDIBLE_CAUSTICS_QUEUE_NAME": "test-s3",
           "EDIBLE_CAUSTICS_STORAGE_DIR": str(tmp_path / "api"),
           "EDIBLE_CAUSTICS_STORAGE_URL": f"s3://{s3.bucket}/{prefix}",
           "EDIBLE_CAUSTICS_WORKER_HEARTBEAT_S": "3"}
    for k, v in env.items():
        monkeypatch.setenv(k, v)
    storage._CLIENTS.clear()
    get_settings.cache_clear()
    s = Settings()
    s.storage_dir.mkdir(parents=True)
    yield s
    get_settings.cache_clear()
    storage._CLIENTS.clear()


@pytest.fixture
def s3_client(s3_settings):
    with app_client(s3_settings) as c:
        yield c


@pytest.fixture
def s3_workers(s3_settings, tmp_path):
    """start(name) -> a non-burst worker with its own storage and scratch folders."""
    procs: list[subprocess.Popen] = []

    def start(name: str) -> subprocess.Popen:
        env = dict(os.environ)
        env.update(EDIBLE_CAUSTICS_STORAGE_DIR=str(tmp_path / f"{name}-storage"),
                   EDIBLE_CAUSTICS_SCRATCH_DIR=str(tmp_path / f"{name}-scratch"),
                   PYTHONUNBUFFERED="1")
        log = open(tmp_path / f"worker-{name}.log", "wb")
        p = subprocess.Popen([sys.executable, "-m", "worker.service", "worker"], cwd=ROOT,
                             env=env, stdout=log, stderr=subprocess.STDOUT,
                             start_new_session=True)
        p.name = name  # type: ignore[attr-defined]
        procs.append(p)
        return p

    yield start
    for p in procs:
        if p.poll() is None:
            os.killpg(p.pid, signal.SIGTERM)
            try:
                p.wait(5)
            except subprocess.TimeoutExpired:
                os.killpg(p.pid, signal.SIGKILL)
                p.wait(5)
    for f in sorted(tmp_path.glob("worker-*.log")):
        sys.stderr.write(f"--- {f.name} (tail) ---\n{f.read_text(errors='replace')[-3000:]}\n")


def _submit(client, **fields) -> tuple[str, dict]:
    r = client.post("/api/jobs", data={**DRAFT, **fields},
                    files={"image": ("ring.png", target_png(), "image/png")})
    assert r.status_code == 202, r.text
    return r.json()["id"], bearer(r.json()["token"])


def _ended(client, job_id, auth):
    info = client.get(f"/api/jobs/{job_id}", headers=auth).json()
    return info if info["status"] in ("succeeded", "failed", "cancelled") else None


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    # a zombie until its parent (gone) is replaced by init, which reaps it
    try:
        return Path(f"/proc/{pid}/stat").read_text().split()[2] != "Z"
    except OSError:
        return False


def _prefix(settings) -> str:
    return settings.storage_url.split("/", 3)[3] + "/"


def test_two_workers_design_over_s3(s3, s3_settings, s3_client, s3_workers, tmp_path):
    import httpx
    import trimesh

    client = s3_client
    jobs = [_submit(client) for _ in range(2)]
    s3_workers("a")
    s3_workers("b")
    for job_id, auth in jobs:
        info = wait_for(lambda j=job_id, a=auth: _ended(client, j, a), 300, 0.5,
                        what="the design to end")
        assert info["status"] == "succeeded", info
        assert info["ran_on"]["queue"] == "test-s3" and "host" not in info["ran_on"]
        assert info["ran_on"]["variant"] == "llvm_ad_rgb"
        assert "mold.stl" in info["links"]["files"]

    job_id, auth = jobs[0]
    # the bucket holds the job's files under keys that carry its id, the STLs gzipped
    keys = seaweed.keys(s3, _prefix(s3_settings) + job_id + "/")
    names = {k.rsplit("/", 1)[1] for k in keys}
    assert {"params.json", "status.json", "mold.stl.gz", "jelly.stl.gz", "caustic.png",
            "preview.png", "result.json.gz"} <= names, names
    assert all(job_id in k for k in keys)
    assert "checkpoint.npz" not in names  # only a stopped design resumes
    # nobody kept a copy on disk: not the API's folder, not the workers' scratch folders
    assert not [p for p in tmp_path.rglob("*") if p.name.startswith("mold")]

    # mold.stl through the API: streamed as stored (gzip) to a client that accepts it ...
    r = client.get(f"/api/jobs/{job_id}/files/mold.stl", headers=auth)
    assert r.status_code == 200 and r.headers["content-encoding"] == "gzip"
    assert f"mold-{job_id[:8]}.stl" in r.headers["content-disposition"]
    stored = s3.client().get_object(Bucket=s3.bucket, Key=next(
        k for k in keys if k.endswith("/mold.stl.gz")))["Body"].read()
    assert r.content == gzip.decompress(stored)
    mold = trimesh.load(trimesh.util.wrap_as_stream(r.content), file_type="stl")
    assert mold.is_watertight and mold.is_volume
    # ... and gunzipped for one that does not
    plain = client.get(f"/api/jobs/{job_id}/files/mold.stl", headers={
        **auth, "Accept-Encoding": "identity"})
    assert plain.status_code == 200 and "content-encoding" not in plain.headers
    assert plain.content == r.content
    pv = client.get(f"/api/jobs/{job_id}/preview.png", headers=auth)
    assert pv.status_code == 200 and pv.content[:8] == b"\x89PNG\r\n\x1a\n"

    status = json.loads(s3.client().get_object(Bucket=s3.bucket, Key=next(
        k for k in keys if k.endswith("/status.json")))["Body"].read())
    sys.stderr.write(f"job storage: {status['file_bytes']} bytes of files stored as "
                     f"{status['stored_bytes']} bytes\n")
    assert status["stored_bytes"] < 0.8 * status["file_bytes"]

    # presigned: a browser (or curl) following the link is sent to the bucket, signed for
    # the public endpoint (here 'localhost', not the 127.0.0.1 the service uses)
    public = s3.endpoint.replace("127.0.0.1", "localhost")
    client.app.dependency_overrides.clear()
    redirecting = s3_settings.model_copy(update={"downloads": "redirect",
                                                 "s3_public_url": public})
    from core.config import get_settings

    client.app.dependency_overrides[get_settings] = lambda: redirecting
    r = client.get(f"/api/jobs/{job_id}/files/mold.stl", headers=auth, follow_redirects=False)
    assert r.status_code == 307 and r.headers["location"].startswith(public + "/"), r.headers
    got = httpx.get(r.headers["location"], timeout=30)
    assert got.status_code == 200, got.text
    # the object is stored gzipped with Content-Encoding: gzip, which browsers decode
    assert got.headers["content-encoding"] == "gzip"
    assert got.content == gzip.decompress(stored)
    assert f"mold-{job_id[:8]}.stl" in got.headers["content-disposition"]
    # the page's own fetch (Sec-Fetch-Mode: cors) stays on the API's origin
    r = client.get(f"/api/jobs/{job_id}/files/mold.stl", headers={
        **auth, "Sec-Fetch-Mode": "cors", "Sec-Fetch-Site": "same-origin"})
    assert r.status_code == 200 and r.content == plain.content
    client.app.dependency_overrides[get_settings] = lambda: s3_settings

    # DELETE removes every key of the job
    assert client.delete(f"/api/jobs/{job_id}", headers=auth).status_code == 204
    assert seaweed.keys(s3, _prefix(s3_settings) + job_id + "/") == []
    assert client.get(f"/api/jobs/{job_id}", headers=auth).status_code == 404
    assert seaweed.keys(s3, _prefix(s3_settings) + jobs[1][0] + "/")  # the other one stays


def test_killed_worker_job_resumes_on_the_other_from_s3(s3, s3_settings, s3_client,
                                                         s3_workers):
    """SIGKILL worker A (its whole process group) once its checkpoint is in the bucket:
    the job is re-queued (three missed 3 s heartbeats) and worker B, on other folders,
    downloads the checkpoint and finishes the design from there."""
    from core.storage import storage_for

    client = s3_client
    job_id, auth = _submit(client, iterations="1500", checkpoint_every="10")
    a = s3_workers("a")
    storage = storage_for(s3_settings)
    wait_for(lambda: storage.exists(job_id, "checkpoint.npz"), 240, 0.3,
             what="worker a's first checkpoint in the bucket")
    info = client.get(f"/api/jobs/{job_id}", headers=auth).json()
    assert info["status"] == "running" and info["ran_on"]["worker"], info
    worker_a = info["ran_on"]["worker"]
    b = s3_workers("b")
    from redis import Redis
    from rq.job import Job

    horse = Job.fetch(job_id, connection=Redis.from_url(TEST_REDIS_URL)).meta["pid"]
    os.killpg(a.pid, signal.SIGKILL)  # the worker; its work horse has a group of its own
    a.wait(10)
    # the horse sees its worker gone and stops: it must not design beside worker b
    wait_for(lambda: not _alive(horse), 10, 0.2, what="worker a's work horse to stop")
    info = wait_for(lambda: _ended(client, job_id, auth), 400, 0.5,
                    what="the job to be re-queued and finished by worker b")
    assert info["status"] == "succeeded", info
    assert info["attempt"] == 2 and info["ran_on"]["worker"] != worker_a, info
    assert b.poll() is None
    r = client.get(f"/api/jobs/{job_id}/files/result.json", headers=auth)
    assert r.status_code == 200
    resumed = r.json()["resumed_from_iteration"]
    assert resumed is not None and resumed >= 10, resumed
    assert not storage.exists(job_id, "checkpoint.npz")


def test_storage_check_and_bad_urls(s3, s3_settings, monkeypatch):
    """`python -m core.storage` writes, reads and deletes a probe in the configured
    bucket; a wrong secret is refused in one line, a malformed URL by the settings."""
    env = {**os.environ}
    r = subprocess.run([sys.executable, "-m", "core.storage"], cwd=ROOT, env=env,
                       capture_output=True, text=True, timeout=60)
    assert r.returncode == 0 and r.stdout.startswith("storage ok: s3://"), r.stderr
    env["AWS_SECRET_ACCESS_KEY"] = "wrong"
    r = subprocess.run([sys.executable, "-m", "core.storage"], cwd=ROOT, env=env,
                       capture_output=True, text=True, timeout=60)
    assert r.returncode == 1 and r.stderr.startswith("storage check failed: ClientError")
    assert r.stderr.count("\n") == 1, r.stderr
    from pydantic import ValidationError

    from core.config import Settings

    for bad in ("/data/jobs", "s3://", "s3://a/b", "s3://Bad_Bucket/x"):
        monkeypatch.setenv("EDIBLE_CAUSTICS_STORAGE_URL", bad)
        with pytest.raises(ValidationError, match="STORAGE_URL"):
            Settings()


@pytest.mark.slow
def test_serve_with_local_s3(tmp_path):
    """`serve --s3 PORT` (make run S3=1): SeaweedFS beside the embedded Redis; a design's
    files land in its bucket, none in the storage folder but SeaweedFS's own data."""
    import httpx

    from tests.conftest import free_port

    port, s3_port = free_port(), free_port()
    storage = tmp_path / "storage"
    env = {k: v for k, v in os.environ.items()
           if not k.startswith(("AWS_", "REDIS_URL", "EDIBLE_CAUSTICS_"))}
    env.update(EDIBLE_CAUSTICS_STORAGE_DIR=str(storage), PYTHONUNBUFFERED="1")
    log = open(tmp_path / "serve.log", "wb")
    proc = subprocess.Popen([sys.executable, "-m", "worker.service", "serve", "--port",
                             str(port), "--s3", str(s3_port)], cwd=ROOT, env=env, stdout=log,
                            stderr=subprocess.STDOUT)
    base = f"http://127.0.0.1:{port}"

    def healthy():
        try:
            return httpx.get(f"{base}/api/health", timeout=2).json()["workers"] == 1
        except (httpx.HTTPError, ValueError, KeyError):
            return False

    try:
        wait_for(healthy, 90, 0.5, what="serve --s3 to be up with one worker")
        r = httpx.post(f"{base}/api/jobs", data=DRAFT,
                       files={"image": ("t.png", target_png(), "image/png")}, timeout=30)
        assert r.status_code == 202, r.text
        job_id, auth = r.json()["id"], bearer(r.json()["token"])
        info = wait_for(lambda: (lambda i: i if i["status"] in ("succeeded", "failed") else
                                 None)(httpx.get(f"{base}/api/jobs/{job_id}",
                                                 headers=auth, timeout=30).json()),
                        240, 0.5, what="the design")
        assert info["status"] == "succeeded", info
        mold = httpx.get(f"{base}/api/jobs/{job_id}/files/mold.stl", headers=auth, timeout=30)
        assert mold.status_code == 200 and len(mold.content) > 10_000
        assert not (storage / job_id).exists()
        assert (storage / "seaweedfs" / "weed.log").is_file()
    finally:
        proc.send_signal(signal.SIGTERM)
        proc.wait(60)
    log.close()
    assert "SeaweedFS at http://127.0.0.1:" in (tmp_path / "serve.log").read_text()


def test_cancel_reaper_and_scratch_guard_over_s3(s3, s3_settings, s3_client, s3_workers,
                                                  monkeypatch):
    """Cancel a running design (its checkpoint leaves the bucket), reap an ended job after
    the retention period (every key goes), and a worker whose scratch disk is 'full' (a
    minimum above any disk) refuses a design with a plain reason."""
    import time

    from app.core import store
    from core.storage import storage_for

    client = s3_client
    storage = storage_for(s3_settings)
    job_id, auth = _submit(client, iterations="3000", checkpoint_every="10")
    a = s3_workers("a")
    wait_for(lambda: storage.exists(job_id, "checkpoint.npz"), 240, 0.3,
             what="the design's first checkpoint in the bucket")
    r = client.post(f"/api/jobs/{job_id}/cancel", headers=auth)
    # taken: still stopping, or stopped already (a draft iteration checks the flag, so the
    # design can end before this very answer is made)
    assert r.status_code == 200
    assert r.json()["cancel_requested"] is True or r.json()["status"] == "cancelled", r.json()
    info = wait_for(lambda: _ended(client, job_id, auth), 60, 0.3, what="the cancel")
    assert info["status"] == "cancelled" and info["error"] is None
    wait_for(lambda: not storage.exists(job_id, "checkpoint.npz"), 20, 0.3,
             what="the checkpoint to go")
    assert storage.get_json(job_id, "status.json")["status"] == "cancelled"

    # the reaper: not yet within the retention period, then every key of the job
    assert store.reap(storage, retention_s=3600) == []
    assert store.reap(storage, retention_s=3600, now=time.time() + 7200) == [job_id]
    assert seaweed.keys(s3, _prefix(s3_settings) + job_id + "/") == []

    # the scratch guard: a worker that wants more free disk than any has (and no other)
    os.killpg(a.pid, signal.SIGTERM)
    a.wait(30)
    job_id, auth = _submit(client)
    monkeypatch.setenv("EDIBLE_CAUSTICS_MIN_FREE_BYTES", str(1 << 60))
    s3_workers("full")
    info = wait_for(lambda: _ended(client, job_id, auth), 120, 0.3, what="the refusal")
    assert info["status"] == "failed"
    assert info["error"] == "The design worker's scratch disk is nearly full; try again later"
