"""An unreachable job storage, quickly: boto3 pointed at a port where nothing listens (a
real refused connection, no mock). Every storage call raises ``StorageUnavailable`` (not
botocore's errors), every API route answers 503 with Retry-After and a plain reason (never
500), /api/health names the storage as down, and ``Patient`` gives up after its patience."""

from __future__ import annotations

import logging
import uuid

import pytest

from tests.conftest import app_client, bearer, free_port, target_png

JOB = str(uuid.uuid4())


@pytest.fixture
def dead_s3(settings, monkeypatch, tmp_path):
    from core import storage

    port = free_port()  # bound and closed again: nothing listens there
    env = {"AWS_ENDPOINT_URL": f"http://127.0.0.1:{port}", "AWS_ACCESS_KEY_ID": "k",
           "AWS_SECRET_ACCESS_KEY": "s", "AWS_DEFAULT_REGION": "us-east-1",
           "AWS_EC2_METADATA_DISABLED": "true",
           "AWS_SHARED_CREDENTIALS_FILE": str(tmp_path / "none"),
           "AWS_CONFIG_FILE": str(tmp_path / "none")}
    for k, v in env.items():
        monkeypatch.setenv(k, v)
    storage._CLIENTS.clear()
    yield settings.model_copy(update={"storage_url": "s3://edible-caustics/jobs"})
    storage._CLIENTS.clear()


def test_every_storage_call_says_unavailable(dead_s3, tmp_path):
    from core.storage import StorageUnavailable, storage_for

    st = storage_for(dead_s3)
    calls = {
        "get": lambda: st.get(JOB, "params.json"),
        "get_json": lambda: st.get_json(JOB, "status.json"),
        "put": lambda: st.put(JOB, "loss.csv", b"1,2\n"),
        "open": lambda: st.open(JOB, "mold.stl"),
        "names": lambda: st.names(JOB),
        "exists": lambda: st.exists(JOB, "params.json"),
        "delete": lambda: st.delete(JOB, "checkpoint.npz"),
        "delete_job": lambda: st.delete_job(JOB),
        "job_ids": lambda: st.job_ids(),
        "modified": lambda: st.modified(JOB),
        "stored_bytes": lambda: st.stored_bytes(JOB),
        "fetch": lambda: st.fetch(JOB, "upload.png", tmp_path / "x.png"),
        "ping": lambda: st.ping(),
    }
    for name, call in calls.items():
        with pytest.raises(StorageUnavailable, match="EndpointConnectionError"):
            call()
        assert not (tmp_path / "x.png").exists(), name


def test_patient_gives_up_after_its_patience(dead_s3, caplog):
    from core.storage import Patient, StorageUnavailable, storage_for

    st = Patient(storage_for(dead_s3), patience_s=2.0)
    assert st.kind == "s3"  # attributes pass through
    with caplog.at_level(logging.WARNING, logger="core.storage"):
        with pytest.raises(StorageUnavailable):
            st.get_json(JOB, "params.json")
    retries = [r for r in caplog.records if "retrying in" in r.getMessage()]
    assert retries, [r.getMessage() for r in caplog.records]  # it tried again, then gave up


def test_every_route_answers_503_while_the_store_is_down(dead_s3, api_key):
    auth = bearer(api_key[1])
    files = {"image": ("t.png", target_png(), "image/png")}
    with app_client(dead_s3) as client:
        answers = [
            client.get(f"/api/jobs/{JOB}", headers=auth),
            client.get(f"/api/jobs/{JOB}/preview.png", headers=auth),
            client.get(f"/api/jobs/{JOB}/files/mold.stl", headers=auth),
            client.post(f"/api/jobs/{JOB}/cancel", headers=auth),
            client.delete(f"/api/jobs/{JOB}", headers=auth),
            client.post("/api/jobs", data={"preset": "draft"}, files=files, headers=auth),
        ]
        for r in answers:
            assert r.status_code == 503, (r.request.method, r.request.url, r.text)
            assert int(r.headers["retry-after"]) > 0
            assert r.json() == {"detail": "The job storage is unreachable; try again shortly"}
        # a tenant's list reads its own index in Redis (issue 24): this one holds no job
        listed = client.get("/api/jobs", headers=auth)
        assert listed.status_code == 200 and listed.json()["jobs"] == [], listed.text
        h = client.get("/api/health")
        assert h.status_code == 503 and int(h.headers["retry-after"]) > 0
        assert h.json()["storage"] == "unreachable" and h.json()["redis"] == "ok", h.json()
        assert h.json()["status"] == "degraded"


def test_weed_ports_are_distinct_and_a_taken_one_is_reported(tmp_path):
    """start_seaweedfs picks its eight ports at once (no port twice: a CI run once gave the
    S3 gateway the volume server's port), and a port another process holds makes weed exit
    with "address already in use", reported as such (fresh picks would be tried again; ports
    given are not)."""
    import socket

    from worker.s3server import PORTS, _free_ports, _PortTaken, start_seaweedfs, weed_binary

    assert len(set(_free_ports(len(PORTS)))) == len(PORTS)
    if weed_binary() is None:
        pytest.fail("SeaweedFS's `weed` binary is missing: `make test` installs it")
    with socket.socket() as held:  # bound, not listening: a client is refused at once
        held.bind(("127.0.0.1", 0))
        ports = dict(zip(PORTS, _free_ports(len(PORTS)), strict=True))
        ports["s3"] = held.getsockname()[1]
        with pytest.raises(_PortTaken, match="address already in use"):
            start_seaweedfs(tmp_path, "probe", "key", "secret-0123456789", timeout_s=60,
                            ports=ports)
