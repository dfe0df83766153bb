"""Bad inputs get a 4xx whose detail names what is wrong; nothing is queued for them."""

from __future__ import annotations

import io
import re
import subprocess
import sys

import numpy as np
from PIL import Image

from tests.conftest import ROOT, app_client, bearer, submit, target_png, wait_for

GOOD = target_png()


def _post(client, data=None, files=None):
    if files is None:
        files = {"image": ("t.png", GOOD, "image/png")}
    return client.post("/api/jobs", data=data or {}, files=files)


def _detail_text(r) -> str:
    d = r.json()["detail"]
    if r.status_code == 422:
        assert isinstance(d, list), d  # FastAPI's 422 shape, always
    return d if isinstance(d, str) else " ".join(f"{e['loc']} {e['msg']}" for e in d)


def _image_error(r) -> str:
    """The one 422 error's message, which must be about the upload (``image``) alone."""
    d = r.json()["detail"]
    assert r.status_code == 422 and [e["loc"] for e in d] == [["body", "image"]], d
    return d[0]["msg"]


def _nothing_queued(settings, redis_conn) -> bool:
    from rq import Queue

    return Queue(settings.queue_name, connection=redis_conn).count == 0 and not any(
        settings.storage_dir.iterdir())


def test_not_an_image(client, settings, redis_conn):
    r = _post(client, files={"image": ("t.png", b"hello, this is text" * 10, "image/png")})
    assert "not an image" in _image_error(r)
    assert _nothing_queued(settings, redis_conn)


def test_empty_file(client, settings, redis_conn):
    r = _post(client, files={"image": ("t.png", b"", "image/png")})
    assert r.status_code == 422
    assert "empty" in _detail_text(r)
    assert _nothing_queued(settings, redis_conn)


def test_missing_image(client):
    r = client.post("/api/jobs", data={"shape": "cube"})
    assert r.status_code == 422
    assert r.json()["detail"][0]["loc"] == ["body", "image"]


def test_oversized_bytes(client, settings):
    limited = settings.model_copy(update={"max_upload_bytes": 4096})
    from core.config import get_settings

    client.app.dependency_overrides[get_settings] = lambda: limited
    r = _post(client, files={"image": ("t.png", GOOD + b"\0" * 5000, "image/png")})
    assert r.status_code == 413
    assert "larger than" in _detail_text(r)


def test_oversized_pixels(client, settings):
    from core.config import get_settings

    client.app.dependency_overrides[get_settings] = lambda: settings.model_copy(
        update={"max_image_px": 64})
    r = _post(client)  # the target is 96 x 96
    msg = _image_error(r)
    assert "96 x 96 pixels" in msg and re.search(r"\b64\b", msg), msg  # what it is, the limit


def test_too_small_pixels(client):
    buf = io.BytesIO()
    Image.fromarray(np.full((8, 8), 200, np.uint8)).save(buf, format="PNG")
    r = _post(client, files={"image": ("t.png", buf.getvalue(), "image/png")})
    msg = _image_error(r)
    assert "8 x 8 pixels" in msg and "at least 32" in msg, msg  # the documented minimum


def test_unknown_shape(client):
    r = _post(client, data={"shape": "dodecahedron"})
    assert r.status_code == 422
    assert r.json()["detail"][0]["loc"] == ["body", "shape"]


def test_unknown_preset(client):
    r = _post(client, data={"preset": "ultra"})
    assert r.status_code == 422
    assert r.json()["detail"][0]["loc"] == ["body", "preset"]
    assert "draft" in r.json()["detail"][0]["msg"]


def test_out_of_range_parameter(client):
    r = _post(client, data={"ior": "9"})
    assert r.status_code == 422
    err = r.json()["detail"][0]
    assert err["loc"] == ["body", "ior"] and "2.5" in err["msg"]


def test_not_a_number(client):
    r = _post(client, data={"light_height_mm": "high"})
    assert r.status_code == 422
    assert r.json()["detail"][0]["loc"] == ["body", "light_height_mm"]


def test_bad_size(client):
    r = _post(client, data={"shape": "rectangular_prism", "size_mm": "100x60"})
    assert r.status_code == 422
    err = r.json()["detail"][0]
    assert err["loc"] == ["body", "size_mm"] and "width x depth x height" in err["msg"]
    r = _post(client, data={"shape": "cube", "size_mm": "1000"})
    assert r.status_code == 422 and "out of range" in r.json()["detail"][0]["msg"]
    r = _post(client, data={"extent_mm": "80 by 60"})
    assert r.status_code == 422 and r.json()["detail"][0]["loc"] == ["body", "extent_mm"]


def test_accepted_job_is_stored_and_queued(client, settings, redis_conn):
    from rq import Queue
    from rq.job import Job

    r = _post(client, data={"shape": "rectangular_prism", "size_mm": "100x60x50",
                            "preset": "draft", "ior": "1.4", "extent_mm": "80x48"})
    assert r.status_code == 202, r.text
    body = r.json()
    job_id = body["id"]
    auth = bearer(body["token"])
    assert body["status"] == "queued" and body["links"]["self"] == f"/api/jobs/{job_id}"
    assert r.headers["location"] == f"/api/jobs/{job_id}" and int(r.headers["retry-after"]) > 0
    folder = settings.storage_dir / job_id
    assert (folder / "params.json").is_file() and (folder / "upload.png").read_bytes() == GOOD
    job = Job.fetch(job_id, connection=redis_conn)
    assert job.func_name == "worker.jobs.run_design"
    assert job.timeout == settings.job_timeout_s and job.result_ttl == settings.redis_ttl_s
    assert Queue(settings.queue_name, connection=redis_conn).job_ids == [job_id]
    info = client.get(f"/api/jobs/{job_id}", headers=auth).json()
    assert info["status"] == "queued" and info["position"] == 0
    assert info["params"]["size_mm"] == [100.0, 60.0, 50.0] and info["params"]["ior"] == 1.4
    assert client.get(f"/api/jobs/{job_id}/preview.png", headers=auth).status_code == 404
    # the token is not stored, only its hash
    assert body["token"] not in (folder / "params.json").read_text()


def test_unknown_and_malformed_job_ids(client):
    assert client.get("/api/jobs/0b7e9a52-3c1d-4f8e-9a6b-2d4c8e1f3a5b").json() == {
        "detail": "Job not found"}
    for bad in ("nope", "..", "0b7e9a52", "%2e%2e"):
        r = client.get(f"/api/jobs/{bad}")
        assert r.status_code == 404, bad
    assert client.post("/api/jobs/nope/cancel").status_code == 404


def test_file_names_are_whitelisted(client, settings):
    job_id, auth = submit(client, {"preset": "draft"})
    (settings.storage_dir / "secret.txt").write_text("secret")
    (settings.storage_dir / job_id / "mold.stl").write_text("solid x\nendsolid x\n")
    r = client.get(f"/api/jobs/{job_id}/files/mold.stl", headers=auth)
    assert r.status_code == 200
    assert f'filename="mold-{job_id[:8]}.stl"' in r.headers["content-disposition"]
    for name in ("params.json", "upload.png", "..%2Fsecret.txt", "%2e%2e%2fsecret.txt",
                 "../secret.txt", "checkpoint.npz"):
        r = client.get(f"/api/jobs/{job_id}/files/{name}", headers=auth)
        assert r.status_code == 404, name
        assert b"secret" not in r.content


def test_cancel_queued_job(client, settings, redis_conn):
    from rq import Queue

    job_id, auth = submit(client, {"preset": "draft"})
    r = client.post(f"/api/jobs/{job_id}/cancel", headers=auth)
    assert r.status_code == 200 and r.json()["status"] == "cancelled"
    assert Queue(settings.queue_name, connection=redis_conn).count == 0
    assert client.get(f"/api/jobs/{job_id}", headers=auth).json()["status"] == "cancelled"
    # Still known (from status.json) once Redis has forgotten it.
    redis_conn.flushdb()
    assert client.get(f"/api/jobs/{job_id}", headers=auth).json()["status"] == "cancelled"
    assert client.delete(f"/api/jobs/{job_id}", headers=auth).status_code == 204
    assert client.get(f"/api/jobs/{job_id}", headers=auth).status_code == 404
    assert not (settings.storage_dir / job_id).exists()


def test_health_reports_redis_and_workers(client, start_worker):
    r = client.get("/api/health")
    assert r.status_code == 200
    body = r.json()
    assert body["redis"] == "ok" and body["queue"] == "test-designs" and body["queued"] == 0
    assert body["workers"] == 0 and body["status"] == "degraded"
    start_worker(burst=False)
    wait_for(lambda: client.get("/api/health").json()["workers"] == 1, 30, what="a worker")
    assert client.get("/api/health").json()["status"] == "ok"


def test_health_without_redis(settings):
    dead = settings.model_copy(update={"redis_url": "redis://127.0.0.1:1/0"})
    r = app_client(dead).get("/api/health")
    assert r.status_code == 503 and r.json()["redis"] == "unreachable"


def test_openapi_and_page(client):
    assert client.get("/docs").status_code == 200
    paths = client.get("/openapi.json").json()["paths"]
    assert "/api/jobs" in paths and "/api/jobs/{job_id}/files/{name}" in paths


def test_api_never_imports_mitsuba():
    code = ("import sys, app.main, app.api.routes.jobs, worker.jobs; "
            "bad = [m for m in sys.modules if m.split('.')[0] in ('mitsuba', 'drjit') "
            "or m == 'worker.engine.design']; assert not bad, bad")
    subprocess.run([sys.executable, "-c", code], cwd=ROOT, check=True, timeout=60)
