"""The job contract between the API and the workers: what a job's files in the job storage
are called, the Redis keys both sides use beside RQ's own, and the bookkeeping when a job
ends.

The API stores ``upload.<ext>``, ``params.json`` and (with a callback) ``webhook.json``
under the job's id and enqueues ``"worker.jobs.run_design"`` by name with the id; the
worker writes ``status.json`` when the job ends. A cancel is a Redis key the running design
watches (``cancel_key``); an owner's queued and running jobs are a Redis set
(``active_key``, the API's quota); the workers count ended jobs and their durations in one
Redis hash (``METRICS_KEY``) that ``/metrics`` reads. ``record_end`` is what either side
does when a job ends: a worker when its design ends, the API when it cancels a job no
worker took yet.

Light at import time (the API and the worker's forking parent both import it).
"""

from __future__ import annotations

import json
import logging
import time
from pathlib import Path
from typing import Any

from core.webhooks import schedule

log = logging.getLogger(__name__)

PARAMS_FILE = "params.json"
STATUS_FILE = "status.json"
WEBHOOK_FILE = "webhook.json"
UPLOAD_PREFIX = "upload"
CANCEL_KEY = "edible-caustics:cancel:{}"
ACTIVE_KEY = "edible-caustics:active:{}"
METRICS_KEY = "edible-caustics:metrics"
CANCEL_TTL_S = 7 * 24 * 3600
# Job durations are counted in these buckets (seconds) for /metrics.
DURATION_BUCKETS_S = (10, 30, 60, 120, 300, 600, 1800, 3600, 7200)

# What a stopped worker looks like to a user (RQ's own message names waitpid and signals).
WORKER_DIED = (
    "The worker running this design stopped unexpectedly (killed or out of memory) on every "
    "attempt the service allows; submit it again, or use a smaller preset"
)


def cancel_key(job_id: str) -> str:
    """Redis key whose presence asks the running design ``job_id`` to stop."""
    return CANCEL_KEY.format(job_id)


def active_key(owner: str) -> str:
    """Redis set of an owner's queued and running job ids (the API's quota)."""
    return ACTIVE_KEY.format(owner)


def write_json_atomic(path: Path, data: dict[str, Any]) -> None:
    """Write ``data`` as JSON to ``path`` through a temporary file and a rename."""
    from worker.engine.files import atomic_write

    atomic_write(path, json.dumps(data, indent=1))


def upload_name(names: set[str]) -> str | None:
    """The uploaded target image among a job's file names."""
    found = sorted(n for n in names if n.startswith(f"{UPLOAD_PREFIX}."))
    return found[0] if found else None


def record_end(conn: Any, storage: Any, job_id: str, stored: dict[str, Any], state: str,
               error: str | None, seconds: float | None) -> None:
    """Best-effort bookkeeping when a job ends: the owner's quota, the metrics, the webhook."""
    from redis.exceptions import RedisError

    try:
        pipe = conn.pipeline()
        if stored.get("owner"):
            pipe.srem(active_key(stored["owner"]), job_id)
        pipe.hincrby(METRICS_KEY, f"ended:{state}", 1)
        if seconds is not None and state == "succeeded":
            pipe.hincrbyfloat(METRICS_KEY, "duration_sum", seconds)
            pipe.hincrby(METRICS_KEY, "duration_count", 1)
            for b in DURATION_BUCKETS_S:
                if seconds <= b:
                    pipe.hincrby(METRICS_KEY, f"duration_le:{b}", 1)
        pipe.execute()
    except RedisError as exc:
        log.warning("job %s: could not record its end in Redis: %s", job_id, exc)
    try:
        hook = storage.get_json(job_id, WEBHOOK_FILE)
    except Exception as exc:  # noqa: BLE001 - storage down: no notice rather than no end
        log.warning("job %s: webhook settings unreadable: %s", job_id, exc)
        hook = None
    if hook:
        event = {"type": f"job.{state}", "timestamp": time.strftime(
            "%Y-%m-%dT%H:%M:%SZ", time.gmtime()), "data": {
            "id": job_id, "status": state, "error": error,
            "links": {"self": f"/api/jobs/{job_id}"}}}
        for wait in (0.0, 1.0, 2.0, 4.0):  # a Redis blip must not lose the only notice
            time.sleep(wait)
            try:
                schedule(conn, hook["url"], hook["secret"], event)
                break
            except RedisError as exc:
                log.warning("job %s: webhook not queued yet: %s", job_id, exc)
