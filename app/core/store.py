"""A job as the API sees it: its folder under storage/ plus its RQ job in Redis.

Redis holds the live state (queue position, progress in ``job.meta``); the folder holds the
inputs, the files and ``status.json`` that the worker writes when it ends. A job is known
when its folder exists, so finished jobs stay listed after Redis has expired them.
"""

from __future__ import annotations

import json
import re
import time
from pathlib import Path
from typing import Any

from redis import Redis
from rq import Queue
from rq.exceptions import NoSuchJobError
from rq.job import Job, JobStatus

from worker.jobs import PARAMS_FILE, STATUS_FILE, WORKER_DIED, cancel_key, write_json_atomic

_JOB_ID = re.compile(r"^[0-9a-f]{8}-[0-9a-f]{4}-4[0-9a-f]{3}-[89ab][0-9a-f]{3}-[0-9a-f]{12}$")

# Files a client may download, with their media types. Nothing else leaves a job folder.
FILES: dict[str, str] = {
    "preview.png": "image/png",
    "caustic.png": "image/png",
    "target.png": "image/png",
    "heightmap.png": "image/png",
    "loss.png": "image/png",
    "jelly.stl": "model/stl",
    "mold.stl": "model/stl",
    "heightmap.npy": "application/octet-stream",
    "loss.csv": "text/csv",
    "result.json": "application/json",
    "recipe.md": "text/markdown",
}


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
        return json.loads(path.read_text())
    except (OSError, ValueError):
        return None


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


def describe(redis: Redis, queue: Queue, folder: Path, links: dict[str, Any]) -> dict[str, Any]:
    """Everything GET /api/jobs/{id} answers, as a dict for ``JobInfo``."""
    job_id = folder.name
    status_file = _read_json(folder / STATUS_FILE)
    params = _read_json(folder / PARAMS_FILE) or {}
    job = fetch_rq_job(redis, job_id)
    rq_status = job.get_status(refresh=False) if job is not None else None
    meta: dict[str, Any] = dict(job.meta) if job is not None else {}

    if rq_status == JobStatus.STARTED:
        # A job whose worker died without a word: RQ's own abandoned-job handling re-queues
        # it (retries left) or fails it once its execution's heartbeat has expired.
        queue.started_job_registry.cleanup()
        job = fetch_rq_job(redis, job_id)
        rq_status = job.get_status(refresh=False) if job is not None else None
        meta = dict(job.meta) if job is not None else {}

    info: dict[str, Any] = {"id": job_id, "params": params.get("params"),
                            "created_at": params.get("created_at"), "links": links}
    if rq_status in (JobStatus.QUEUED, JobStatus.SCHEDULED, JobStatus.DEFERRED):
        state = "queued"
        info["position"] = queue.get_job_position(job_id)
    elif rq_status == JobStatus.STARTED:
        state = "running"
    elif rq_status in (JobStatus.CANCELED, JobStatus.STOPPED):
        state = "cancelled"
    elif rq_status == JobStatus.FAILED:
        state = "failed"
        info["error"] = _failure_reason(job)
    elif rq_status == JobStatus.FINISHED:
        state = "cancelled" if meta.get("state") == "cancelled" else "succeeded"
    elif status_file is not None:
        state = status_file.get("status", "failed")
        info["error"] = status_file.get("error")
    else:
        state = "failed"
        info["error"] = "The job's record was lost (Redis was reset); submit it again"
    if status_file is not None and state in ("succeeded", "failed", "cancelled"):
        # The worker's own account wins once the job has ended.
        state = status_file.get("status", state)
        info["error"] = status_file.get("error") or info.get("error")
        info["finished_at"] = status_file.get("finished_at")
    if state != "failed":
        info["error"] = None

    info["status"] = state
    for key in ("stage", "iteration", "iterations", "loss", "elapsed_s", "eta_s", "attempt",
                "notice"):
        if meta.get(key) is not None:
            info[key] = meta[key]
    if state == "succeeded":
        info["percent"] = 100.0
        info["eta_s"] = 0.0
    elif state == "running":
        info["percent"] = float(meta.get("percent") or 0.0)
        info["cancel_requested"] = bool(redis.exists(cancel_key(job_id)))
    else:
        info["percent"] = float(meta.get("percent") or 0.0)
    return info


def existing_files(folder: Path) -> list[str]:
    return [name for name in FILES if (folder / name).is_file()]


def record_cancelled(folder: Path) -> None:
    """status.json for a job cancelled before any worker touched it."""
    write_json_atomic(folder / STATUS_FILE, {"status": "cancelled", "error": None,
                                             "finished_at": time.time()})


def recent_job_dirs(storage: Path, limit: int) -> list[Path]:
    """Job folders, newest first."""
    if not storage.is_dir():
        return []
    dirs = [d for d in storage.iterdir() if valid_job_id(d.name) and (d / PARAMS_FILE).is_file()]
    dirs.sort(key=lambda d: (d / PARAMS_FILE).stat().st_mtime, reverse=True)
    return dirs[:limit]
