"""A job as the API sees it: its folder under storage/ plus its RQ job in Redis.

Redis holds the live state (queue position, progress in ``job.meta``); the folder holds the
inputs, the owner, the files and ``status.json`` that the worker writes when it ends. A job
is known when its folder holds ``params.json``, so finished jobs stay listed after Redis has
expired them, until the reaper deletes them after the retention period.
"""

from __future__ import annotations

import json
import os
import re
import shutil
import threading
import time
from collections import OrderedDict
from pathlib import Path
from typing import Any

from redis import Redis
from rq import Queue
from rq.exceptions import NoSuchJobError
from rq.job import Job, JobStatus

from worker.engine.files import MEDIA_TYPES
from worker.jobs import (
    PARAMS_FILE,
    STATUS_FILE,
    WORKER_DIED,
    cancel_key,
    write_json_atomic,
)

_JOB_ID = re.compile(r"^[0-9a-f]{8}-[0-9a-f]{4}-4[0-9a-f]{3}-[89ab][0-9a-f]{3}-[0-9a-f]{12}$")

# The files a client may download, with their media types: exactly the engine's list
# (worker/engine/files.py). Nothing else leaves a job folder.
FILES: dict[str, str] = MEDIA_TYPES
ENDED = ("succeeded", "failed", "cancelled")


def valid_job_id(job_id: str) -> bool:
    return bool(_JOB_ID.match(job_id))


def job_dir(storage: Path, job_id: str) -> Path | None:
    """The job's folder, or None for a malformed or unknown id."""
    if not valid_job_id(job_id):
        return None
    d = storage / job_id
    return d if (d / PARAMS_FILE).is_file() else None


def _read_json(path: Path) -> dict[str, Any] | None:
    try:
        data = json.loads(path.read_text())
    except (OSError, ValueError):
        return None
    return data if isinstance(data, dict) else None


class _ParamsCache:
    """params.json never changes once written: keep the last few hundred in memory (status
    polls read the owner and the token's hash from it on every request)."""

    def __init__(self, size: int = 2048) -> None:
        self.size = size
        self.lock = threading.Lock()
        self.items: OrderedDict[str, dict[str, Any]] = OrderedDict()

    def get(self, folder: Path) -> dict[str, Any]:
        key = str(folder)
        with self.lock:
            if key in self.items:
                self.items.move_to_end(key)
                return self.items[key]
        data = _read_json(folder / PARAMS_FILE) or {}
        with self.lock:
            self.items[key] = data
            while len(self.items) > self.size:
                self.items.popitem(last=False)
        return data

    def forget(self, folder: Path) -> None:
        with self.lock:
            self.items.pop(str(folder), None)


PARAMS = _ParamsCache()


def stored(folder: Path) -> dict[str, Any]:
    return PARAMS.get(folder)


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


def describe(redis: Redis, queue: Queue, folder: Path, links: dict[str, Any]) -> dict[str, Any]:
    """Everything GET /api/jobs/{id} answers, as a dict for ``JobInfo``. One or two Redis
    round trips and two small file reads; no registry clean-up (the API's maintenance thread
    does that every few seconds, not every poll)."""
    job_id = folder.name
    status_file = _read_json(folder / STATUS_FILE)
    params = stored(folder)
    info: dict[str, Any] = {"id": job_id, "params": params.get("params"),
                            "created_at": params.get("created_at"), "links": links,
                            "callback_url": params.get("callback_url")}
    ended = status_file is not None and status_file.get("status") in ENDED
    rq_status, meta = _light_state(redis, job_id)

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
                "notice", "final_files", "figures"):
        if meta.get(key) is not None:
            info[key] = meta[key]
    if ended and status_file.get("final_files") is not None:  # type: ignore[union-attr]
        info["final_files"] = status_file["final_files"]  # type: ignore[index]
    if state == "succeeded":
        info["final_files"] = existing_files(folder)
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
        return hit[1] if hit is not None and time.monotonic() - hit[0] < ttl_s else None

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


def existing_files(folder: Path) -> list[str]:
    try:
        present = {e.name for e in os.scandir(folder) if e.is_file()}
    except OSError:
        return []
    return [name for name in FILES if name in present]


def record_cancelled(folder: Path) -> None:
    """status.json for a job cancelled before any worker touched it."""
    write_json_atomic(folder / STATUS_FILE, {"status": "cancelled", "error": None,
                                             "finished_at": time.time()})


def owner_job_dirs(storage: Path, owner: str) -> list[Path]:
    """The owner's job folders, newest first."""
    if not storage.is_dir():
        return []
    dirs = []
    for d in storage.iterdir():
        if valid_job_id(d.name) and (d / PARAMS_FILE).is_file():
            p = stored(d)
            if p.get("owner") == owner:
                dirs.append((p.get("created_at") or 0.0, d))
    dirs.sort(key=lambda t: t[0], reverse=True)
    return [d for _, d in dirs]


def remove_job(redis: Redis | None, folder: Path) -> None:
    """Delete a job's folder (and its RQ record when given a connection)."""
    PARAMS.forget(folder)
    STATUS.drop(folder.name)
    shutil.rmtree(folder, ignore_errors=True)
    if redis is not None:
        job = fetch_rq_job(redis, folder.name)
        if job is not None and job.get_status(refresh=False) != JobStatus.STARTED:
            job.delete(remove_from_queue=True)
        redis.delete(cancel_key(folder.name))


def reap(storage: Path, retention_s: float, redis: Redis | None = None,
         now: float | None = None) -> list[str]:
    """Delete ended jobs older than ``retention_s`` (by status.json's finished_at), and
    leftovers (folders without params.json, a day old); returns the deleted ids."""
    now = time.time() if now is None else now
    removed: list[str] = []
    if not storage.is_dir():
        return removed
    for d in storage.iterdir():
        if not d.is_dir() or not valid_job_id(d.name):
            continue
        status = _read_json(d / STATUS_FILE)
        if status is not None and status.get("status") in ENDED:
            expired = float(status.get("finished_at") or 0.0) < now - retention_s
        elif not (d / PARAMS_FILE).is_file():
            expired = d.stat().st_mtime < now - 86400
        else:
            continue
        if expired:
            remove_job(redis, d)
            removed.append(d.name)
    return removed
