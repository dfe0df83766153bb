"""Response models of the API."""

from __future__ import annotations

from typing import Literal

from pydantic import BaseModel, Field

JobState = Literal["queued", "running", "succeeded", "failed", "cancelled"]


class JobLinks(BaseModel):
    self: str
    preview: str
    cancel: str
    files: dict[str, str] = Field(default_factory=dict, description="name -> URL of files "
                                  "that exist now")


class JobCreated(BaseModel):
    id: str
    status: JobState
    links: JobLinks


class JobInfo(BaseModel):
    id: str
    status: JobState
    created_at: float | None = None
    finished_at: float | None = None
    position: int | None = Field(None, description="0 = next in the queue; only when queued")
    percent: float = 0.0
    stage: str | None = None
    iteration: int | None = None
    iterations: int | None = None
    loss: float | None = None
    elapsed_s: float | None = None
    eta_s: float | None = None
    attempt: int | None = None
    cancel_requested: bool = False
    error: str | None = Field(None, description="One line, only when failed")
    notice: str | None = None
    params: dict | None = None
    links: JobLinks


class JobList(BaseModel):
    jobs: list[JobInfo]


class Health(BaseModel):
    status: Literal["ok", "degraded"]
    redis: Literal["ok", "unreachable"]
    workers: int
    queue: str
    queued: int
    running: int
