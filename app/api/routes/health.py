"""Liveness of the service: Redis, the job storage, live workers, the queue.

A worker counts while its last heartbeat is recent: RQ's workers (``worker.service``) beat
every ``EDIBLE_CAUSTICS_WORKER_HEARTBEAT_S`` whether busy or idle and write that interval
into their hash (``beat_s``), so a worker counts for three of its own beats and a few
seconds more after its last one. An idle live worker therefore counts, and a SIGKILLed one
stops counting within about 20 s (its Redis key itself lingers for a minute or more).
"""

from __future__ import annotations

from datetime import datetime, timezone

from fastapi import APIRouter, Response, status
from redis.exceptions import RedisError
from rq import Worker

from app.api.deps import QueueDep, RedisDep, SettingsDep, StorageDep
from app.models import Health
from core.storage import StorageUnavailable

router = APIRouter(prefix="/api", tags=["health"])
BEATS = 3  # missed beats before a worker stops counting (as before its job is re-queued)
SLACK_S = 5.0


def live_workers(redis, queue, default_beat_s: float) -> int:
    """Workers of ``queue`` whose last heartbeat is within three of their beats (+ slack)."""
    now = datetime.now(timezone.utc)
    workers = [w for w in Worker.all(queue=queue) if w.last_heartbeat is not None]
    if not workers:
        return 0
    with redis.pipeline() as pipe:
        for w in workers:
            pipe.hget(w.key, "beat_s")
        beats = pipe.execute()
    count = 0
    for w, beat in zip(workers, beats):
        try:
            beat_s = float(beat) if beat else default_beat_s
        except ValueError:
            beat_s = default_beat_s
        age = (now - w.last_heartbeat.replace(tzinfo=timezone.utc)).total_seconds()
        if age < BEATS * beat_s + SLACK_S and w.get_state() != "suspended":
            count += 1
    return count


@router.get("/health", response_model=Health,
            summary="Redis ping, job storage, live workers, queue length",
            description="503 while Redis or the job storage is unreachable (each named "
            "`unreachable`); `degraded` with 200 while no worker is live.")
def health(redis: RedisDep, queue: QueueDep, storage: StorageDep, settings: SettingsDep,
           response: Response) -> Health:
    try:
        storage.ping()
        store_state = "ok"
    except (StorageUnavailable, OSError):
        store_state = "unreachable"
    try:
        redis.ping()
        workers = live_workers(redis, queue, settings.worker_heartbeat_s)
        redis_state, queued, running = "ok", queue.count, queue.started_job_registry.count
    except (RedisError, OSError):
        redis_state, workers, queued, running = "unreachable", 0, 0, 0
    ok = redis_state == "ok" and store_state == "ok"
    if not ok:
        response.status_code = status.HTTP_503_SERVICE_UNAVAILABLE
        response.headers["Retry-After"] = "5"
    return Health(status="ok" if ok and workers else "degraded", redis=redis_state,
                  storage=store_state, workers=workers, queue=queue.name, queued=queued,
                  running=running)
