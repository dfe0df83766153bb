"""Prometheus metrics for ``GET /metrics``.

Counted in this API process: submissions accepted and refused (by reason). Read from Redis
at each scrape, so they hold across every API process and worker: queue depth, running jobs,
live workers, jobs ended by state and the durations of successful designs (a histogram the
workers fill in, ``core.contract.record_end``).
"""

from __future__ import annotations

from collections.abc import Iterator
from typing import Any

from prometheus_client import CollectorRegistry, Counter
from prometheus_client.core import CounterMetricFamily, GaugeMetricFamily, HistogramMetricFamily
from prometheus_client.registry import Collector

from core.contract import DURATION_BUCKETS_S, METRICS_KEY

REGISTRY = CollectorRegistry(auto_describe=True)
SUBMITTED = Counter("edible_caustics_jobs_submitted", "Design jobs accepted by this API "
                    "process", registry=REGISTRY)
REFUSED = Counter("edible_caustics_requests_refused", "Submissions refused (or replayed), by "
                  "reason", ["reason"], registry=REGISTRY)


class RedisCollector(Collector):
    def __init__(self) -> None:
        self.source: Any = None  # (redis, queue), set by the app at start-up

    def collect(self) -> Iterator[Any]:
        if self.source is None:
            return
        from redis.exceptions import RedisError

        redis, queue = self.source()
        up = GaugeMetricFamily("edible_caustics_redis_up", "1 when Redis answered this scrape")
        try:
            depth = queue.count
            running = queue.started_job_registry.count
            failed = queue.failed_job_registry.count
            raw = redis.hgetall(METRICS_KEY)
        except RedisError:
            up.add_metric([], 0)
            yield up
            return
        up.add_metric([], 1)
        yield up
        yield GaugeMetricFamily("edible_caustics_queue_depth", "Jobs waiting in the queue",
                                value=depth)
        yield GaugeMetricFamily("edible_caustics_jobs_running", "Jobs being designed",
                                value=running)
        yield GaugeMetricFamily("edible_caustics_failed_registry", "Jobs in RQ's failed "
                                "registry", value=failed)
        m = {k.decode(): float(v) for k, v in raw.items()}
        ended = CounterMetricFamily("edible_caustics_jobs_ended", "Jobs ended, by state",
                                    labels=["state"])
        for state in ("succeeded", "failed", "cancelled"):
            ended.add_metric([state], m.get(f"ended:{state}", 0.0))
        yield ended
        buckets = [(str(b), m.get(f"duration_le:{b}", 0.0)) for b in DURATION_BUCKETS_S]
        buckets.append(("+Inf", m.get("duration_count", 0.0)))
        yield HistogramMetricFamily("edible_caustics_job_duration_seconds", "Wall time of "
                                    "successful designs", buckets=buckets,
                                    sum_value=m.get("duration_sum", 0.0))


COLLECTOR = RedisCollector()
REGISTRY.register(COLLECTOR)
