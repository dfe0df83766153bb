"""Completion webhooks, the part the API and the workers share: the callback URL's rules, the
job's signing secret, and the queue of deliveries in Redis.

A job submitted with a ``callback_url`` gets one POST when it ends (``worker.webhooks``
sends it, signed as Standard Webhooks, https://www.standardwebhooks.com/, under the job's
``whsec_`` secret that ``POST /api/jobs`` returned once). The API checks the URL when the job
is submitted (``check_url``) and makes the secret (``new_secret``); whoever ends a job, a
worker or the API cancelling a queued one (``core.contract.record_end``), queues the event
(``schedule``).

A delivery cannot be turned inward (Standard Webhooks' guidance for senders): the host is
resolved once, every address it has must be public (unless ``webhook_allow_private``), the
connection goes to the address that was checked (a second lookup, DNS rebinding, changes
nothing), only the ports in ``webhook_ports`` (80 and 443) may be named, and no redirect is
followed (a 3xx answer is a failed delivery).

Deliveries wait in a Redis sorted set (``DUE_KEY``) scored by when they are due, each
message under ``BODY_KEY``.
"""

from __future__ import annotations

import base64
import ipaddress
import json
import secrets
import socket
import time
import uuid
from typing import Any
from urllib.parse import urlsplit

DUE_KEY = "edible-caustics:webhooks:due"
BODY_KEY = "edible-caustics:webhooks:msg:{}"
MSG_TTL_S = 7 * 24 * 3600


def new_secret() -> str:
    return "whsec_" + base64.b64encode(secrets.token_bytes(24)).decode()


DEFAULT_PORTS = (80, 443)


def split_url(url: str) -> tuple[str, str, int]:
    """(scheme, host, port) of a callback URL; raises ValueError for one that is not."""
    if len(url) > 2000:
        raise ValueError("callback_url is longer than 2000 characters")
    parts = urlsplit(url)
    if parts.scheme not in ("http", "https") or not parts.hostname:
        raise ValueError("callback_url must be an http:// or https:// URL with a host")
    if parts.username or parts.password:
        raise ValueError("callback_url must not carry a user name or password")
    try:
        port = parts.port or (443 if parts.scheme == "https" else 80)
    except ValueError:
        raise ValueError("callback_url has an invalid port") from None
    return parts.scheme, parts.hostname, port


def resolve(host: str, port: int, allow_private: bool) -> str:
    """The address to connect to: the host's first address, after every address it has
    was checked to be public (unless ``allow_private``); raises ValueError."""
    try:
        infos = socket.getaddrinfo(host, port, type=socket.SOCK_STREAM)
    except (OSError, UnicodeError):
        raise ValueError(f"callback_url: the host {host!r} cannot be resolved") from None
    addresses = [str(info[4][0]) for info in infos]
    if not addresses:
        raise ValueError(f"callback_url: the host {host!r} has no address")
    if not allow_private:
        for a in addresses:
            ip = ipaddress.ip_address(a.split("%")[0])
            if not ip.is_global:
                raise ValueError("callback_url must reach a public address (this service "
                                 "does not call private or loopback networks)")
    return addresses[0]


def check_url(url: str, allow_private: bool,
              ports: tuple[int, ...] | None = DEFAULT_PORTS) -> str:
    """Return ``url`` if it may be called back; raise ValueError saying why not. ``ports``:
    the ports it may name (empty or None: any)."""
    _, host, port = split_url(url)
    if ports and port not in ports:
        raise ValueError(f"callback_url may use port {' or '.join(map(str, ports))} only, "
                         f"not {port}")
    resolve(host, port, allow_private)
    return url


def schedule(conn: Any, url: str, secret: str, event: dict[str, Any]) -> str:
    """Queue one delivery now; returns its message id."""
    msg_id = f"msg_{uuid.uuid4().hex}"
    record = {"url": url, "secret": secret, "body": json.dumps(event, separators=(",", ":")),
              "attempt": 0}
    pipe = conn.pipeline()
    pipe.set(BODY_KEY.format(msg_id), json.dumps(record), ex=MSG_TTL_S)
    pipe.zadd(DUE_KEY, {msg_id: time.time()})
    pipe.execute()
    return msg_id
