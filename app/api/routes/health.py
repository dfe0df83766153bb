"""Liveness of the service: Redis, workers, queue."""

from __future__ import annotations

from datetime import datetime, timedelta, timezone

from fastapi import APIRouter, Response, status
from redis.exceptions import RedisError
from rq import Worker

from app.api.deps import QueueDep, RedisDep
from app.models import Health

router = APIRouter(prefix="/api", tags=["health"])
LIVE_HEARTBEAT_S = 120  # RQ workers beat at least every job_monitoring_interval (30 s)


@router.get("/health", response_model=Health, summary="Redis ping, live workers, queue length")
def health(redis: RedisDep, queue: QueueDep, response: Response) -> Health:
    try:
        redis.ping()
        # A SIGKILLed worker's key lingers for minutes: count only recent heartbeats.
        now = datetime.now(timezone.utc)
        workers = sum(1 for w in Worker.all(queue=queue)
                      if w.last_heartbeat is not None and w.get_state() != "suspended"
                      and now - w.last_heartbeat.replace(tzinfo=timezone.utc)
                      < timedelta(seconds=LIVE_HEARTBEAT_S))
        return Health(status="ok" if workers else "degraded", redis="ok", workers=workers,
                      queue=queue.name, queued=queue.count,
                      running=queue.started_job_registry.count)
    except (RedisError, OSError):
        response.status_code = status.HTTP_503_SERVICE_UNAVAILABLE
        return Health(status="degraded", redis="unreachable", workers=0, queue=queue.name,
                      queued=0, running=0)
