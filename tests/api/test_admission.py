"""Admission: every bad input gets a clear 4xx (checked with the engine's own rules before
anything is queued), budgets and quotas hold, the body limit holds while streaming."""

from __future__ import annotations

import json

import pytest

from tests.conftest import bearer, submit, target_png

GOOD = target_png()


def _post(client, data, headers=None, image=GOOD):
    return client.post("/api/jobs", data=data, headers=headers or {},
                       files={"image": ("t.png", image, "image/png")})


def _nothing_written(settings, redis_conn) -> bool:
    from rq import Queue

    return Queue(settings.queue_name, connection=redis_conn).count == 0 and not any(
        p.is_dir() for p in settings.storage_dir.iterdir())


@pytest.mark.parametrize("field, value", [
    ("light_height_mm", "nan"), ("light_height_mm", "inf"), ("ior", "NaN"), ("ior", "-inf"),
    ("smoothing", "1e999"), ("learning_rate", "nan"), ("size_mm", "nan"),
    ("extent_mm", "80xinf"),
])
def test_non_finite_numbers_are_422_with_json_body(client, settings, redis_conn, field, value):
    r = _post(client, {"preset": "draft", field: value})
    assert r.status_code == 422, r.text
    body = json.loads(r.text)  # strict JSON: no NaN in it
    assert isinstance(body["detail"], list) and body["detail"][0]["loc"] == ["body", field]
    assert "finite" in body["detail"][0]["msg"] or "mm" in body["detail"][0]["msg"]
    assert _nothing_written(settings, redis_conn)


@pytest.mark.parametrize("data, where, words", [
    ({"seed": str(2**80)}, "seed", "less than or equal"),
    ({"seed": "-1"}, "seed", "greater than or equal"),
    ({"extent_mm": "300x300"}, "params", "does not fit inside the jelly's footprint"),
    ({"light_height_mm": "60"}, "params", "not above the jelly"),
    ({"shape": "rectangular_prism", "size_mm": "215x100x50"}, "params", "printer bed"),
    ({"iterations": "100000", "spp": "4096", "render_res": "2048"}, "params",
     "compute budget is too large"),
    ({"printer": "laser-cutter"}, "printer", "fdm-0.1"),
    ({"iterations": "40", "last_level_iterations": "50"}, "params",
     "at most the 40 iterations"),
    ({"lambda": "3"}, "lambda", "not a design parameter"),
])
def test_bad_requests_are_422_before_queueing(client, settings, redis_conn, data, where, words):
    r = _post(client, {"preset": "draft", **data})
    assert r.status_code == 422, r.text
    d = r.json()["detail"]
    assert d[0]["loc"] == ["body", where] and words in d[0]["msg"], d
    assert _nothing_written(settings, redis_conn)


def test_printer_is_a_form_field(client, settings):
    job_id, auth = submit(client, {"preset": "draft", "printer": "resin-0.05"})
    assert client.get(f"/api/jobs/{job_id}", headers=auth).json()["params"]["printer"] == \
        "resin-0.05"
    opts = client.get("/api/options").json()
    printer = next(f for f in opts["fields"] if f["name"] == "printer")
    assert printer["kind"] == "choice" and "resin-0.05" in printer["choices"]
    assert "MSLA" in opts["printers"]["resin-0.05"]["summary"]
    form = client.get("/openapi.json").json()["paths"]["/api/jobs"]["post"]["requestBody"]
    props = form["content"]["multipart/form-data"]["schema"]["properties"]
    assert props["printer"]["enum"] == printer["choices"]
    assert props["seed"]["maximum"] == 2**32 - 1


def test_paper_and_large_budgets_need_a_key_allowed_them(client, settings, api_key):
    from core import keys

    small = keys.create(settings.storage_dir, "small", max_active=5, large=False)
    for creds in ({}, bearer(small)):
        r = _post(client, {"preset": "paper"}, headers=creds)
        assert r.status_code == 403 and "large budgets" in r.json()["detail"], r.text
        r = _post(client, {"preset": "standard", "iterations": "20000"}, headers=creds)
        assert r.status_code == 403 and "rays" in r.json()["detail"], r.text
    submit(client, {"preset": "paper"}, headers=bearer(api_key[1]))


def test_quota_429_and_queue_cap_503(client, settings):
    from core import keys
    from core.config import get_settings

    key = keys.create(settings.storage_dir, "two", max_active=2)
    ids = [submit(client, {"preset": "draft"}, headers=bearer(key))[0] for _ in range(2)]
    r = _post(client, {"preset": "draft"}, headers=bearer(key))
    assert r.status_code == 429 and int(r.headers["retry-after"]) > 0
    assert "limit" in r.json()["detail"]
    # anonymous clients have their own (smaller) quota, by address
    for _ in range(settings.anonymous_max_active):
        submit(client, {"preset": "draft"})
    assert _post(client, {"preset": "draft"}).status_code == 429
    # cancelling one frees a place
    client.post(f"/api/jobs/{ids[0]}/cancel", headers=bearer(key))
    submit(client, {"preset": "draft"}, headers=bearer(key))
    # the global cap
    client.app.dependency_overrides[get_settings] = lambda: settings.model_copy(
        update={"max_queued": 3})
    r = _post(client, {"preset": "draft"}, headers=bearer(keys.create(
        settings.storage_dir, "other", max_active=9)))
    assert r.status_code == 503 and int(r.headers["retry-after"]) > 0
    assert "queue is full" in r.json()["detail"]


def test_low_disk_507(client, settings, redis_conn):
    from core.config import get_settings

    client.app.dependency_overrides[get_settings] = lambda: settings.model_copy(
        update={"min_free_bytes": 1 << 60})
    r = _post(client, {"preset": "draft"})
    assert r.status_code == 507 and "disk" in r.json()["detail"]
    assert _nothing_written(settings, redis_conn)


def test_body_limit_holds_while_streaming(live_api, settings, redis_conn):
    """A body past the limit is refused as soon as it passes it, whether it says its length
    up front or streams in chunks; nothing of it reaches the storage folder. A raw socket
    against a real uvicorn, so what the server read is what was sent."""
    import socket
    import time
    from urllib.parse import urlsplit

    base = live_api(EDIBLE_CAUSTICS_MAX_UPLOAD_BYTES="4096")
    host, port = urlsplit(base).hostname, urlsplit(base).port
    head = (f"POST /api/jobs HTTP/1.1\r\nHost: {host}:{port}\r\n"
            "Content-Type: multipart/form-data; boundary=xyz\r\n").encode()

    def answer(sock: socket.socket, deadline: float) -> bytes:
        data = b""
        while time.monotonic() < deadline and b"\r\n\r\n" not in data:
            try:
                got = sock.recv(65536)
            except TimeoutError:
                continue
            if not got:
                break
            data += got
        return data

    # 1. it says 200 MB up front: refused before a byte of body is sent
    with socket.create_connection((host, port), timeout=10) as s:
        s.sendall(head + b"Content-Length: 209715200\r\n\r\n")
        assert answer(s, time.monotonic() + 10).startswith(b"HTTP/1.1 413")

    # 2. chunked, no length: refused once it passes the limit, long before 64 MB
    with socket.create_connection((host, port), timeout=10) as s:
        s.sendall(head + b"Transfer-Encoding: chunked\r\n\r\n")
        part = (b'--xyz\r\nContent-Disposition: form-data; name="image"; filename="t.png"'
                b"\r\nContent-Type: image/png\r\n\r\n")
        s.sendall(b"%x\r\n%s\r\n" % (len(part), part))
        s.settimeout(0.05)
        sent, reply, deadline = 0, b"", time.monotonic() + 30
        chunk = b"\0" * 65536
        while sent < 64 << 20 and time.monotonic() < deadline:
            try:
                s.sendall(b"%x\r\n%s\r\n" % (len(chunk), chunk))
                sent += len(chunk)
            except (TimeoutError, BrokenPipeError, ConnectionResetError):
                break
            try:
                reply = s.recv(65536)
                if reply:
                    break
            except TimeoutError:
                pass
        s.settimeout(10)
        reply = reply or answer(s, time.monotonic() + 10)
    assert reply.startswith(b"HTTP/1.1 413"), reply[:200]
    assert sent < 8 << 20, f"{sent >> 20} MB were sent before the refusal"
    assert _nothing_written(settings, redis_conn)


def test_idempotency_key_replays_the_first_answer(client, settings, redis_conn):
    from rq import Queue

    h = {"Idempotency-Key": "order-42"}
    first = _post(client, {"preset": "draft"}, headers=h)
    assert first.status_code == 202
    again = _post(client, {"preset": "draft"}, headers=h)
    assert again.status_code == 202 and again.json() == first.json()
    assert again.headers["location"] == first.headers["location"]
    assert Queue(settings.queue_name, connection=redis_conn).count == 1
    other = _post(client, {"preset": "draft", "seed": "3"}, headers=h)
    assert other.status_code == 422 and "different request" in other.json()["detail"][0]["msg"]
