"""The job contract (core/contract.py) against a real Redis and a real job storage folder:
its names are stored state (queued jobs, Redis keys, files), so they are held exactly, and
``record_end`` is checked by what it leaves in Redis."""

from __future__ import annotations

import json
import logging

import pytest

from core import contract
from core.storage import LocalStorage
from core.webhooks import BODY_KEY, DUE_KEY


def test_the_stored_names_do_not_change():
    """Jobs queued and stored by an earlier release must still be found."""
    assert (contract.PARAMS_FILE, contract.STATUS_FILE, contract.WEBHOOK_FILE) == (
        "params.json", "status.json", "webhook.json")
    assert contract.cancel_key("j1") == "edible-caustics:cancel:j1"
    assert contract.active_key("key:abc") == "edible-caustics:active:key:abc"
    assert contract.METRICS_KEY == "edible-caustics:metrics"
    assert contract.DURATION_BUCKETS_S == (10, 30, 60, 120, 300, 600, 1800, 3600, 7200)


def test_upload_name():
    assert contract.upload_name({"params.json", "upload.png", "status.json"}) == "upload.png"
    assert contract.upload_name({"upload.webp", "upload.jpg"}) == "upload.jpg"  # sorted, first
    assert contract.upload_name({"params.json", "upload", "uploads.png", "x.upload.png"}) is None
    assert contract.upload_name(set()) is None


def test_write_json_atomic(tmp_path):
    path = tmp_path / "status.json"
    path.write_text("old")
    contract.write_json_atomic(path, {"status": "succeeded", "n": 2})
    assert json.loads(path.read_text()) == {"status": "succeeded", "n": 2}
    assert sorted(p.name for p in tmp_path.iterdir()) == ["status.json"]  # no temporary left


@pytest.fixture
def storage(tmp_path):
    return LocalStorage(tmp_path / "storage")


def _metrics(conn) -> dict[str, str]:
    return {k.decode(): v.decode() for k, v in conn.hgetall(contract.METRICS_KEY).items()}


def test_record_end_of_a_success(redis_conn, storage):
    conn = redis_conn
    conn.sadd(contract.active_key("key:a"), "j1", "j2")
    contract.record_end(conn, storage, "j1", {"owner": "key:a"}, "succeeded", None, 45.0)
    assert conn.smembers(contract.active_key("key:a")) == {b"j2"}  # its quota slot freed
    m = _metrics(conn)
    assert m["ended:succeeded"] == "1" and float(m["duration_sum"]) == 45.0
    assert m["duration_count"] == "1"
    assert {k for k in m if k.startswith("duration_le:")} == {
        f"duration_le:{b}" for b in (60, 120, 300, 600, 1800, 3600, 7200)}
    contract.record_end(conn, storage, "j2", {"owner": "key:a"}, "succeeded", None, 60.0)
    m = _metrics(conn)
    assert m["duration_le:60"] == "2" and m["duration_le:7200"] == "2"  # 60 s: in le:60
    assert "duration_le:30" not in m and m["ended:succeeded"] == "2"
    assert float(m["duration_sum"]) == 105.0 and conn.scard(contract.active_key("key:a")) == 0
    assert conn.zcard(DUE_KEY) == 0  # no webhook was asked for


def test_record_end_of_a_failure_counts_no_duration(redis_conn, storage):
    contract.record_end(redis_conn, storage, "j3", {}, "failed", "it broke", 12.0)
    assert _metrics(redis_conn) == {"ended:failed": "1"}


def test_record_end_queues_the_webhook(redis_conn, storage):
    storage.put_json("j4", contract.WEBHOOK_FILE, {"url": "https://h.example/cb",
                                                   "secret": "whsec_x"})
    contract.record_end(redis_conn, storage, "j4", {"owner": "anon:1"}, "cancelled", None, None)
    ids = [m.decode() for m in redis_conn.zrange(DUE_KEY, 0, -1)]
    assert len(ids) == 1
    record = json.loads(redis_conn.get(BODY_KEY.format(ids[0])))
    assert (record["url"], record["secret"], record["attempt"]) == (
        "https://h.example/cb", "whsec_x", 0)
    event = json.loads(record["body"])
    assert event["type"] == "job.cancelled" and event["data"] == {
        "id": "j4", "status": "cancelled", "error": None, "links": {"self": "/api/jobs/j4"}}
    assert event["timestamp"].endswith("Z") and len(event["timestamp"]) == 20


def test_record_end_with_redis_down_neither_raises_nor_hangs(storage, caplog):
    from redis import Redis

    down = Redis(host="127.0.0.1", port=1, socket_connect_timeout=0.2)
    with caplog.at_level(logging.WARNING, logger="core.contract"):
        contract.record_end(down, storage, "j5", {"owner": "key:a"}, "succeeded", None, 5.0)
    assert [r.getMessage().split(": ")[0] for r in caplog.records] == [
        "job j5"]
    assert caplog.records[0].getMessage().startswith(
        "job j5: could not record its end in Redis: Error ")


def test_a_webhook_is_tried_four_times_while_redis_is_down(storage, caplog):
    """A Redis blip must not lose the only notice: four tries (0, 1, 2 and 4 s apart), each
    one logged, then the end goes on without it."""
    from redis import Redis

    storage.put_json("j6", contract.WEBHOOK_FILE, {"url": "https://h.example/cb",
                                                   "secret": "whsec_x"})
    down = Redis(host="127.0.0.1", port=1, socket_connect_timeout=0.2)
    with caplog.at_level(logging.WARNING, logger="core.contract"):
        contract.record_end(down, storage, "j6", {}, "failed", "x", None)
    said = [r.getMessage() for r in caplog.records]
    assert said[0].startswith("job j6: could not record its end in Redis: Error ")
    assert [m.split(": Error ")[0] for m in said[1:]] == [
        "job j6: webhook not queued yet"] * 4

