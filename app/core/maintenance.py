"""The API's background chores, in one daemon thread per process: the owners' job index
built once per Redis (``store.build_owner_index``), RQ's started-job registry clean-up (a job
whose worker died without a word is re-queued or failed; done here every few seconds rather
than on every status poll) and the reaper (ended jobs older than the retention period are
deleted with their files)."""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable

from app.core import store
from core.config import Settings
from core.storage import storage_for

log = logging.getLogger("edible_caustics.maintenance")
CLEANUP_EVERY_S = 2.0  # RQ's abandoned-job clean-up: one ZRANGEBYSCORE when none is


class Maintenance(threading.Thread):
    def __init__(self, settings: Callable[[], Settings]) -> None:
        super().__init__(name="maintenance", daemon=True)
        self.settings = settings
        self.stopping = threading.Event()

    def run(self) -> None:
        from redis.exceptions import RedisError
        from rq import Queue

        from app.api.deps import _redis_for

        last_cleanup = last_reap = float("-inf")
        indexed = False
        while True:
            s = self.settings()
            redis = _redis_for(s.effective_redis_url)
            now = time.monotonic()
            if not indexed:
                try:
                    n = store.build_owner_index(redis, storage_for(s))
                    indexed = True
                    if n:
                        log.info("indexed %d stored job(s) under their owners", n)
                except RedisError as exc:
                    log.debug("owner index not built yet: %s", exc)
                except Exception as exc:  # noqa: BLE001 - disk or S3 trouble: next round
                    log.warning("owner index: %s", exc)
            if now - last_cleanup >= CLEANUP_EVERY_S:
                last_cleanup = now
                try:
                    Queue(s.queue_name, connection=redis).started_job_registry.cleanup()
                except RedisError as exc:
                    log.debug("registry clean-up skipped: %s", exc)
            if now - last_reap >= s.reap_interval_s:
                last_reap = now
                storage = storage_for(s)
                try:
                    gone = store.reap(storage, s.retention_s, redis)
                except RedisError:
                    gone = store.reap(storage, s.retention_s, None)
                except Exception as exc:  # noqa: BLE001 - disk or S3 trouble: next round
                    log.warning("reaper: %s", exc)
                    gone = []
                if gone:
                    log.info("reaper deleted %d expired job(s)", len(gone))
            if self.stopping.wait(min(1.0, s.reap_interval_s)):
                return

    def stop(self) -> None:
        self.stopping.set()
