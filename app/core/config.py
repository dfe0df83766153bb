"""The service's settings: one ``Settings`` per process, read from the environment.

Every variable has the prefix ``EDIBLE_CAUSTICS_`` (``EDIBLE_CAUSTICS_STORAGE_DIR``, ...) except
the Redis URL, which is the conventional ``REDIS_URL``. Nothing is read at import time: call
``get_settings()`` (cached) or build ``Settings()`` yourself in tests.
"""

from __future__ import annotations

from functools import lru_cache
from pathlib import Path

from pydantic import AliasChoices, Field, field_validator
from pydantic_settings import BaseSettings, SettingsConfigDict

DEFAULT_REDIS_URL = "redis://127.0.0.1:6379/0"


class Settings(BaseSettings):
    model_config = SettingsConfigDict(env_prefix="EDIBLE_CAUSTICS_", extra="ignore")

    redis_url: str | None = Field(
        default=None,
        validation_alias=AliasChoices("REDIS_URL", "EDIBLE_CAUSTICS_REDIS_URL"),
        description="Redis to use; unset: `serve` starts an embedded one, others use "
        f"{DEFAULT_REDIS_URL}.",
    )
    storage_dir: Path = Field(Path("storage"), description="Job folders live in here.")
    queue_name: str = Field("designs", min_length=1)
    job_timeout_s: int = Field(2 * 3600, ge=10, description="A design is stopped after this.")
    result_ttl_s: int = Field(7 * 24 * 3600, ge=60, description="Redis keeps finished jobs.")
    failure_ttl_s: int = Field(7 * 24 * 3600, ge=60)
    max_upload_bytes: int = Field(20 * 1024 * 1024, ge=1024)
    max_image_px: int = Field(4096, ge=32, description="Longest allowed side of a target.")
    min_image_px: int = Field(32, ge=1, description="Shortest allowed side of a target.")
    kill_retries: int = Field(
        1, ge=0, le=10, description="How often a job whose worker died is re-queued (it "
        "resumes from its checkpoint) before it is marked failed.",
    )
    recent_jobs: int = Field(50, ge=1, le=1000, description="How many jobs GET /api/jobs lists.")

    @field_validator("redis_url")
    @classmethod
    def _check_redis_url(cls, v: str | None) -> str | None:
        if v in (None, ""):
            return None
        if not v.startswith(("redis://", "rediss://", "unix://")):
            raise ValueError("REDIS_URL must start with redis://, rediss:// or unix://")
        return v

    @property
    def effective_redis_url(self) -> str:
        return self.redis_url or DEFAULT_REDIS_URL


@lru_cache
def get_settings() -> Settings:
    return Settings()
