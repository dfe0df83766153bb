"""Response models of the API, errors included (every status a route can answer is
declared with one of these, so the OpenAPI tells the truth)."""

from __future__ import annotations

from typing import Any, Literal

from pydantic import BaseModel, Field

JobState = Literal["queued", "running", "succeeded", "failed", "cancelled"]


class Problem(BaseModel):
    """Every error but 422: one fixed line."""

    detail: str


class FieldError(BaseModel):
    loc: list[str | int]
    msg: str
    type: str
    input: Any | None = None


class Invalid(BaseModel):
    """422, FastAPI's own shape: one entry per wrong field."""

    detail: list[FieldError]


def errors(*codes: int) -> dict[int | str, dict[str, Any]]:
    """The ``responses=`` of a route: each code with its model and what it means."""
    words = {
        401: "An API key is needed (anonymous use is off, or listing jobs without one)",
        403: "Cross-site request, or a budget this key is not allowed",
        404: "No such job, or not yours (a missing or wrong key or token)",
        409: "A request with this Idempotency-Key is still being handled",
        413: "The request body is larger than the upload limit",
        422: "Invalid input; `detail` lists what is wrong with each field",
        429: "Too many queued or running jobs for this owner; see Retry-After",
        503: "Redis is unreachable or the queue is full; see Retry-After",
        507: "The service's disk is nearly full",
    }
    return {c: {"model": Invalid if c == 422 else Problem, "description": words[c]}
            for c in codes}


class JobLinks(BaseModel):
    self: str
    preview: str
    cancel: str
    files: dict[str, str] = Field(default_factory=dict, description="name -> URL of files "
                                  "that exist now: links signed for that file, good for "
                                  "minutes without a header (ask the status again for new)")


class JobCreated(BaseModel):
    id: str
    status: JobState
    token: str = Field(description="The job's secret: it reaches this job's routes as "
                       "`Authorization: Bearer TOKEN` (never in a URL). Shown once; keep it.")
    webhook_secret: str | None = Field(None, description="`whsec_...`: verifies the "
                                       "callback's Standard Webhooks signature; shown once")
    links: JobLinks


class RanOn(BaseModel):
    """Where a design ran, without host names (they are the operator's, not the client's)."""

    queue: str | None = Field(None, description="The queue it took the job from")
    worker: str | None = Field(None, description="The RQ worker's name")
    variant: str | None = Field(None, description="Mitsuba variant (llvm_ad_rgb: CPU, "
                                "cuda_ad_rgb: NVIDIA GPU); known once the engine started")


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
    final_files: list[str] = Field(default_factory=list, description="Files written for "
                                   "good: jelly.stl, mold.stl, the print files and recipe.md "
                                   "once the export has ended, while the checks go on; every "
                                   "file once the job has succeeded. Still listed, and good, "
                                   "when a later check fails")
    figures: dict[str, Any] | None = Field(None, description="result.json's blocks known so "
                                           "far (engine, print, fidelity, printed, dessert, "
                                           "tolerance), while the design runs")
    cancel_requested: bool = False
    error: str | None = Field(None, description="One line, only when failed")
    notice: str | None = None
    ran_on: RanOn | None = Field(None, description="Where the design runs or ran")
    callback_url: str | None = None
    params: dict | None = None
    links: JobLinks


class JobList(BaseModel):
    jobs: list[JobInfo]
    total: int
    next: str | None = Field(None, description="The next page, if any")


class Health(BaseModel):
    status: Literal["ok", "degraded"]
    redis: Literal["ok", "unreachable"]
    storage: Literal["ok", "unreachable"] = "ok"
    workers: int
    queue: str
    queued: int
    running: int
