"""Storage lifecycle: the reaper deletes ended jobs after the retention period (and only
those), from the API's own maintenance thread."""

from __future__ import annotations

import json
import time

from tests.conftest import submit, wait_for


def _age(folder, days: float) -> None:
    status = folder / "status.json"
    data = json.loads(status.read_text())
    data["finished_at"] = time.time() - days * 86400
    status.write_text(json.dumps(data))


def test_reaper_deletes_expired_jobs_only(client, settings, redis_conn):
    from core.config import get_settings

    old_id, old_auth = submit(client, {"preset": "draft"})
    new_id, new_auth = submit(client, {"preset": "draft"})
    for job_id, auth in ((old_id, old_auth), (new_id, new_auth)):
        assert client.post(f"/api/jobs/{job_id}/cancel", headers=auth).json()["status"] == \
            "cancelled"
    live_id, live_auth = submit(client, {"preset": "draft"})  # queued: never reaped
    _age(settings.storage_dir / old_id, 8)
    _age(settings.storage_dir / new_id, 6)
    # a short reap interval on the running app: its maintenance thread does the rest
    client.app.dependency_overrides[get_settings] = lambda: settings.model_copy(
        update={"reap_interval_s": 0.2})
    wait_for(lambda: not (settings.storage_dir / old_id).exists(), 20, 0.2,
             what="the reaper to delete the 8-day-old job")
    assert client.get(f"/api/jobs/{old_id}", headers=old_auth).status_code == 404
    assert not redis_conn.exists(f"rq:job:{old_id}")
    assert client.get(f"/api/jobs/{new_id}", headers=new_auth).status_code == 200
    assert client.get(f"/api/jobs/{live_id}", headers=live_auth).json()["status"] == "queued"


def test_retention_is_configurable(settings, tmp_path):
    from app.core import store
    from core.storage import LocalStorage

    folder = settings.storage_dir / "0b7e9a52-3c1d-4f8e-9a6b-2d4c8e1f3a5b"
    folder.mkdir()
    (folder / "params.json").write_text("{}")
    (folder / "status.json").write_text(json.dumps({"status": "succeeded",
                                                    "finished_at": time.time() - 3 * 3600}))
    local = LocalStorage(settings.storage_dir)
    assert store.reap(local, retention_s=4 * 3600) == []
    assert store.reap(local, retention_s=2 * 3600) == [folder.name]
    assert not folder.exists()
