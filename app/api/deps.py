"""FastAPI dependencies: settings, the Redis connection, the RQ queue, the job storage and
the caller."""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache
from typing import Annotated

from fastapi import Depends, Query, Request
from fastapi.security import HTTPAuthorizationCredentials, HTTPBearer
from redis import Redis
from rq import Queue

from app.core.config import Settings, get_settings
from app.core.keys import KEYRING, ApiKey
from app.core.storage import JobStorage, storage_for


@lru_cache(maxsize=8)
def _redis_for(url: str) -> Redis:
    # RQ stores pickles: the connection must not decode responses. Short timeouts: during
    # an outage a request answers 503 in seconds rather than hanging.
    return Redis.from_url(url, socket_connect_timeout=2, socket_timeout=5,
                          health_check_interval=30, max_connections=64)


SettingsDep = Annotated[Settings, Depends(get_settings)]


# The dependencies below are async (they never block): FastAPI runs a sync dependency in its
# thread pool, and a status poll would hop threads once per dependency.
async def get_redis(settings: SettingsDep) -> Redis:
    return _redis_for(settings.effective_redis_url)


RedisDep = Annotated[Redis, Depends(get_redis)]


async def get_queue(settings: SettingsDep, redis: RedisDep) -> Queue:
    return Queue(settings.queue_name, connection=redis)


QueueDep = Annotated[Queue, Depends(get_queue)]


async def get_storage(settings: SettingsDep) -> JobStorage:
    return storage_for(settings)


StorageDep = Annotated[JobStorage, Depends(get_storage)]

_bearer = HTTPBearer(auto_error=False, description="An API key (`edible-caustics keys "
                     "create NAME`) or a job's token")


@dataclass(frozen=True)
class Caller:
    """Who is asking: an API key, or whatever secret came (a job token, maybe), or nobody."""

    key: ApiKey | None
    secret: str | None  # the bearer / ?token= value, as sent
    address: str

    @property
    def owner(self) -> str:
        """The owner a new job gets: the key, or the anonymous client's address."""
        return f"key:{self.key.name}" if self.key else f"anon:{self.address}"


async def get_caller(
    request: Request, settings: SettingsDep,
    bearer: Annotated[HTTPAuthorizationCredentials | None, Depends(_bearer)],
    token: Annotated[str | None, Query(description="A job's token or an API key, for links "
                                       "and images that cannot send a header",
                                       max_length=200)] = None,
) -> Caller:
    secret = bearer.credentials if bearer is not None else token
    key = KEYRING.lookup(settings.storage_dir, secret) if secret else None
    address = request.client.host if request.client else "unknown"
    return Caller(key, secret or None, address)


CallerDep = Annotated[Caller, Depends(get_caller)]
