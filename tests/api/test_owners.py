"""Owners and privacy: a job is reachable with its owner's key or its own token, and
answers 404 to anyone else; cross-site browser requests are refused."""

from __future__ import annotations

import subprocess
import sys

from tests.conftest import ROOT, bearer, submit, target_png

DRAFT = {"preset": "draft"}


def test_second_client_gets_404_everywhere(client, settings):
    job_id, auth = submit(client, DRAFT)
    (settings.storage_dir / job_id / "mold.stl").write_text("solid x\nendsolid x\n")
    other_id, other = submit(client, DRAFT)
    assert other_id != job_id
    routes = [("get", f"/api/jobs/{job_id}"), ("get", f"/api/jobs/{job_id}/files/mold.stl"),
              ("get", f"/api/jobs/{job_id}/files/target.png"),
              ("get", f"/api/jobs/{job_id}/preview.png"),
              ("post", f"/api/jobs/{job_id}/cancel"), ("delete", f"/api/jobs/{job_id}")]
    for creds in ({}, other, bearer("ect_guessed"), bearer("")):
        for method, path in routes:
            r = getattr(client, method)(path, headers=creds)
            assert r.status_code == 404, (method, path, creds, r.status_code)
            assert r.json() == {"detail": "Job not found"}
    # ... and nothing happened to the job: still queued, still there
    r = client.get(f"/api/jobs/{job_id}", headers=auth)
    assert r.status_code == 200 and r.json()["status"] == "queued"
    assert client.get(f"/api/jobs/{job_id}/files/mold.stl", headers=auth).status_code == 200
    # a secret in a URL is not taken (it would end up in logs): ?token= reaches nothing
    token = auth["Authorization"].split()[1]
    assert client.get(f"/api/jobs/{job_id}/files/mold.stl?token={token}").status_code == 404
    # links and images use the signed links of the job's status: one job, one file
    info = client.get(f"/api/jobs/{job_id}", headers=auth).json()
    link = info["links"]["files"]["mold.stl"]
    assert "sig=" in link and token not in link
    assert client.get(link).status_code == 200
    assert client.get(link.replace("mold.stl", "target.png")).status_code == 404
    assert client.get(link.replace(job_id, other_id)).status_code == 404
    assert client.get(info["links"]["preview"]).status_code in (200, 404)


def test_api_keys_own_their_jobs_and_list_them(client, settings):
    from app.core import store
    from core import keys
    from core.storage import storage_for

    alice = keys.create(settings.storage_dir, "alice", max_active=10)
    bob = keys.create(settings.storage_dir, "bob", max_active=10)
    assert "alice" in (settings.storage_dir / "keys.json").read_text()
    assert alice not in (settings.storage_dir / "keys.json").read_text()  # hashed only
    ids = [submit(client, DRAFT, headers=bearer(alice))[0] for _ in range(3)]
    bob_id = submit(client, DRAFT, headers=bearer(bob))[0]
    # the key reaches its jobs without their tokens; bob's key does not
    assert client.get(f"/api/jobs/{ids[0]}", headers=bearer(alice)).status_code == 200
    assert client.get(f"/api/jobs/{ids[0]}", headers=bearer(bob)).status_code == 404
    page = client.get("/api/jobs?limit=2", headers=bearer(alice)).json()
    assert page["total"] == 3 and len(page["jobs"]) == 2 and page["next"]
    rest = client.get(page["next"], headers=bearer(alice)).json()
    assert rest["next"] is None
    assert {j["id"] for j in page["jobs"] + rest["jobs"]} == set(ids)
    assert [j["id"] for j in client.get("/api/jobs", headers=bearer(bob)).json()["jobs"]] == [
        bob_id]
    assert client.get("/api/jobs").status_code == 401  # no key, no list
    keys.revoke(settings.storage_dir, "alice")
    assert client.get(f"/api/jobs/{ids[0]}", headers=bearer(alice)).status_code == 404
    assert client.get("/api/jobs", headers=bearer(alice)).status_code == 401
    # a new key of the revoked key's name is another tenant: none of alice's jobs
    alice2 = keys.create(settings.storage_dir, "alice", max_active=10)
    assert client.get("/api/jobs", headers=bearer(alice2)).json() == {
        "jobs": [], "total": 0, "next": None}
    for i in ids:
        for method, path in (("get", f"/api/jobs/{i}"), ("get", f"/api/jobs/{i}/preview.png"),
                             ("post", f"/api/jobs/{i}/cancel"), ("delete", f"/api/jobs/{i}")):
            assert getattr(client, method)(path, headers=bearer(alice2)).status_code == 404
    assert all(store.job_exists(storage_for(settings), i) for i in ids)


def test_keys_cli_prints_key_once_on_last_line(settings, tmp_path):
    env = {"PATH": "/usr/bin:/bin", "PYTHONPATH": str(ROOT),
           "EDIBLE_CAUSTICS_STORAGE_DIR": str(settings.storage_dir)}
    r = subprocess.run([sys.executable, "-m", "worker.cli", "keys", "create", "carol",
                        "--max-active", "3"], cwd=tmp_path, env=env, capture_output=True,
                       text=True, timeout=60)
    assert r.returncode == 0, r.stderr
    key = r.stdout.strip().splitlines()[-1]
    assert key.startswith("ec_carol_") and len(key) > 40
    from core.keys import KEYRING

    found = KEYRING.lookup(settings.storage_dir, key)
    assert found is not None and found.max_active == 3 and not found.large
    again = subprocess.run([sys.executable, "-m", "worker.cli", "keys", "create", "carol"],
                           cwd=tmp_path, env=env, capture_output=True, text=True, timeout=60)
    assert again.returncode == 2 and "exists" in again.stderr
    r = subprocess.run([sys.executable, "-m", "worker.cli", "keys", "revoke", "carol"],
                       cwd=tmp_path, env=env, capture_output=True, text=True, timeout=60)
    assert r.returncode == 0 and KEYRING.lookup(settings.storage_dir, key) is None


def test_anonymous_off_needs_a_key(client, settings, api_key):
    from core.config import get_settings

    client.app.dependency_overrides[get_settings] = lambda: settings.model_copy(
        update={"anonymous": False})
    r = client.post("/api/jobs", data=DRAFT, files={"image": ("t.png", target_png(), "image/png")})
    assert r.status_code == 401 and "API key" in r.json()["detail"]
    assert not any(p.is_dir() for p in settings.storage_dir.iterdir())
    submit(client, DRAFT, headers=bearer(api_key[1]))


def test_cross_site_requests_refused(client, settings):
    job_id, auth = submit(client, DRAFT)
    files = {"image": ("t.png", target_png(), "image/png")}
    for headers in ({"Origin": "https://evil.example"}, {"Sec-Fetch-Site": "cross-site"},
                    {"Origin": "null"}, {"Sec-Fetch-Site": "same-site"}):
        r = client.post("/api/jobs", data=DRAFT, files=files, headers=headers)
        assert r.status_code == 403 and "Cross-site" in r.json()["detail"], headers
        r = client.post(f"/api/jobs/{job_id}/cancel", headers={**auth, **headers})
        assert r.status_code == 403
    assert client.get(f"/api/jobs/{job_id}", headers=auth).json()["status"] == "queued"
    assert [p.name for p in settings.storage_dir.iterdir() if p.is_dir()] == [job_id]
    # the page itself (same origin) may
    same = {"Origin": "http://testserver", "Sec-Fetch-Site": "same-origin"}
    assert client.post("/api/jobs", data=DRAFT, files=files, headers=same).status_code == 202


def test_security_headers(client):
    page = client.get("/")
    assert page.status_code == 200
    csp = page.headers["content-security-policy"]
    assert "frame-ancestors 'none'" in csp and "script-src 'self' 'sha256-" in csp
    assert "unsafe-inline" not in csp
    for r in (page, client.get("/api/options"), client.get("/api/jobs/x")):
        assert r.headers["x-content-type-options"] == "nosniff"
        assert r.headers["referrer-policy"] == "no-referrer"
        assert "frame-ancestors 'none'" in r.headers["content-security-policy"]
