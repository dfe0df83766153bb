"""Completion webhooks, delivered: signed as Standard Webhooks
(https://www.standardwebhooks.com/) and sent from the workers.

A job submitted with a ``callback_url`` gets one POST when it ends: a JSON event
``{"type": "job.succeeded" | "job.failed" | "job.cancelled", "timestamp": ..., "data": {...}}``
with the headers ``webhook-id``, ``webhook-timestamp`` and ``webhook-signature``
(``v1,<base64 HMAC-SHA256 of "id.timestamp.body">`` under the job's ``whsec_`` secret, which
``POST /api/jobs`` returned once).

The URL's rules, the secret and the queue the events wait in are shared with the API
(``core.webhooks``); the delivery is here. It connects to the address that was checked (one
lookup: DNS rebinding changes nothing) and follows no redirect (a 3xx answer is a failed
delivery).

Deliveries wait in a Redis sorted set scored by when they are due; a thread in each worker
process (not the work horse, so a long design never delays them) sends the due ones and puts
a failed one back with the next back-off, up to the last. Mitsuba-free.
"""

from __future__ import annotations

import base64
import hashlib
import hmac
import http.client
import json
import logging
import socket
import ssl
import threading
import time
from typing import Any
from urllib.parse import urlsplit

from core.webhooks import BODY_KEY, DUE_KEY, MSG_TTL_S, resolve, split_url

log = logging.getLogger(__name__)


def sign(secret: str, msg_id: str, timestamp: int, body: bytes) -> str:
    """The ``webhook-signature`` header value for one message."""
    key = base64.b64decode(secret.removeprefix("whsec_"))
    content = f"{msg_id}.{timestamp}.".encode() + body
    return "v1," + base64.b64encode(hmac.new(key, content, hashlib.sha256).digest()).decode()


class _PinnedHTTP(http.client.HTTPConnection):
    """An HTTP connection to ``ip``, whatever the host name resolves to now."""

    def __init__(self, host: str, port: int, ip: str, timeout: float) -> None:
        super().__init__(host, port, timeout=timeout)
        self.ip = ip

    def connect(self) -> None:
        self.sock = socket.create_connection((self.ip, self.port), self.timeout)


class _PinnedHTTPS(http.client.HTTPSConnection):
    """HTTPS to ``ip``, the certificate checked against the host name (SNI included)."""

    def __init__(self, host: str, port: int, ip: str, timeout: float) -> None:
        super().__init__(host, port, timeout=timeout, context=ssl.create_default_context())
        self.ip = ip

    def connect(self) -> None:
        sock = socket.create_connection((self.ip, self.port), self.timeout)
        self.sock = self._context.wrap_socket(sock, server_hostname=self.host)


def _post(url: str, secret: str, msg_id: str, body: bytes, timeout_s: float,
          allow_private: bool, ports: tuple[int, ...] | None) -> int:
    """POST once to the checked address; the answer's status (a redirect is not followed)."""
    scheme, host, port = split_url(url)
    if ports and port not in ports:
        raise ValueError(f"callback_url may use port {' or '.join(map(str, ports))} only")
    ip = resolve(host, port, allow_private)  # one lookup: the address checked is the one used
    parts = urlsplit(url)
    path = (parts.path or "/") + (f"?{parts.query}" if parts.query else "")
    conn = (_PinnedHTTPS if scheme == "https" else _PinnedHTTP)(host, port, ip, timeout_s)
    ts = int(time.time())
    try:
        conn.request("POST", path, body=body, headers={
            "content-type": "application/json", "user-agent": "edible-caustics-webhooks",
            "webhook-id": msg_id, "webhook-timestamp": str(ts),
            "webhook-signature": sign(secret, msg_id, ts, body)})
        resp = conn.getresponse()
        resp.read(65536)
        return resp.status
    finally:
        conn.close()


def _where(url: str) -> str:
    """A callback URL for the log: scheme, host and port (its path and query may carry the
    receiver's own secrets)."""
    parts = urlsplit(url)
    return f"{parts.scheme}://{parts.netloc.rpartition('@')[2]}"


def deliver_due(conn: Any, backoff_s: tuple[float, ...], timeout_s: float,
                allow_private: bool, ports: tuple[int, ...] | None = None) -> int:
    """Send every due message once; returns how many were sent successfully. ``ports``:
    None takes the settings' ``webhook_ports``."""
    if ports is None:
        from core.config import get_settings

        ports = get_settings().webhook_ports
    sent = 0
    for raw in conn.zrangebyscore(DUE_KEY, "-inf", time.time(), start=0, num=20):
        msg_id = raw.decode() if isinstance(raw, bytes) else raw
        if not conn.zrem(DUE_KEY, msg_id):  # another worker took it
            continue
        text = conn.get(BODY_KEY.format(msg_id))
        if text is None:
            continue
        rec = json.loads(text)
        try:
            code = _post(rec["url"], rec["secret"], msg_id, rec["body"].encode(), timeout_s,
                         allow_private, ports)
            ok = 200 <= code < 300
            why = f"HTTP {code}" + (" (a redirect, not followed)" if 300 <= code < 400 else "")
        except (OSError, ValueError, http.client.HTTPException) as exc:
            ok, why = False, str(exc)
        if ok:
            conn.delete(BODY_KEY.format(msg_id))
            sent += 1
            continue
        attempt = int(rec["attempt"])
        if attempt >= len(backoff_s):
            log.warning("webhook %s to %s failed for good (%s)", msg_id, _where(rec["url"]),
                        why)
            conn.delete(BODY_KEY.format(msg_id))
            continue
        rec["attempt"] = attempt + 1
        log.info("webhook %s to %s failed (%s); retrying in %g s", msg_id, _where(rec["url"]), why,
                 backoff_s[attempt])
        conn.set(BODY_KEY.format(msg_id), json.dumps(rec), ex=MSG_TTL_S)
        conn.zadd(DUE_KEY, {msg_id: time.time() + backoff_s[attempt]})
    return sent


class Sender(threading.Thread):
    """Delivers due webhooks every ``interval_s`` until ``stop()``; rides through Redis
    outages (it tries again at the next tick)."""

    def __init__(self, conn: Any, backoff_s: tuple[float, ...], timeout_s: float,
                 allow_private: bool, interval_s: float = 0.5) -> None:
        super().__init__(name="webhook-sender", daemon=True)
        self.conn, self.backoff_s, self.timeout_s = conn, backoff_s, timeout_s
        self.allow_private, self.interval_s = allow_private, interval_s
        self.stopping = threading.Event()

    def run(self) -> None:
        while not self.stopping.wait(self.interval_s):
            try:
                deliver_due(self.conn, self.backoff_s, self.timeout_s, self.allow_private)
            except Exception as exc:  # Redis down: next tick
                log.debug("webhook sender: %s", exc)

    def stop(self) -> None:
        self.stopping.set()
