"""API keys: a small file of hashed keys in the storage folder, each with its quota.

``storage/keys.json``: ``{name: {"id": ..., "sha256": ..., "max_active": n, "large": bool,
"created_at": t, "revoked_at": t | null}}``. A key's jobs belong to its ``id``, 128 random
bits made with the key and never reused: the name is a label, and a new key of a revoked
key's name owns none of the old key's jobs. A key is ``ec_<name>_<43 random chars>``; only
its SHA-256 is kept (keys are 256-bit random, so a plain hash is as good as a slow one). The
file is shared by every API process and worker through the storage folder, written through a
temporary file and a rename, and re-read when its mtime changes.
"""

from __future__ import annotations

import hashlib
import json
import re
import secrets
import threading
import time
import uuid
from dataclasses import dataclass
from pathlib import Path

from core.contract import write_json_atomic

KEYS_FILE = "keys.json"
_NAME = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_.-]{0,63}$")


@dataclass(frozen=True)
class ApiKey:
    name: str
    max_active: int
    large: bool
    id: str | None = None  # None: a key made before ids (its jobs are owned by its name)

    @property
    def owner(self) -> str:
        """The owner of this key's jobs."""
        return f"key:{self.id}" if self.id else f"key:{self.name}"


def digest(secret: str) -> str:
    return hashlib.sha256(secret.encode()).hexdigest()


def _load(path: Path) -> dict[str, dict]:
    try:
        data = json.loads(path.read_text())
    except FileNotFoundError:
        return {}
    return data if isinstance(data, dict) else {}


def create(storage: Path, name: str, max_active: int, large: bool = False) -> str:
    """Make a key called ``name``; return it (it is not stored, only its hash)."""
    if not _NAME.match(name):
        raise ValueError("a key name is 1-64 letters, digits, '.', '_' or '-'")
    storage.mkdir(parents=True, exist_ok=True)
    path = storage / KEYS_FILE
    keys = _load(path)
    if name in keys and keys[name].get("revoked_at") is None:
        raise ValueError(f"a key called {name!r} exists; revoke it first")
    key = f"ec_{name}_{secrets.token_urlsafe(32)}"
    keys[name] = {"id": uuid.uuid4().hex, "sha256": digest(key),
                  "max_active": int(max_active), "large": bool(large),
                  "created_at": time.time(), "revoked_at": None}
    write_json_atomic(path, keys)
    return key


def revoke(storage: Path, name: str) -> None:
    path = storage / KEYS_FILE
    keys = _load(path)
    if name not in keys or keys[name].get("revoked_at") is not None:
        raise ValueError(f"no active key called {name!r}")
    keys[name]["revoked_at"] = time.time()
    write_json_atomic(path, keys)


class KeyRing:
    """Looks keys up by hash; re-reads the file when it changes."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._cache: dict[Path, tuple[float, dict[str, ApiKey]]] = {}

    def lookup(self, storage: Path, secret: str) -> ApiKey | None:
        if not secret.startswith("ec_"):
            return None
        path = storage / KEYS_FILE
        try:
            mtime = path.stat().st_mtime_ns
        except FileNotFoundError:
            return None
        with self._lock:
            cached = self._cache.get(path)
            if cached is None or cached[0] != mtime:
                by_hash = {v["sha256"]: ApiKey(n, int(v.get("max_active", 1)),
                                               bool(v.get("large")), v.get("id"))
                           for n, v in _load(path).items() if v.get("revoked_at") is None}
                cached = (mtime, by_hash)
                self._cache[path] = cached
        return cached[1].get(digest(secret))


KEYRING = KeyRing()
