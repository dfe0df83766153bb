"""Where job files live: one interface, two backends.

- ``LocalStorage``: a folder, ``<storage_dir>/<job id>/<name>`` (the default; API and workers
  on one machine, or sharing that folder).
- ``S3Storage``: an S3-compatible bucket, ``s3://BUCKET/PREFIX/<job id>/<name>``, chosen by
  ``EDIBLE_CAUSTICS_STORAGE_URL``. boto3 is configured the standard way (``AWS_ENDPOINT_URL``,
  ``AWS_ACCESS_KEY_ID``, ``AWS_SECRET_ACCESS_KEY``, ``AWS_DEFAULT_REGION``,
  ``AWS_CONFIG_FILE``); the bucket exists beforehand.

Files whose type is not compressed already (STL, NPY, CSV, text, JSON results) are stored
gzipped, as ``<name>.gz`` (in S3 with ``Content-Encoding: gzip``), and served as they are to
clients that accept gzip (``compressed`` says which): a standard design's three 26 MB STLs
take 43-47 % of that. ``get`` and ``fetch`` always give the plain bytes. The API and the worker both
use this module; it never imports Mitsuba, and boto3 only when S3 is configured.

An unreachable store (connection refused or timed out, a 5xx or throttling answer, a bucket
that is not there) raises ``StorageUnavailable`` from every method, never botocore's own
errors: the API answers it with 503 and Retry-After (``app.api.errors``), and a worker waits
for the store with ``Patient`` (retries with backoff within a deadline).
"""

from __future__ import annotations

import functools
import gzip
import json
import logging
import os
import shutil
import threading
import time
import zlib
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any
from urllib.parse import quote

from core.config import parse_s3_url
from core.contract import PARAMS_FILE, STATUS_FILE, UPLOAD_PREFIX, WEBHOOK_FILE
from worker.engine.files import atomic_write

log = logging.getLogger(__name__)

GZ = ".gz"
# Stored gzipped: everything but the formats that are compressed already (PNG) and the small
# control files the API reads on every poll (params.json, status.json, ...).
_PLAIN = (".png", ".npz")
_CONTROL = (PARAMS_FILE, STATUS_FILE, WEBHOOK_FILE)
CHUNK = 256 * 1024
GZIP_LEVEL = 6


def compressed(name: str) -> bool:
    """Whether ``name`` is stored gzipped."""
    return (not name.endswith(_PLAIN) and name not in _CONTROL
            and not name.startswith(f"{UPLOAD_PREFIX}."))


@dataclass
class Stored:
    """One stored file, ready to serve: its bytes as stored (gzipped when ``gzip``), their
    size, and a local path when the backend has one (a range-capable FileResponse)."""

    name: str
    gzip: bool
    size: int
    path: Path | None = None
    _body: Any = None  # S3's streaming body

    def chunks(self) -> Iterator[bytes]:
        """The stored bytes, a chunk at a time."""
        if self.path is not None:
            with open(self.path, "rb") as fh:
                while chunk := fh.read(CHUNK):
                    yield chunk
        else:
            try:
                yield from self._body.iter_chunks(CHUNK)
            finally:
                self._body.close()

    def plain_chunks(self) -> Iterator[bytes]:
        """The file's own bytes (gunzipped on the fly when stored gzipped)."""
        if not self.gzip:
            yield from self.chunks()
            return
        d = zlib.decompressobj(16 + zlib.MAX_WBITS)
        for chunk in self.chunks():
            out = d.decompress(chunk)
            if out:
                yield out
        tail = d.flush()
        if tail:
            yield tail

    def close(self) -> None:
        if self._body is not None:
            self._body.close()


class StorageUnavailable(RuntimeError):
    """The job storage cannot be reached now (an outage, not a missing file): try again."""


# S3 error codes that mean "the service, not the request": retry later.
_UNAVAILABLE_CODES = {"InternalError", "ServiceUnavailable", "SlowDown", "RequestTimeout",
                      "RequestTimeTooSkewed", "NoSuchBucket", "503", "500", "502", "504"}


def _outage(exc: BaseException) -> bool:
    """Whether a botocore / connection error means the store is unreachable (or failing)."""
    try:
        from botocore.exceptions import BotoCoreError, ClientError
    except ImportError:  # no boto3: no S3 either
        return isinstance(exc, (ConnectionError, TimeoutError))
    if isinstance(exc, ClientError):
        err = getattr(exc, "response", {}) or {}
        code = str(err.get("Error", {}).get("Code", ""))
        http = int(err.get("ResponseMetadata", {}).get("HTTPStatusCode") or 0)
        return http >= 500 or code in _UNAVAILABLE_CODES
    return isinstance(exc, (BotoCoreError, ConnectionError, TimeoutError))


def _translated(method: Callable) -> Callable:
    """Make ``method`` raise ``StorageUnavailable`` for an outage (see ``_outage``)."""

    @functools.wraps(method)
    def wrapper(*args: Any, **kwargs: Any) -> Any:
        try:
            return method(*args, **kwargs)
        except StorageUnavailable:
            raise
        except Exception as exc:
            if _outage(exc):
                raise StorageUnavailable(f"{type(exc).__name__}: {exc}") from exc
            raise

    return wrapper


class JobStorage:
    """The files of every job, by (job id, file name). Names are plain file names (no
    folders); ``.gz`` is the backend's business."""

    kind = "abstract"

    def get(self, job_id: str, name: str) -> bytes | None:
        raise NotImplementedError

    def get_json(self, job_id: str, name: str) -> dict[str, Any] | None:
        raw = self.get(job_id, name)
        if raw is None:
            return None
        try:
            data = json.loads(raw)
        except ValueError:
            return None
        return data if isinstance(data, dict) else None

    def put(self, job_id: str, name: str, data: bytes, media_type: str | None = None) -> int:
        """Store ``data`` as ``name`` (gzipped when ``compressed(name)``); returns the bytes
        stored. A reader sees the old file or the new one, never half of one."""
        raise NotImplementedError

    def put_json(self, job_id: str, name: str, data: dict[str, Any]) -> None:
        self.put(job_id, name, json.dumps(data, indent=1).encode(), "application/json")

    def put_file(self, job_id: str, name: str, path: Path, media_type: str | None = None
                 ) -> int:
        return self.put(job_id, name, Path(path).read_bytes(), media_type)

    def fetch(self, job_id: str, name: str, dest: Path) -> bool:
        """Write the plain file to ``dest`` (atomically); False when there is none."""
        raw = self.get(job_id, name)
        if raw is None:
            return False
        atomic_write(dest, raw)
        return True

    def open(self, job_id: str, name: str) -> Stored | None:
        raise NotImplementedError

    def names(self, job_id: str) -> set[str]:
        """The plain names of the job's files."""
        raise NotImplementedError

    def exists(self, job_id: str, name: str) -> bool:
        raise NotImplementedError

    def delete(self, job_id: str, name: str) -> None:
        raise NotImplementedError

    def delete_job(self, job_id: str) -> None:
        raise NotImplementedError

    def job_ids(self) -> list[str]:
        """Every job prefix / folder name there is (valid ids or not)."""
        raise NotImplementedError

    def modified(self, job_id: str) -> float | None:
        """When the job's files last changed (epoch seconds), None when it has none."""
        raise NotImplementedError

    def stored_bytes(self, job_id: str) -> int:
        raise NotImplementedError

    def free_bytes(self) -> int | None:
        """Free space for new jobs, or None where the backend has no such limit."""
        return None

    def url(self, job_id: str, name: str, filename: str | None, media_type: str
            ) -> str | None:
        """A presigned URL a browser can fetch the file from, None where there is none."""
        return None

    def ping(self) -> None:
        """Raise ``StorageUnavailable`` unless the store answers now (one cheap request)."""

    def where(self, job_id: str) -> str:
        """The job's prefix, for result files and logs."""
        raise NotImplementedError

    @property
    def location(self) -> str:
        """Where all jobs are: the folder, or s3://BUCKET/PREFIX."""
        raise NotImplementedError


class LocalStorage(JobStorage):
    kind = "local"

    def __init__(self, root: Path) -> None:
        self.root = Path(root)

    def _dir(self, job_id: str) -> Path:
        if not job_id or "/" in job_id or job_id in (".", ".."):
            raise ValueError(f"not a job id: {job_id!r}")
        return self.root / job_id

    def _path(self, job_id: str, name: str) -> Path | None:
        """The file as stored (gzipped or plain), or None."""
        if "/" in name or name.startswith("."):
            return None
        d = self._dir(job_id)
        for p in (d / (name + GZ), d / name):
            if p.is_file():
                return p
        return None

    def get(self, job_id: str, name: str) -> bytes | None:
        p = self._path(job_id, name)
        if p is None:
            return None
        try:
            raw = p.read_bytes()
        except OSError:
            return None
        return gzip.decompress(raw) if p.name.endswith(GZ) else raw

    def put(self, job_id: str, name: str, data: bytes, media_type: str | None = None) -> int:
        d = self._dir(job_id)
        d.mkdir(parents=True, exist_ok=True)
        gz = compressed(name)
        raw = gzip.compress(data, GZIP_LEVEL, mtime=0) if gz else data
        atomic_write(d / (name + GZ if gz else name), raw)
        (d / (name if gz else name + GZ)).unlink(missing_ok=True)  # the other form, if any
        return len(raw)

    def open(self, job_id: str, name: str) -> Stored | None:
        p = self._path(job_id, name)
        if p is None:
            return None
        try:
            size = p.stat().st_size
        except OSError:
            return None
        return Stored(name, p.name.endswith(GZ), size, path=p)

    def names(self, job_id: str) -> set[str]:
        try:
            entries = list(os.scandir(self._dir(job_id)))
        except OSError:
            return set()
        return {e.name[:-len(GZ)] if e.name.endswith(GZ) else e.name for e in entries
                if e.is_file() and not e.name.startswith(".")}

    def exists(self, job_id: str, name: str) -> bool:
        return self._path(job_id, name) is not None

    def delete(self, job_id: str, name: str) -> None:
        d = self._dir(job_id)
        for p in (d / name, d / (name + GZ)):
            p.unlink(missing_ok=True)

    def delete_job(self, job_id: str) -> None:
        shutil.rmtree(self._dir(job_id), ignore_errors=True)

    def job_ids(self) -> list[str]:
        try:
            return [e.name for e in os.scandir(self.root) if e.is_dir()]
        except OSError:
            return []

    def modified(self, job_id: str) -> float | None:
        try:
            return self._dir(job_id).stat().st_mtime
        except OSError:
            return None

    def stored_bytes(self, job_id: str) -> int:
        try:
            return sum(e.stat().st_size for e in os.scandir(self._dir(job_id)) if e.is_file())
        except OSError:
            return 0

    def ping(self) -> None:
        if not os.access(self.root if self.root.exists() else self.root.parent, os.W_OK):
            raise StorageUnavailable(f"{self.root} is not writable")

    def free_bytes(self) -> int | None:
        self.root.mkdir(parents=True, exist_ok=True)
        return shutil.disk_usage(self.root).free

    def where(self, job_id: str) -> str:
        return str(self._dir(job_id))

    @property
    def location(self) -> str:
        return str(self.root)


_CLIENTS: dict[tuple[int, str | None], Any] = {}
_CLIENTS_LOCK = threading.Lock()


def _s3_client(endpoint_url: str | None = None) -> Any:
    """One boto3 client per process (and endpoint): boto3 reads the standard AWS variables
    and config file. Created after any fork (keyed by pid): a connection pool must not be
    shared across one."""
    key = (os.getpid(), endpoint_url)
    with _CLIENTS_LOCK:
        client = _CLIENTS.get(key)
        if client is None:
            import boto3
            from botocore.config import Config

            # Two quick tries: during an outage the API answers 503 in a second or two
            # rather than holding its threads, and a worker's ``Patient`` does the waiting.
            cfg = Config(connect_timeout=2, read_timeout=30, retries={"max_attempts": 2,
                         "mode": "standard"}, max_pool_connections=32,
                         signature_version="s3v4")
            client = boto3.session.Session().client("s3", endpoint_url=endpoint_url,
                                                    config=cfg)
            _CLIENTS[key] = client
        return client


class S3Storage(JobStorage):
    kind = "s3"

    def __init__(self, bucket: str, prefix: str = "", public_url: str | None = None,
                 url_expires_s: int = 900) -> None:
        self.bucket = bucket
        self.prefix = prefix.strip("/")
        self.public_url = public_url
        self.url_expires_s = url_expires_s

    @property
    def client(self) -> Any:
        return _s3_client()

    def _base(self, job_id: str) -> str:
        if not job_id or "/" in job_id or job_id in (".", ".."):
            raise ValueError(f"not a job id: {job_id!r}")
        return f"{self.prefix}/{job_id}/" if self.prefix else f"{job_id}/"

    def _key(self, job_id: str, name: str) -> str:
        if "/" in name or name.startswith(".") or not name:
            raise ValueError(f"not a file name: {name!r}")
        return self._base(job_id) + (name + GZ if compressed(name) else name)

    @staticmethod
    def _missing(exc: Exception) -> bool:
        code = str(getattr(exc, "response", {}).get("Error", {}).get("Code", ""))
        return code in ("NoSuchKey", "404", "NotFound")

    def _get_object(self, job_id: str, name: str) -> Any | None:
        from botocore.exceptions import ClientError

        try:
            return self.client.get_object(Bucket=self.bucket, Key=self._key(job_id, name))
        except ClientError as exc:
            if self._missing(exc):
                return None
            raise

    @_translated
    def get(self, job_id: str, name: str) -> bytes | None:
        obj = self._get_object(job_id, name)
        if obj is None:
            return None
        raw = obj["Body"].read()
        return gzip.decompress(raw) if compressed(name) else raw

    @_translated
    def put(self, job_id: str, name: str, data: bytes, media_type: str | None = None) -> int:
        gz = compressed(name)
        raw = gzip.compress(data, GZIP_LEVEL, mtime=0) if gz else data
        extra: dict[str, str] = {"ContentType": media_type or "application/octet-stream"}
        if gz:
            extra["ContentEncoding"] = "gzip"
        self.client.put_object(Bucket=self.bucket, Key=self._key(job_id, name), Body=raw,
                               **extra)
        return len(raw)

    @_translated
    def open(self, job_id: str, name: str) -> Stored | None:
        obj = self._get_object(job_id, name)
        if obj is None:
            return None
        return Stored(name, compressed(name), int(obj["ContentLength"]), _body=obj["Body"])

    def _list(self, prefix: str, delimiter: str | None = None) -> Iterator[dict[str, Any]]:
        kwargs: dict[str, Any] = {"Bucket": self.bucket, "Prefix": prefix}
        if delimiter:
            kwargs["Delimiter"] = delimiter
        yield from self.client.get_paginator("list_objects_v2").paginate(**kwargs)

    def _objects(self, job_id: str) -> list[dict[str, Any]]:
        base = self._base(job_id)
        return [o for page in self._list(base) for o in page.get("Contents", [])
                if "/" not in o["Key"][len(base):]]

    @_translated
    def names(self, job_id: str) -> set[str]:
        base = self._base(job_id)
        out = set()
        for o in self._objects(job_id):
            n = o["Key"][len(base):]
            out.add(n[:-len(GZ)] if n.endswith(GZ) else n)
        return out

    @_translated
    def exists(self, job_id: str, name: str) -> bool:
        from botocore.exceptions import ClientError

        try:
            self.client.head_object(Bucket=self.bucket, Key=self._key(job_id, name))
            return True
        except ClientError as exc:
            if self._missing(exc):
                return False
            raise

    @_translated
    def delete(self, job_id: str, name: str) -> None:
        self.client.delete_object(Bucket=self.bucket, Key=self._key(job_id, name))

    @_translated
    def delete_job(self, job_id: str) -> None:
        keys = [{"Key": o["Key"]} for o in self._objects(job_id)]
        for i in range(0, len(keys), 1000):
            self.client.delete_objects(Bucket=self.bucket,
                                       Delete={"Objects": keys[i:i + 1000], "Quiet": True})

    @_translated
    def job_ids(self) -> list[str]:
        base = f"{self.prefix}/" if self.prefix else ""
        ids = []
        for page in self._list(base, "/"):
            for cp in page.get("CommonPrefixes", []):
                ids.append(cp["Prefix"][len(base):].rstrip("/"))
        return ids

    @_translated
    def modified(self, job_id: str) -> float | None:
        times = [o["LastModified"].timestamp() for o in self._objects(job_id)]
        return max(times) if times else None

    @_translated
    def stored_bytes(self, job_id: str) -> int:
        return sum(int(o["Size"]) for o in self._objects(job_id))

    @_translated
    def ping(self) -> None:
        from botocore.exceptions import ClientError

        try:
            self.client.head_bucket(Bucket=self.bucket)
        except ClientError as exc:  # no such bucket, no access: unusable all the same
            raise StorageUnavailable(f"bucket {self.bucket}: {exc}") from exc

    @_translated
    def url(self, job_id: str, name: str, filename: str | None, media_type: str
            ) -> str | None:
        params: dict[str, str] = {"Bucket": self.bucket, "Key": self._key(job_id, name),
                                  "ResponseContentType": media_type}
        if filename:
            params["ResponseContentDisposition"] = (
                f"attachment; filename*=utf-8''{quote(filename)}")
        # Signed for the address the browser uses (SigV4 signs the host): an URL signed for
        # an internal endpoint fails from outside.
        client = _s3_client(self.public_url) if self.public_url else self.client
        return client.generate_presigned_url("get_object", Params=params,
                                              ExpiresIn=self.url_expires_s)

    def where(self, job_id: str) -> str:
        return f"s3://{self.bucket}/{self._base(job_id)}"

    @property
    def location(self) -> str:
        return f"s3://{self.bucket}/{self.prefix}"


class Patient:
    """A storage that waits out outages: each call is retried on ``StorageUnavailable``
    with backoff (0.5 s, doubling to 10 s) until ``patience_s`` has passed, then the last
    ``StorageUnavailable`` is raised. What a worker uses, so a design rides through a store
    that is down for a while; the API answers 503 instead of waiting."""

    def __init__(self, inner: JobStorage, patience_s: float) -> None:
        self.inner, self.patience_s = inner, patience_s

    def __getattr__(self, name: str) -> Any:
        attr = getattr(self.inner, name)
        if not callable(attr):
            return attr

        @functools.wraps(attr)
        def call(*args: Any, **kwargs: Any) -> Any:
            deadline, delay = time.monotonic() + self.patience_s, 0.5
            while True:
                try:
                    return attr(*args, **kwargs)
                except StorageUnavailable as exc:
                    if time.monotonic() + delay > deadline:
                        raise
                    log.warning("storage unavailable (%s: %s); retrying in %g s", name, exc,
                                delay)
                    time.sleep(delay)
                    delay = min(2 * delay, 10.0)

        return call


_BY_CONFIG: dict[tuple, JobStorage] = {}


def storage_for(settings: Any) -> JobStorage:
    """The storage that ``settings`` (a ``core.config.Settings``) names."""
    key = (settings.storage_url, str(settings.storage_dir), settings.s3_public_url,
           settings.download_url_expires_s)
    got = _BY_CONFIG.get(key)
    if got is None:
        if settings.storage_url:
            bucket, prefix = parse_s3_url(settings.storage_url)
            got = S3Storage(bucket, prefix, settings.s3_public_url,
                            settings.download_url_expires_s)
        else:
            got = LocalStorage(settings.storage_dir)
        _BY_CONFIG[key] = got
    return got



def check(settings: Any, create: bool = False) -> str:
    """Write, read and delete a probe file in the configured storage (creating the bucket
    first with ``create``); returns where it is, raises with the storage's own error."""
    st = storage_for(settings)
    if create and isinstance(st, S3Storage):
        from botocore.exceptions import ClientError

        try:
            st.client.create_bucket(Bucket=st.bucket)
        except ClientError as exc:
            code = exc.response.get("Error", {}).get("Code", "")
            if code not in ("BucketAlreadyOwnedByYou", "BucketAlreadyExists"):
                raise
    probe = ".probe"
    st.put(probe, "probe.txt", b"ok")
    if st.get(probe, "probe.txt") != b"ok":
        raise RuntimeError(f"{st.where(probe)}: the probe file read back differently")
    st.delete_job(probe)
    return st.location


def main(argv: list[str] | None = None) -> int:
    """``python -m core.storage [--create-bucket]``: check the configured storage."""
    import argparse
    import sys

    from core.config import get_settings

    ap = argparse.ArgumentParser(prog="python -m core.storage", description=main.__doc__)
    ap.add_argument("--create-bucket", action="store_true",
                    help="create the S3 bucket first if it does not exist")
    args = ap.parse_args(argv)
    try:
        where = check(get_settings(), args.create_bucket)
    except Exception as exc:  # noqa: BLE001 - one line for the operator
        sys.stderr.write(f"storage check failed: {type(exc).__name__}: {exc}\n")
        return 1
    sys.stdout.write(f"storage ok: {where}\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
