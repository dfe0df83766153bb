"""Prometheus metrics: queue depth, running jobs, durations, failures. Not for clients:
with ``EDIBLE_CAUSTICS_METRICS_KEY`` set a scraper sends it as a bearer; unset, only a
client on this machine's loopback is answered. Everyone else gets 404."""

from __future__ import annotations

import hmac
import ipaddress

from fastapi import APIRouter, HTTPException, Request, Response
from prometheus_client import CONTENT_TYPE_LATEST, generate_latest

from app.api.deps import QueueDep, RedisDep, SettingsDep
from app.core.metrics import COLLECTOR, REGISTRY

router = APIRouter(tags=["health"])


def _allowed(request: Request, key: str | None) -> bool:
    if key:
        auth = request.headers.get("authorization", "")
        scheme, _, sent = auth.partition(" ")
        return scheme.lower() == "bearer" and hmac.compare_digest(sent.strip().encode(),
                                                                  key.encode())
    host = request.client.host if request.client else ""
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return host == "testclient"  # Starlette's TestClient: in-process, no address


@router.get("/metrics", response_class=Response, summary="Prometheus metrics",
            responses={200: {"content": {"text/plain": {}}}, 404: {}})
def metrics(request: Request, settings: SettingsDep, redis: RedisDep,
            queue: QueueDep) -> Response:
    if not _allowed(request, settings.metrics_key):
        raise HTTPException(404, "Not Found")
    COLLECTOR.source = lambda: (redis, queue)
    return Response(generate_latest(REGISTRY), media_type=CONTENT_TYPE_LATEST)
