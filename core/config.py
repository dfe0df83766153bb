"""The service's settings: one ``Settings`` per process, read from the environment.

Every variable has the prefix ``EDIBLE_CAUSTICS_`` (``EDIBLE_CAUSTICS_STORAGE_DIR``, ...) except
the Redis URL, which is the conventional ``REDIS_URL``. Nothing is read at import time: call
``get_settings()`` (cached) or build ``Settings()`` yourself in tests.
"""

from __future__ import annotations

from functools import lru_cache
from pathlib import Path
from typing import Literal

from pydantic import AliasChoices, Field, field_validator, model_validator
from pydantic_settings import BaseSettings, SettingsConfigDict

DEFAULT_REDIS_URL = "redis://127.0.0.1:6379/0"
DAY_S = 24 * 3600


def parse_s3_url(url: str) -> tuple[str, str]:
    """``s3://BUCKET/PREFIX`` -> (bucket, prefix); ValueError with what is wrong."""
    if not url.startswith("s3://"):
        raise ValueError("EDIBLE_CAUSTICS_STORAGE_URL must look like s3://BUCKET/PREFIX")
    bucket, _, prefix = url[len("s3://"):].partition("/")
    if not (3 <= len(bucket) <= 63) or not all(c.isalnum() or c in "-." for c in bucket):
        raise ValueError(f"EDIBLE_CAUSTICS_STORAGE_URL: {bucket!r} is not a bucket name "
                         "(3-63 letters, digits, '-' or '.')")
    return bucket, prefix.strip("/")


class Settings(BaseSettings):
    model_config = SettingsConfigDict(env_prefix="EDIBLE_CAUSTICS_", extra="ignore")

    redis_url: str | None = Field(
        default=None,
        validation_alias=AliasChoices("REDIS_URL", "EDIBLE_CAUSTICS_REDIS_URL"),
        description="Redis to use; unset: `serve` starts an embedded one, others use "
        f"{DEFAULT_REDIS_URL}.",
    )
    storage_dir: Path = Field(Path("storage"), description="Job folders live in here "
                              "(with an S3 storage URL: only the API keys and, by default, "
                              "the workers' scratch folder).")
    storage_url: str | None = Field(
        None, description="s3://BUCKET/PREFIX: keep every job's files in S3-compatible object "
        "storage (boto3's AWS_ENDPOINT_URL, AWS_ACCESS_KEY_ID, ... configure it); unset: the "
        "storage folder.")
    scratch_dir: Path | None = Field(None, description="Where a worker designs before it "
                                     "uploads (default: <storage_dir>/.scratch).")
    downloads: Literal["stream", "redirect"] = Field(
        "stream", description="With S3: stream files through the API, or answer 307 to a "
        "presigned URL.")
    s3_public_url: str | None = Field(None, description="The S3 endpoint as browsers reach "
                                      "it, for presigned URLs (default: AWS_ENDPOINT_URL).")
    download_url_expires_s: int = Field(900, ge=10, le=7 * 24 * 3600)
    worker_heartbeat_s: int = Field(5, ge=1, le=600, description="A worker beats this often "
                                    "(busy or idle); a job whose worker stops beating for "
                                    "three beats is re-queued, and the worker stops counting "
                                    "as live.")
    storage_patience_s: float = Field(600.0, ge=0, description="How long a worker waits for "
                                      "an unreachable job storage (retrying with backoff) "
                                      "before the call fails.")
    queue_name: str = Field("designs", min_length=1)
    job_timeout_s: int = Field(2 * 3600, ge=10, description="A design is stopped after this.")
    retention_days: float = Field(7.0, gt=0, le=3650, description="Ended jobs and their files "
                                  "are deleted this long after they end (the reaper).")
    reap_interval_s: float = Field(3600.0, ge=0.2, description="How often the API's reaper "
                                   "looks for expired jobs.")
    worker_nice: int = Field(10, ge=0, le=19, description="A design worker runs at this CPU "
                             "niceness (at least), so status polls stay quick while it "
                             "designs.")
    worker_idle_class: bool = Field(True, description="A design worker runs in Linux's "
                                    "SCHED_IDLE class: it gets the CPU only when the API, "
                                    "Redis and the store do not want it (wakeups of those "
                                    "preempt it at once), where niceness only shares the CPU "
                                    "out by weight.")
    kill_retries: int = Field(
        2, ge=0, le=10, description="How often a job whose worker died is re-queued (it "
        "resumes from its checkpoint) before it is marked failed.",
    )
    max_upload_bytes: int = Field(20 * 1024 * 1024, ge=1024)
    max_image_px: int = Field(4096, ge=32, description="Longest allowed side of a target.")
    min_image_px: int = Field(32, ge=1, description="Shortest allowed side of a target.")

    # --- owners and admission ---------------------------------------------------------------
    anonymous: bool = Field(True, description="Allow submissions without an API key (each job "
                            "is then reachable with its own token only).")
    anonymous_max_active: int = Field(2, ge=0, le=1000, description="Queued + running jobs "
                                      "one anonymous client (by address) may have.")
    key_max_active: int = Field(4, ge=1, le=10000, description="Default quota of a new key.")
    max_queued: int = Field(200, ge=1, description="Global queue cap: beyond it, 503.")
    anonymous_max_queued: int = Field(
        100, ge=0, description="Queued + running anonymous jobs, all addresses together: "
        "anonymous work has this share of the queue, so the rest is always left to keys.")
    anonymous_max_seconds: float = Field(
        900.0, gt=0, description="Estimated design time (s, idle 2-core machine) open to "
        "everyone (anonymous clients, keys without large budgets); more: 422.")
    anonymous_max_stored_mb: float = Field(
        300.0, gt=0, description="Estimated stored files of one job (MB) open to everyone.")
    anonymous_max_owner_stored_mb: float = Field(
        2000.0, gt=0, description="Storage quota of one anonymous client (by address): the "
        "estimated files of its jobs still kept.")
    key_max_stored_mb: float = Field(
        50_000.0, gt=0, description="Storage quota of one API key, likewise.")
    decode_concurrency: int = Field(
        1, ge=1, le=64, description="Uploads decoded and planned at once per API process "
        "(a 4096 x 4096 RGBA picture takes about 600 MB: benchmarks/refusals.py).")
    trusted_proxies: tuple[str, ...] = Field(
        (), description="Addresses or CIDR blocks of reverse proxies whose X-Forwarded-For "
        "is believed (JSON list); empty: a client is the address that connected.")
    secret_key: str | None = Field(
        None, min_length=32, description="Signs download links and derives replayed "
        "secrets; unset: generated once into <storage_dir>/secret.key (share it between "
        "API processes).")
    metrics_key: str | None = Field(
        None, min_length=16, description="/metrics needs 'Authorization: Bearer KEY'; unset: "
        "/metrics answers only to loopback clients.")
    standard_max_ray_iterations: float = Field(
        2.5e9, gt=0, description="Compute budget (rays x iterations) open to everyone; more, "
        "and the Mitsuba renderer, need a key allowed large budgets (`keys create --large`).")
    standard_max_memory_gb: float = Field(6.0, gt=0, description="Memory estimate open to "
                                          "everyone, likewise.")
    min_free_bytes: int = Field(1 << 30, ge=0, description="Refuse new jobs (507) when the "
                                "storage folder's disk has less free space than this (local "
                                "storage), and a worker refuses a design when its scratch "
                                "disk has less.")
    retry_after_s: int = Field(10, ge=1, description="Retry-After of 429 / 503 answers.")
    idempotency_ttl_s: int = Field(DAY_S, ge=60)
    list_page_max: int = Field(100, ge=1, le=1000)
    status_cache_s: float = Field(0.5, ge=0, le=10, description="A job's status is served "
                                  "from this process's memory for this long (0: off).")

    # --- webhooks ---------------------------------------------------------------------------
    webhook_allow_private: bool = Field(
        False, description="Allow callback URLs on loopback / private addresses (off for a "
        "shared service: a callback must not reach the service's own network).")
    webhook_ports: tuple[int, ...] = Field(
        (80, 443), description="Ports a callback URL may name (JSON list; [] allows any).")
    webhook_timeout_s: float = Field(5.0, gt=0, le=60)
    webhook_backoff_s: tuple[float, ...] = Field(
        (1.0, 5.0, 30.0, 120.0, 600.0), description="Waits before each retry of a failed "
        "delivery (Standard Webhooks: exponential back-off).")

    @field_validator("redis_url")
    @classmethod
    def _check_redis_url(cls, v: str | None) -> str | None:
        if v in (None, ""):
            return None
        if not v.startswith(("redis://", "rediss://", "unix://")):
            raise ValueError("REDIS_URL must start with redis://, rediss:// or unix://")
        return v

    @field_validator("storage_url")
    @classmethod
    def _check_storage_url(cls, v: str | None) -> str | None:
        if v in (None, ""):
            return None
        parse_s3_url(v)
        return v

    @model_validator(mode="after")
    def _check_shares(self) -> Settings:
        if self.anonymous_max_queued >= self.max_queued:
            raise ValueError("EDIBLE_CAUSTICS_ANONYMOUS_MAX_QUEUED must be below "
                             "EDIBLE_CAUSTICS_MAX_QUEUED, so that keys always find room")
        return self

    @property
    def effective_scratch_dir(self) -> Path:
        return self.scratch_dir or self.storage_dir / ".scratch"

    @property
    def effective_redis_url(self) -> str:
        return self.redis_url or DEFAULT_REDIS_URL

    @property
    def retention_s(self) -> float:
        return self.retention_days * DAY_S

    @property
    def redis_ttl_s(self) -> int:
        """How long Redis keeps an ended job: as long as its folder."""
        return int(self.retention_s) + 3600


@lru_cache
def get_settings() -> Settings:
    return Settings()
