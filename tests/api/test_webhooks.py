"""Webhooks: a job's end is POSTed to its callback_url, signed as Standard Webhooks, and a
failed delivery is retried with back-off. The receiver is a real HTTP server on 127.0.0.1."""

from __future__ import annotations

import base64
import hashlib
import hmac
import inspect
import json
import threading
import time
from http.server import BaseHTTPRequestHandler, HTTPServer

import pytest

from tests.conftest import bearer, target_png, wait_for


class Receiver:
    """Answers 500 to the first ``fail`` deliveries, then 200; keeps what it got."""

    def __init__(self, fail: int = 0) -> None:
        self.got: list[tuple[dict[str, str], bytes, float]] = []
        outer = self

        class Handler(BaseHTTPRequestHandler):
            def do_POST(self):  # noqa: N802
                body = self.rfile.read(int(self.headers["content-length"]))
                outer.got.append(({k.lower(): v for k, v in self.headers.items()}, body,
                                  time.monotonic()))
                self.send_response(500 if len(outer.got) <= fail else 200)
                self.send_header("content-length", "0")
                self.end_headers()

            def log_message(self, *args):
                pass

        self.server = HTTPServer(("127.0.0.1", 0), Handler)
        self.url = f"http://127.0.0.1:{self.server.server_port}/hook"
        self.thread = threading.Thread(target=self.server.serve_forever, daemon=True)
        self.thread.start()

    def close(self) -> None:
        self.server.shutdown()
        self.server.server_close()


def verify(secret: str, headers: dict[str, str], body: bytes) -> bool:
    """Standard Webhooks verification, written from the spec (not the service's code)."""
    key = base64.b64decode(secret.split("_", 1)[1])
    signed = f"{headers['webhook-id']}.{headers['webhook-timestamp']}.".encode() + body
    expected = base64.b64encode(hmac.new(key, signed, hashlib.sha256).digest()).decode()
    return any(sig.split(",", 1)[1] == expected for sig in headers["webhook-signature"].split())


@pytest.fixture
def receiver():
    r = Receiver(fail=1)
    yield r
    r.close()


BACKOFF_S = [1.0, 2.0]


def test_webhook_signed_and_retried(client, settings, start_worker, monkeypatch, receiver,
                                    redis_conn):
    from core.config import get_settings

    monkeypatch.setenv("EDIBLE_CAUSTICS_WEBHOOK_ALLOW_PRIVATE", "true")
    monkeypatch.setenv("EDIBLE_CAUSTICS_WEBHOOK_PORTS", "[]")  # the receiver's random port
    monkeypatch.setenv("EDIBLE_CAUSTICS_WEBHOOK_BACKOFF_S", json.dumps(BACKOFF_S))
    files = {"image": ("t.png", target_png(), "image/png")}
    # a shared service refuses callbacks into its own network
    r = client.post("/api/jobs", data={"preset": "draft", "callback_url": receiver.url},
                    files=files)
    assert r.status_code == 422 and r.json()["detail"][0]["loc"] == ["body", "callback_url"]
    client.app.dependency_overrides[get_settings] = lambda: settings.model_copy(
        update={"webhook_allow_private": True, "webhook_ports": ()})
    r = client.post("/api/jobs", data={"preset": "draft", "callback_url": receiver.url},
                    files=files)
    assert r.status_code == 202, r.text
    job_id, secret = r.json()["id"], r.json()["webhook_secret"]
    assert secret.startswith("whsec_")
    assert secret not in client.get(f"/api/jobs/{job_id}",
                                    headers=bearer(r.json()["token"])).text
    client.post(f"/api/jobs/{job_id}/cancel", headers=bearer(r.json()["token"]))
    start_worker(burst=False)  # its sender thread delivers, and retries
    wait_for(lambda: len(receiver.got) >= 2, 30, what="the retried delivery")
    (h1, b1, t1), (h2, b2, t2) = receiver.got[:2]
    event = json.loads(b2)
    assert event["type"] == "job.cancelled" and event["data"]["id"] == job_id
    assert verify(secret, h2, b2) and verify(secret, h1, b1)
    assert not verify("whsec_" + base64.b64encode(b"x" * 24).decode(), h2, b2)
    assert h1["webhook-id"] == h2["webhook-id"]  # the same message, retried
    assert abs(int(h2["webhook-timestamp"]) - time.time()) < 60
    assert t2 - t1 >= 0.9  # the first back-off
    # delivered: its message is gone and nothing of it is due again (the sender deletes the
    # message just after the receiver's answer, hence the bounded wait; one scheduled again
    # is kept until its tries run out, two seconds on)
    from core.webhooks import BODY_KEY, DUE_KEY
    from worker.webhooks import Sender

    msg_id = h2["webhook-id"]
    wait_for(lambda: not redis_conn.exists(BODY_KEY.format(msg_id)), 10,
             what="the delivered message's removal")
    assert redis_conn.zscore(DUE_KEY, msg_id) is None, "a delivered webhook is due again"
    assert len(receiver.got) == 2, "a delivered webhook was sent again"
    # and no further try comes within the whole schedule: the longest back-off, one tick of
    # the sender, and a margin for this shared machine
    quiet_s = max(BACKOFF_S) + inspect.signature(Sender).parameters["interval_s"].default + 1.0
    deadline = time.monotonic() + quiet_s
    while time.monotonic() < deadline and len(receiver.got) == 2:
        time.sleep(0.1)
    assert len(receiver.got) == 2, "a delivered webhook was sent again"
