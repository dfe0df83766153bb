"""Links that work without a header, and secrets the service can make again.

A download or preview link is signed for one job, one file and a short time, as S3's
presigned URLs are: ``/api/jobs/{id}/files/{name}?exp=T&sig=S`` with ``S`` the base64url
HMAC-SHA256 of ``"{id}\\n{name}\\n{T}"`` under the server's key. It grants that one file
until ``T`` (Unix seconds), nothing else, so a job token or an API key never travels in a URL
(URLs end up in access logs, histories and Referer headers).

The server's key is ``EDIBLE_CAUSTICS_SECRET_KEY``, or else 32 random bytes written once to
``<storage_dir>/secret.key`` (mode 0600), which every API process that shares the storage
folder reads.
"""

from __future__ import annotations

import base64
import hashlib
import hmac
import os
import secrets
import time
from pathlib import Path

from core.config import Settings

SECRET_FILE = "secret.key"
_CACHE: dict[Path, bytes] = {}


def server_key(settings: Settings) -> bytes:
    if settings.secret_key:
        return settings.secret_key.encode()
    path = settings.storage_dir / SECRET_FILE
    key = _CACHE.get(path)
    if key is not None:
        return key
    try:
        key = path.read_bytes()
    except FileNotFoundError:
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_name(f".{SECRET_FILE}.{os.getpid()}.{secrets.token_hex(4)}")
        fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
        with os.fdopen(fd, "wb") as f:
            f.write(secrets.token_bytes(32))
        try:  # the first process to get there wins; the others read its key
            os.link(tmp, path)
        except FileExistsError:
            pass
        finally:
            tmp.unlink()
        key = path.read_bytes()
    if len(key) < 32:
        raise RuntimeError(f"{path} holds fewer than 32 bytes; delete it to make a new one")
    _CACHE[path] = key
    return key


def _mac(key: bytes, *parts: str) -> str:
    digest = hmac.new(key, "\n".join(parts).encode(), hashlib.sha256).digest()
    return base64.urlsafe_b64encode(digest).decode().rstrip("=")


PREVIEW = "preview"  # the name a link to the preview route is signed for


def signed(settings: Settings, job_id: str, name: str, now: float | None = None) -> str:
    """The path and query of a link to file ``name`` of job ``job_id`` (``PREVIEW``: the
    preview route), good for ``download_url_expires_s`` (the expiry is rounded up to the
    minute, so a page polling every second gets the same link, and its browser's cache
    works)."""
    now = time.time() if now is None else now
    exp = (int(now + settings.download_url_expires_s) // 60 + 1) * 60
    sig = _mac(server_key(settings), "file", job_id, name, str(exp))
    base = f"/api/jobs/{job_id}"
    path = f"{base}/preview.png" if name == PREVIEW else f"{base}/files/{name}"
    return f"{path}?exp={exp}&sig={sig}"


def valid(settings: Settings, job_id: str, name: str, exp: str | None, sig: str | None
          ) -> bool:
    """Whether ``exp`` and ``sig`` are a link's, for this job and file, not yet expired."""
    if not exp or not sig or not exp.isdigit() or len(sig) > 64:
        return False
    if int(exp) < time.time():
        return False
    want = _mac(server_key(settings), "file", job_id, name, exp)
    return hmac.compare_digest(want.encode(), sig.encode())


def derived(settings: Settings, purpose: str, *parts: str, n: int = 32) -> bytes:
    """``n`` bytes that only this server can make again from ``parts``: a replayed answer's
    job token and webhook secret are made so, and so never stored."""
    out = b""
    counter = 0
    while len(out) < n:
        out += hmac.new(server_key(settings), "\n".join((purpose, str(counter), *parts))
                        .encode(), hashlib.sha256).digest()
        counter += 1
    return out[:n]
