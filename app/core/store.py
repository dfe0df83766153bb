"""A job as the API sees it: its files in the job storage plus its RQ job in Redis.

Redis holds the live state (queue position, progress in ``job.meta``); the storage
(``core.storage``: a folder or a bucket) holds the inputs, the owner, the files and
``status.json`` that the worker writes when it ends. A job is known when its params.json is
stored, so finished jobs stay listed after Redis has expired them, until the reaper deletes
them after the retention period.
"""

from __future__ import annotations

import re
import threading
import time
from collections import OrderedDict
from typing import Any

from redis import Redis
from rq import Queue
from rq.exceptions import NoSuchJobError
from rq.job import Job, JobStatus

from core.contract import PARAMS_FILE, STATUS_FILE, WORKER_DIED, cancel_key
from core.storage import JobStorage, StorageUnavailable
from worker.engine.files import MEDIA_TYPES

_JOB_ID = re.compile(r"^[0-9a-f]{8}-[0-9a-f]{4}-4[0-9a-f]{3}-[89ab][0-9a-f]{3}-[0-9a-f]{12}$")

# The files a client may download, with their media types: exactly the engine's list
# (worker/engine/files.py). Nothing else leaves a job's storage.
FILES: dict[str, str] = MEDIA_TYPES
ENDED = ("succeeded", "failed", "cancelled")
# Each owner's jobs, in Redis: a sorted set (id -> created_at) that the list reads, and a
# hash (id -> the job's estimated stored bytes) that the storage quota sums.
OWNER_JOBS = "edible-caustics:owner:{}:jobs"
OWNER_BYTES = "edible-caustics:owner:{}:bytes"
# what a client is told of where its job ran: no host names
RAN_ON_PUBLIC = ("queue", "variant", "worker")


def valid_job_id(job_id: str) -> bool:
    return bool(_JOB_ID.match(job_id))


class _ParamsCache:
    """params.json never changes once written: keep the last few hundred in memory (status
    polls read the owner and the token's hash from it on every request). Only found ones are
    kept, so a job is known once its params.json is there."""

    def __init__(self, size: int = 2048) -> None:
        self.size = size
        self.lock = threading.Lock()
        self.items: OrderedDict[str, dict[str, Any]] = OrderedDict()

    def get(self, storage: JobStorage, job_id: str) -> dict[str, Any] | None:
        key = storage.where(job_id)
        with self.lock:
            if key in self.items:
                self.items.move_to_end(key)
                return self.items[key]
        data = storage.get_json(job_id, PARAMS_FILE)
        if data is None:
            return None
        with self.lock:
            self.items[key] = data
            while len(self.items) > self.size:
                self.items.popitem(last=False)
        return data

    def cached(self, storage: JobStorage, job_id: str) -> bool:
        if not valid_job_id(job_id):
            return False
        with self.lock:
            return storage.where(job_id) in self.items

    def forget(self, storage: JobStorage, job_id: str) -> None:
        with self.lock:
            self.items.pop(storage.where(job_id), None)


PARAMS = _ParamsCache()


def job_exists(storage: JobStorage, job_id: str) -> bool:
    """Whether ``job_id`` is a well-formed id of a job whose params.json is stored."""
    return valid_job_id(job_id) and PARAMS.get(storage, job_id) is not None


def stored(storage: JobStorage, job_id: str) -> dict[str, Any]:
    """The job's params.json ({} when there is none)."""
    return PARAMS.get(storage, job_id) or {}


def fetch_rq_job(redis: Redis, job_id: str) -> Job | None:
    try:
        return Job.fetch(job_id, connection=redis)
    except NoSuchJobError:
        return None


def _failure_reason(job: Job | None) -> str:
    meta_error = (job.meta.get("error") if job is not None else None) or None
    if meta_error:
        return str(meta_error)
    text = ""
    if job is not None:
        result = job.latest_result()
        text = (result.exc_string if result is not None else "") or ""
    if "Work-horse terminated unexpectedly" in text or "AbandonedJobError" in text:
        return WORKER_DIED
    if "JobTimeoutException" in text:
        return "The design took longer than the time limit; use a smaller preset"
    return "The design failed; see the worker's log"


def _light_state(redis: Redis, job_id: str) -> tuple[str | None, dict[str, Any]]:
    """(RQ status, meta) with one HMGET: the status poll needs no more of the job (a full
    ``Job.fetch`` also reads and unpickles its arguments, result and history)."""
    from rq.serializers import resolve_serializer

    status, raw_meta = redis.hmget(Job.key_for(job_id), "status", "meta")
    meta: dict[str, Any] = {}
    if raw_meta:
        try:
            meta = resolve_serializer().loads(raw_meta)
        except Exception:  # noqa: BLE001 - an unreadable meta is no reason to fail a poll
            meta = {}
    return (status.decode() if status else None), meta


def describe(redis: Redis, queue: Queue, storage: JobStorage, job_id: str,
             links: dict[str, Any]) -> dict[str, Any]:
    """Everything GET /api/jobs/{id} answers, as a dict for ``JobInfo``. One or two Redis
    round trips; status.json is read only when Redis does not say the job is live (queued,
    or running without an end in its meta); no registry clean-up (the API's maintenance
    thread does that every few seconds, not every poll)."""
    rq_status, meta = _light_state(redis, job_id)
    live = (rq_status in (JobStatus.QUEUED, JobStatus.SCHEDULED, JobStatus.DEFERRED,
                          JobStatus.STARTED) and meta.get("state") not in ENDED)
    status_file = None if live else storage.get_json(job_id, STATUS_FILE)
    params = stored(storage, job_id)
    info: dict[str, Any] = {"id": job_id, "params": params.get("params"),
                            "created_at": params.get("created_at"), "links": links,
                            "callback_url": params.get("callback_url")}
    ended = status_file is not None and status_file.get("status") in ENDED
    if ended:
        NAMES.drop(storage, job_id)  # its final files: a fresh listing

    if ended:
        # The worker's own account wins once the job has ended (also while Redis, or the
        # worker's last word to it, lags behind).
        state = status_file["status"]  # type: ignore[index]
        info["error"] = status_file.get("error")  # type: ignore[union-attr]
        info["finished_at"] = status_file.get("finished_at")  # type: ignore[union-attr]
    elif rq_status in (JobStatus.QUEUED, JobStatus.SCHEDULED, JobStatus.DEFERRED):
        state = "queued"
        info["position"] = queue.get_job_position(job_id)
    elif rq_status == JobStatus.STARTED:
        state = "running"
    elif rq_status in (JobStatus.CANCELED, JobStatus.STOPPED):
        state = "cancelled"
    elif rq_status == JobStatus.FAILED:
        state = "failed"
        info["error"] = _failure_reason(fetch_rq_job(redis, job_id))
    elif rq_status == JobStatus.FINISHED:
        state = "cancelled" if meta.get("state") == "cancelled" else "succeeded"
    else:
        state = "failed"
        info["error"] = "The job's record was lost (Redis was reset); submit it again"
    if state != "failed":
        info["error"] = None

    info["status"] = state
    for key in ("stage", "iteration", "iterations", "loss", "elapsed_s", "eta_s", "attempt",
                "notice", "ran_on", "final_files", "figures"):
        if meta.get(key) is not None:
            info[key] = meta[key]
    for key in ("ran_on", "final_files"):
        if ended and status_file.get(key) is not None:  # type: ignore[union-attr]
            info[key] = status_file[key]  # type: ignore[index]
    if isinstance(info.get("ran_on"), dict):
        info["ran_on"] = {k: v for k, v in info["ran_on"].items() if k in RAN_ON_PUBLIC}
    if state == "succeeded":
        info["final_files"] = existing_files(storage, job_id)
        info["percent"] = 100.0
        info["eta_s"] = 0.0
    else:
        info["percent"] = float(meta.get("percent") or 0.0)
    if state == "running":
        info["cancel_requested"] = bool(redis.exists(cancel_key(job_id)))
    return info


class StatusCache:
    """The last answer per job for ``ttl_s`` (0: off): fifty clients polling one design every
    second read Redis a couple of times a second, not fifty. Progress moves once an
    iteration anyway; a cancel or delete drops the entry at once."""

    def __init__(self, size: int = 4096) -> None:
        self.size = size
        self.lock = threading.Lock()
        self.items: OrderedDict[str, tuple[float, dict[str, Any]]] = OrderedDict()

    def get(self, job_id: str, ttl_s: float) -> dict[str, Any] | None:
        if ttl_s <= 0:
            return None
        with self.lock:
            hit = self.items.get(job_id)
        if hit is None:
            return None
        if hit[1].get("finished_at"):  # ended, by its status.json: the answer stays
            ttl_s = max(ttl_s, ENDED_CACHE_S)
        return hit[1] if time.monotonic() - hit[0] < ttl_s else None

    def put(self, job_id: str, info: dict[str, Any]) -> None:
        with self.lock:
            self.items[job_id] = (time.monotonic(), info)
            self.items.move_to_end(job_id)
            while len(self.items) > self.size:
                self.items.popitem(last=False)

    def drop(self, job_id: str) -> None:
        with self.lock:
            self.items.pop(job_id, None)


STATUS = StatusCache()
ENDED_CACHE_S = 5.0  # an ended job's status (dropped at once by this API's cancel / delete)
NAMES_CACHE_S = 1.0  # a job's stored file names, for the links of a status poll
NAMES_STALE_S = 120.0  # ... and while the store is unreachable, the last listing this old


class _NamesCache:
    """A job's stored file names for ``NAMES_CACHE_S`` (one listing of the bucket a second
    per job, not one per poll); while the store is unreachable, the last listing (up to
    ``NAMES_STALE_S`` old), so a running job's poll still answers from Redis."""

    def __init__(self, size: int = 4096) -> None:
        self.size, self.lock = size, threading.Lock()
        self.items: OrderedDict[str, tuple[float, set[str]]] = OrderedDict()

    def get(self, storage: JobStorage, job_id: str) -> set[str]:
        key = storage.where(job_id)
        with self.lock:
            hit = self.items.get(key)
        if hit is not None and time.monotonic() - hit[0] < NAMES_CACHE_S:
            return hit[1]
        try:
            names = storage.names(job_id)
        except StorageUnavailable:
            if hit is not None and time.monotonic() - hit[0] < NAMES_STALE_S:
                return hit[1]  # the store is down: the files listed a moment ago
            raise
        with self.lock:
            self.items[key] = (time.monotonic(), names)
            self.items.move_to_end(key)
            while len(self.items) > self.size:
                self.items.popitem(last=False)
        return names

    def drop(self, storage: JobStorage, job_id: str) -> None:
        with self.lock:
            self.items.pop(storage.where(job_id), None)


NAMES = _NamesCache()


def existing_files(storage: JobStorage, job_id: str) -> list[str]:
    present = NAMES.get(storage, job_id)
    return [name for name in FILES if name in present]


def record_cancelled(storage: JobStorage, job_id: str) -> None:
    """status.json for a job cancelled before any worker touched it."""
    storage.put_json(job_id, STATUS_FILE, {"status": "cancelled", "error": None,
                                           "finished_at": time.time()})


def index_job(redis: Redis, owner: str, job_id: str, created_at: float,
              stored_bytes: int) -> None:
    """Put a new job in its owner's index."""
    pipe = redis.pipeline()
    pipe.zadd(OWNER_JOBS.format(owner), {job_id: created_at})
    pipe.hset(OWNER_BYTES.format(owner), job_id, int(stored_bytes))
    pipe.execute()


def unindex_job(redis: Redis, owner: str, job_id: str) -> None:
    pipe = redis.pipeline()
    pipe.zrem(OWNER_JOBS.format(owner), job_id)
    pipe.hdel(OWNER_BYTES.format(owner), job_id)
    pipe.execute()


def owner_jobs(redis: Redis, storage: JobStorage, owner: str, offset: int, limit: int
               ) -> tuple[list[str], int]:
    """(a page of the owner's job ids, newest first; how many the owner has), read from the
    owner's own index: the cost does not grow with other owners' jobs. An id whose job is
    gone (deleted by a reaper that had no Redis) leaves the index here."""
    key = OWNER_JOBS.format(owner)
    while True:
        page = [i.decode() for i in redis.zrevrange(key, offset, offset + limit - 1)]
        gone = [i for i in page if not job_exists(storage, i)]
        if not gone:
            return page, int(redis.zcard(key))
        for i in gone:
            unindex_job(redis, owner, i)


INDEX_BUILT = "edible-caustics:owner-index:built"


def build_owner_index(redis: Redis, storage: JobStorage) -> int:
    """Put every stored job in its owner's index, once per Redis (for jobs made before the
    index existed, or after Redis lost it); returns how many were indexed (0: it was
    built already). Adding a job twice changes nothing, so a job admitted meanwhile is
    safe."""
    if redis.exists(INDEX_BUILT):
        return 0
    n = 0
    for job_id in storage.job_ids():
        p = PARAMS.get(storage, job_id) if valid_job_id(job_id) else None
        if p and p.get("owner"):
            kept = int((p.get("estimate") or {}).get("stored_bytes") or 0)
            index_job(redis, p["owner"], job_id, float(p.get("created_at") or 0.0), kept)
            n += 1
    redis.set(INDEX_BUILT, time.time())
    return n


def owner_stored_bytes(redis: Redis, owner: str) -> int:
    """The estimated stored bytes of the owner's jobs still kept."""
    return sum(int(v) for v in redis.hvals(OWNER_BYTES.format(owner)))


def remove_job(redis: Redis | None, storage: JobStorage, job_id: str) -> None:
    """Delete a job's files (and its RQ record and its place in its owner's index when given
    a connection)."""
    owner = stored(storage, job_id).get("owner") if valid_job_id(job_id) else None
    if redis is not None and owner:
        unindex_job(redis, owner, job_id)
    PARAMS.forget(storage, job_id)
    STATUS.drop(job_id)
    NAMES.drop(storage, job_id)
    # params.json first: the job stops being a job (and a running design's watcher stops)
    storage.delete(job_id, PARAMS_FILE)
    storage.delete_job(job_id)
    if redis is not None:
        job = fetch_rq_job(redis, job_id)
        if job is not None and job.get_status(refresh=False) != JobStatus.STARTED:
            job.delete(remove_from_queue=True)
        redis.delete(cancel_key(job_id))


def reap(storage: JobStorage, retention_s: float, redis: Redis | None = None,
         now: float | None = None) -> list[str]:
    """Delete ended jobs older than ``retention_s`` (by status.json's finished_at), and
    leftovers (jobs without params.json, a day old); returns the deleted ids."""
    now = time.time() if now is None else now
    removed: list[str] = []
    for job_id in storage.job_ids():
        if not valid_job_id(job_id):
            continue
        status = storage.get_json(job_id, STATUS_FILE)
        if status is not None and status.get("status") in ENDED:
            expired = float(status.get("finished_at") or 0.0) < now - retention_s
        elif not storage.exists(job_id, PARAMS_FILE):
            expired = (storage.modified(job_id) or 0.0) < now - 86400
        else:
            continue
        if expired:
            remove_job(redis, storage, job_id)
            removed.append(job_id)
    return removed
