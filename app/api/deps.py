"""FastAPI dependencies: settings, the Redis connection and the RQ queue."""

from __future__ import annotations

from functools import lru_cache
from typing import Annotated

from fastapi import Depends
from redis import Redis
from rq import Queue

from app.core.config import Settings, get_settings


@lru_cache(maxsize=8)
def _redis_for(url: str) -> Redis:
    # RQ stores pickles: the connection must not decode responses.
    return Redis.from_url(url, socket_connect_timeout=3, socket_timeout=10,
                          health_check_interval=30)


SettingsDep = Annotated[Settings, Depends(get_settings)]


def get_redis(settings: SettingsDep) -> Redis:
    return _redis_for(settings.effective_redis_url)


RedisDep = Annotated[Redis, Depends(get_redis)]


def get_queue(settings: SettingsDep, redis: RedisDep) -> Queue:
    return Queue(settings.queue_name, connection=redis)


QueueDep = Annotated[Queue, Depends(get_queue)]
