"""FastAPI dependencies: settings, the Redis connection, the RQ queue, the job storage and
the caller."""

from __future__ import annotations

import ipaddress
from dataclasses import dataclass
from functools import lru_cache
from typing import Annotated

from fastapi import Depends, Request
from fastapi.security import HTTPAuthorizationCredentials, HTTPBearer
from redis import Redis
from rq import Queue

from core.config import Settings, get_settings
from core.keys import KEYRING, ApiKey
from core.storage import JobStorage, storage_for


@lru_cache(maxsize=8)
def _redis_for(url: str) -> Redis:
    # RQ stores pickles: the connection must not decode responses. Short timeouts: during
    # an outage a request answers 503 in seconds rather than hanging.
    return Redis.from_url(url, socket_connect_timeout=2, socket_timeout=5,
                          health_check_interval=30, max_connections=64)


# The dependencies below are async (they never block): FastAPI runs a sync dependency in its
# thread pool, and a status poll would hop threads once per dependency.
async def current_settings(request: Request) -> Settings:
    """``get_settings()``, or the app's override of it (``app.dependency_overrides``, as the
    maintenance thread reads it), in the event loop."""
    return request.app.dependency_overrides.get(get_settings, get_settings)()


SettingsDep = Annotated[Settings, Depends(current_settings)]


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
    """Who is asking: an API key, or whatever secret came (a job token, maybe), or nobody.
    Secrets come in the Authorization header only, never in a URL."""

    key: ApiKey | None
    secret: str | None  # the bearer value, as sent
    address: str

    @property
    def owner(self) -> str:
        """The owner a new job gets: the key's id, or the anonymous client's address."""
        return self.key.owner if self.key else f"anon:{self.address}"


@lru_cache(maxsize=16)
def _networks(trusted: tuple[str, ...]) -> tuple[ipaddress.IPv4Network | ipaddress.IPv6Network,
                                                  ...]:
    return tuple(ipaddress.ip_network(t, strict=False) for t in trusted)


def _trusted(address: str, nets: tuple) -> bool:
    try:
        ip = ipaddress.ip_address(address)
    except ValueError:
        return False
    return any(ip in n for n in nets)


def client_address(request: Request, trusted_proxies: tuple[str, ...]) -> str:
    """The client's address: the peer's, or, when the peer is a trusted proxy, the last
    address in X-Forwarded-For that is not itself a trusted proxy (the one the first trusted
    proxy saw). Anything a client writes in the header before that is ignored."""
    peer = request.client.host if request.client else "unknown"
    nets = _networks(tuple(trusted_proxies))
    if not nets or not _trusted(peer, nets):
        return peer
    hops = [h.strip() for h in ",".join(request.headers.getlist("x-forwarded-for")).split(",")
            if h.strip()]
    for hop in reversed(hops):
        if not _trusted(hop, nets):
            try:
                return str(ipaddress.ip_address(hop))
            except ValueError:
                return peer  # a malformed hop: the proxy's own address, one shared quota
    return peer


async def get_caller(
    request: Request, settings: SettingsDep,
    bearer: Annotated[HTTPAuthorizationCredentials | None, Depends(_bearer)],
) -> Caller:
    secret = bearer.credentials if bearer is not None else None
    key = KEYRING.lookup(settings.storage_dir, secret) if secret else None
    return Caller(key, secret or None, client_address(request, settings.trusted_proxies))


CallerDep = Annotated[Caller, Depends(get_caller)]
