"""Design jobs: submit, watch, download, cancel, delete. Every job belongs to an owner (an
API key, or for the page without a key the job's own token); a job route answers 404 to
anyone else, as it does for a job that does not exist."""

from __future__ import annotations

import hashlib
import hmac
import json
import secrets
import time
import uuid
from pathlib import Path
from typing import Annotated, Any

from fastapi import APIRouter, HTTPException, Query, Request, Response, status
from fastapi.exceptions import RequestValidationError
from fastapi.responses import FileResponse, JSONResponse, RedirectResponse, StreamingResponse
from rq import Retry
from rq.command import send_stop_job_command
from rq.job import Job, JobStatus
from starlette.concurrency import run_in_threadpool
from starlette.datastructures import UploadFile
from starlette.formparsers import FormParser, MultiPartException, MultiPartParser

from app.api.deps import CallerDep, QueueDep, RedisDep, SettingsDep, StorageDep
from app.core import store
from app.core.config import Settings
from app.core.form import SPECS, build_params, error
from app.core.keys import digest
from app.core.metrics import REFUSED, SUBMITTED
from app.core.storage import JobStorage, Stored
from app.models import JobCreated, JobInfo, JobLinks, JobList, errors
from worker.engine.images import TargetImageError, load_target
from worker.jobs import (
    CANCEL_TTL_S,
    PARAMS_FILE,
    UPLOAD_PREFIX,
    WEBHOOK_FILE,
    active_key,
    cancel_key,
    record_end,
)

router = APIRouter(prefix="/api/jobs", tags=["jobs"])

NOT_FOUND = "Job not found"
FORM_OVERHEAD = 64 * 1024  # the form's text fields and multipart framing, beyond the image
IDEM_KEY = "edible-caustics:idem:{}"
POLL_AFTER_S = 2
LIVE = {b"queued", b"started", b"scheduled", b"deferred"}


def _links(job_id: str, storage: JobStorage | None = None) -> JobLinks:
    base = f"/api/jobs/{job_id}"
    files = ({n: f"{base}/files/{n}" for n in store.existing_files(storage, job_id)}
             if storage is not None else {})
    return JobLinks(self=base, preview=f"{base}/preview.png", cancel=f"{base}/cancel",
                    files=files)


def _refuse(code: int, reason: str, detail: str, retry_after: int | None = None
            ) -> HTTPException:
    REFUSED.labels(reason).inc()
    headers = {"Retry-After": str(retry_after)} if retry_after else None
    return HTTPException(code, detail, headers=headers)


def _owned(storage: JobStorage, caller: Any, job_id: str) -> str:
    """The job's id if the job exists and the caller may see it; else 404 (the same answer
    for both, so ids cannot be probed)."""
    if not store.job_exists(storage, job_id):
        raise HTTPException(status.HTTP_404_NOT_FOUND, NOT_FOUND)
    p = store.stored(storage, job_id)
    if caller.key is not None and p.get("owner") == f"key:{caller.key.name}":
        return job_id
    if caller.secret and hmac.compare_digest(digest(caller.secret), p.get("token_sha256", "")):
        return job_id
    raise HTTPException(status.HTTP_404_NOT_FOUND, NOT_FOUND)


def _accepts_gzip(request: Request) -> bool:
    for part in request.headers.get("accept-encoding", "").split(","):
        token, _, rest = part.strip().partition(";")
        if token.strip().lower() in ("gzip", "*"):
            q = rest.strip().lower()
            return not (q.startswith("q=") and q[2:].strip("0. ") == "")
    return False


def _send(request: Request, obj: Stored, media_type: str, filename: str | None
          ) -> Response:
    """A stored file as the answer: as stored (gzip) when the client accepts gzip, else
    gunzipped on the fly; a plain local file through FileResponse (ranges)."""
    headers = {"Cache-Control": "no-store"}
    if filename:
        headers["Content-Disposition"] = f'attachment; filename="{filename}"'
    if obj.path is not None and not obj.gzip:
        return FileResponse(obj.path, media_type=media_type, headers=headers)
    if obj.gzip:
        headers["Vary"] = "Accept-Encoding"
        if not _accepts_gzip(request):
            return StreamingResponse(obj.plain_chunks(), media_type=media_type,
                                     headers=headers)
        headers["Content-Encoding"] = "gzip"
    headers["Content-Length"] = str(obj.size)
    return StreamingResponse(obj.chunks(), media_type=media_type, headers=headers)


# --- reading the upload: the body limit holds while it streams in, all in memory -----------
class _TooLarge(Exception):
    pass


class _MemoryMultiPartParser(MultiPartParser):
    spool_max_size = 1 << 40  # never spill to a temporary file: the body limit bounds it


async def _read_form(request: Request, limit: int) -> tuple[dict[str, str], UploadFile | None,
                                                              str]:
    """(text fields, the image, a fingerprint of both); 413 as soon as the body passes
    ``limit`` bytes, before it is read any further. Nothing touches the disk."""
    length = request.headers.get("content-length", "")
    if length.isdigit() and int(length) > limit:
        raise _refuse(413, "too_large", f"The request is larger than the "
                      f"{limit / (1024 * 1024):.3g} MB upload limit")

    async def stream():
        size = 0
        async for chunk in request.stream():
            size += len(chunk)
            if size > limit:
                raise _TooLarge
            yield chunk

    ctype = request.headers.get("content-type", "")
    if ctype.startswith("multipart/form-data"):
        parser: Any = _MemoryMultiPartParser(request.headers, stream(), max_files=1,
                                             max_fields=64, max_part_size=FORM_OVERHEAD)
    else:  # url-encoded or nothing: no image, which the caller is told below
        parser = FormParser(request.headers, stream())
    try:
        form = await parser.parse()
    except _TooLarge:
        raise _refuse(413, "too_large", f"The request is larger than the "
                      f"{limit / (1024 * 1024):.3g} MB upload limit") from None
    except MultiPartException as exc:
        raise RequestValidationError([error("image", f"the form is malformed: {exc}")]
                                     ) from None
    fields: dict[str, str] = {}
    image = None
    for name, value in form.multi_items():
        if isinstance(value, UploadFile):
            if name != "image":
                raise RequestValidationError([error(name, f"{name}: only 'image' is a file")])
            image = value
        elif name == "image":
            raise RequestValidationError([error("image", "image: must be a file")])
        else:
            fields[name] = value
    hasher = hashlib.sha256(json.dumps(sorted(fields.items())).encode())
    if image is not None:  # in memory (see the parser above)
        hasher.update(await image.read())
        await image.seek(0)
    return fields, image, hasher.hexdigest()


def _form_schema() -> dict[str, Any]:
    """The request body in the OpenAPI: the image plus every field of DesignParams."""
    props: dict[str, Any] = {
        "image": {"type": "string", "format": "binary",
                  "description": "Target picture (PNG, JPEG, ...); may be left out when "
                  "`tag` is given (the code is then the whole picture)"},
        "callback_url": {"type": "string", "maxLength": 2000, "description": "POSTed a "
                         "signed event (Standard Webhooks) when the job ends"},
    }
    props.update({name: spec.json_schema() for name, spec in SPECS.items()})
    return {"requestBody": {"required": True, "content": {"multipart/form-data": {
        "schema": {"type": "object", "properties": props}}}},
        "parameters": [{"name": "Idempotency-Key", "in": "header", "required": False,
                        "schema": {"type": "string", "maxLength": 200},
                        "description": "Replays the first answer to a request with this key "
                        "for 24 h"}]}


# The job's routes, reached from the id a submission returns (OpenAPI links).
_JOB_LINKS = {op: {"operationId": op, "parameters": {"job_id": "$response.body#/id"}}
              for op in ("get_job", "get_preview", "cancel_job", "delete_job")}
_JOB_LINKS["get_file"] = {"operationId": "get_file", "parameters": {
    "job_id": "$response.body#/id", "name": "target.png"}}


def _active_jobs(redis: Any, owner: str) -> int:
    """How many of the owner's jobs are queued or running (ended ones leave the set)."""
    key = active_key(owner)
    ids = [i.decode() for i in redis.smembers(key)]
    if not ids:
        return 0
    pipe = redis.pipeline()
    for i in ids:
        pipe.hget(Job.key_for(i), "status")
    live = 0
    for i, st in zip(ids, pipe.execute()):
        if st in LIVE:
            live += 1
        else:
            redis.srem(key, i)
    return live


def _needs_large(settings: Settings, params: Any) -> str | None:
    b = params.budget
    if params.preset == "paper" or params.renderer == "mitsuba":
        return "the paper preset and the Mitsuba renderer"
    if b["rays"] > settings.standard_max_ray_iterations:
        return (f"{b['rays']:.3g} rays (more than {settings.standard_max_ray_iterations:.3g}, "
                "the budget open to everyone)")
    if b["memory_gb"] > settings.standard_max_memory_gb:
        return (f"about {b['memory_gb']:g} GB (more than {settings.standard_max_memory_gb:g} "
                "GB, the budget open to everyone)")
    return None


@router.post(
    "", status_code=status.HTTP_202_ACCEPTED, response_model=JobCreated,
    summary="Submit a design: a grayscale target image and the jelly's parameters",
    description="Every field but `image` is optional; empty fields take the preset's value. "
    "The request is checked with the engine's own rules (geometry, the printer bed, the "
    "compute budget) before it is queued. Answers 202 with `Location` (the job) and "
    "`Retry-After` (when to poll).",
    openapi_extra=_form_schema(),
    operation_id="create_job",
    responses={**errors(401, 403, 409, 413, 422, 429, 503, 507),
               202: {"headers": {"Location": {"schema": {"type": "string"}},
                                 "Retry-After": {"schema": {"type": "integer"}}},
                     "links": _JOB_LINKS}},
)
async def create_job(request: Request, response: Response, settings: SettingsDep,
                     redis: RedisDep, queue: QueueDep, caller: CallerDep,
                     storage: StorageDep) -> Any:
    if caller.key is None and not settings.anonymous:
        raise _refuse(401, "no_key", "This service needs an API key: send it as "
                      "'Authorization: Bearer KEY'", None)
    free = await run_in_threadpool(storage.free_bytes)  # None: a bucket, no disk of ours
    if free is not None and free < settings.min_free_bytes:
        raise _refuse(507, "disk", "The service's disk is nearly full; try again later")
    fields, image, body_sha = await _read_form(request, settings.max_upload_bytes
                                               + FORM_OVERHEAD)
    data = await image.read() if image is not None else None
    # The rest blocks (Redis, the image decode, the engine's checks, files): the thread pool,
    # so status polls are not held up behind a submission.
    created, headers = await run_in_threadpool(
        _submit, request.headers.get("idempotency-key"), settings, storage, redis, queue,
        caller, fields, image.filename if image is not None else None, data, body_sha)
    if created is None:  # a replay
        return JSONResponse(headers["response"], status_code=202, headers=headers["headers"])
    response.headers.update(headers)
    return created


def _submit(idem: str | None, settings: Settings, storage: JobStorage, redis: Any,
            queue: Any, caller: Any, fields: dict[str, str], filename: str | None,
            data: bytes | None, body_sha: str) -> tuple[JobCreated | None, dict[str, Any]]:
    """Idempotency, then admission; (None, the stored answer) for a replay."""
    idem_key = None
    if idem is not None:
        if not 1 <= len(idem) <= 200:
            raise RequestValidationError([{"loc": ["header", "Idempotency-Key"],
                                           "msg": "Idempotency-Key: 1 to 200 characters",
                                           "type": "value_error"}])
        idem_key = IDEM_KEY.format(hashlib.sha256(f"{caller.owner}\n{idem}".encode())
                                   .hexdigest())
        claimed = redis.set(idem_key, json.dumps({"pending": True, "body": body_sha}),
                            nx=True, ex=120)
        if not claimed:
            seen = json.loads(redis.get(idem_key) or "{}")
            if seen.get("body") != body_sha:
                raise RequestValidationError([{
                    "loc": ["header", "Idempotency-Key"], "type": "value_error",
                    "msg": "Idempotency-Key was used with a different request"}])
            if seen.get("pending"):
                raise _refuse(409, "idempotency", "A request with this Idempotency-Key is "
                              "still being handled", POLL_AFTER_S)
            REFUSED.labels("replayed").inc()
            return None, seen
    try:
        created, headers = _admit(settings, storage, redis, queue, caller, fields, filename,
                                  data)
    except BaseException:
        if idem_key is not None:
            redis.delete(idem_key)
        raise
    if idem_key is not None:
        redis.set(idem_key, json.dumps({"body": body_sha, "response": created.model_dump(
            mode="json"), "headers": headers}), ex=settings.idempotency_ttl_s)
    return created, headers


def _admit(settings: Settings, storage: JobStorage, redis: Any, queue: Any, caller: Any,
           fields: dict[str, str], filename: str | None, data: bytes | None
           ) -> tuple[JobCreated, dict[str, str]]:
    callback_url = fields.pop("callback_url", "").strip() or None
    params = build_params(fields)
    if callback_url is not None:
        from worker.webhooks import check_url

        try:
            check_url(callback_url, settings.webhook_allow_private)
        except ValueError as exc:
            raise RequestValidationError([error("callback_url", str(exc))]) from None
    if data is None and not params.tag:  # a tag alone needs no image
        raise RequestValidationError([{"loc": ["body", "image"], "msg": "Field required",
                                       "type": "missing"}])
    picture = None
    if data is not None:
        if len(data) > settings.max_upload_bytes:
            raise _refuse(413, "too_large", f"image: the file is larger than the "
                          f"{settings.max_upload_bytes / (1024 * 1024):g} MB upload limit")
        if not data:
            raise RequestValidationError([error("image", "image: the file is empty")])
        try:
            picture = load_target(data, min_px=settings.min_image_px,
                                  max_px=settings.max_image_px)
        except TargetImageError as exc:
            raise RequestValidationError([error("image", f"image: {exc}")]) from None
    from worker.engine.plan import plan
    from worker.engine.tag import design_target

    try:  # the tag's code fits this jelly (else the longest text that does is named)
        target = design_target(picture, params)
    except ValueError as exc:
        raise RequestValidationError([error("tag", str(exc), params.tag)]) from None
    try:  # the engine's own checks: extent, lamp above the top, printer bed, ...
        plan(target, params)
    except ValueError as exc:
        raise RequestValidationError([error("params", str(exc))]) from None
    large = _needs_large(settings, params)
    if large and not (caller.key is not None and caller.key.large):
        raise _refuse(403, "budget", f"This request needs {large}: only API keys allowed "
                      "large budgets may submit it; use a smaller preset")

    quota = caller.key.max_active if caller.key else settings.anonymous_max_active
    owner = caller.owner
    with redis.lock(f"edible-caustics:admit:{owner}", timeout=10, blocking_timeout=5):
        if queue.count >= settings.max_queued:
            raise _refuse(503, "queue_full", "The queue is full; try again later",
                          settings.retry_after_s)
        if _active_jobs(redis, owner) >= quota:
            raise _refuse(429, "quota", f"You have {quota} job(s) queued or running, your "
                          "limit; wait for one to end or cancel one", settings.retry_after_s)
        job_id = str(uuid.uuid4())
        token = "ect_" + secrets.token_urlsafe(32)
        hook_secret = None
        try:
            suffix = Path(filename or "").suffix.lower()
            ok = suffix.isascii() and suffix[1:].isalnum() and len(suffix) <= 6
            if data is not None:
                storage.put(job_id, f"{UPLOAD_PREFIX}{suffix if ok else '.img'}", data)
            if callback_url is not None:
                from worker.webhooks import new_secret

                hook_secret = new_secret()
                storage.put_json(job_id, WEBHOOK_FILE, {"url": callback_url,
                                                        "secret": hook_secret})
            # params.json last: a job counts as one once it is there.
            storage.put_json(job_id, PARAMS_FILE, {
                "id": job_id, "created_at": time.time(), "filename": filename,
                "image_px": list(target.shape[::-1]), "params": params.model_dump(mode="json"),
                "owner": owner, "token_sha256": digest(token), "callback_url": callback_url,
            })
            # The id, never a path: the worker finds the files in its own view of the storage.
            queue.enqueue(
                "worker.jobs.run_design", job_id, job_id=job_id,
                job_timeout=settings.job_timeout_s, result_ttl=settings.redis_ttl_s,
                failure_ttl=settings.redis_ttl_s, ttl=settings.redis_ttl_s,
                retry=Retry(max=settings.kill_retries) if settings.kill_retries else None,
                meta={"kill_retries": settings.kill_retries}, description=f"design {job_id}",
            )
            redis.sadd(active_key(owner), job_id)
        except BaseException:
            store.remove_job(None, storage, job_id)  # nothing stays of a job not queued
            raise
    SUBMITTED.inc()
    created = JobCreated(id=job_id, status="queued", token=token, webhook_secret=hook_secret,
                         links=_links(job_id))
    return created, {"Location": f"/api/jobs/{job_id}", "Retry-After": str(POLL_AFTER_S)}


@router.get("", response_model=JobList, operation_id="list_jobs",
            summary="Your jobs, newest first, a page at a time",
            description="Needs an API key: it lists that key's jobs. (A page without a key "
            "keeps its jobs' tokens and asks for each job.)",
            responses=errors(401, 422, 503))
def list_jobs(settings: SettingsDep, redis: RedisDep, queue: QueueDep, caller: CallerDep,
              storage: StorageDep, limit: Annotated[int, Query(ge=1, le=1000)] = 20,
              offset: Annotated[int, Query(ge=0, le=1_000_000)] = 0) -> JobList:
    if caller.key is None:
        raise HTTPException(401, "Listing jobs needs an API key ('Authorization: Bearer KEY')")
    limit = min(limit, settings.list_page_max)
    ids = store.owner_jobs(storage, caller.owner)
    page = ids[offset:offset + limit]
    jobs = [JobInfo(**store.describe(redis, queue, storage, i,
                                     _links(i, storage).model_dump())) for i in page]
    nxt = (f"/api/jobs?limit={limit}&offset={offset + limit}"
           if offset + limit < len(ids) else None)
    return JobList(jobs=jobs, total=len(ids), next=nxt)


@router.get("/{job_id}", response_model=JobInfo, operation_id="get_job",
            summary="Status and progress of a job",
            responses=errors(404, 422, 503))
async def get_job(job_id: str, response: Response, settings: SettingsDep, redis: RedisDep,
                  queue: QueueDep, caller: CallerDep, storage: StorageDep) -> JobInfo:
    # async: a poll answered from the status cache never leaves the event loop; the Redis
    # reads and file reads of a miss run in the thread pool (params.json is cached).
    if store.PARAMS.cached(storage, job_id):
        _owned(storage, caller, job_id)
    else:  # a read of params.json (from S3, maybe)
        await run_in_threadpool(_owned, storage, caller, job_id)
    response.headers["Cache-Control"] = "no-store"
    info = store.STATUS.get(job_id, settings.status_cache_s)
    if info is None:
        info = await run_in_threadpool(
            lambda: store.describe(redis, queue, storage, job_id,
                                   _links(job_id, storage).model_dump()))
        store.STATUS.put(job_id, info)
    return JobInfo(**info)


@router.get("/{job_id}/preview.png", operation_id="get_preview",
            summary="Latest caustic preview (final render when done)",
            response_class=FileResponse,
            responses={200: {"content": {"image/png": {}}}, **errors(404, 422)})
def get_preview(job_id: str, request: Request, caller: CallerDep,
                storage: StorageDep) -> Response:
    _owned(storage, caller, job_id)
    for name in ("caustic.png", "preview.png"):
        obj = storage.open(job_id, name)
        if obj is not None:
            return _send(request, obj, "image/png", None)
    raise HTTPException(status.HTTP_404_NOT_FOUND, "No preview yet")


@router.get("/{job_id}/files/{name}", operation_id="get_file",
            summary="Download one of the job's files",
            response_class=FileResponse,
            description="Served gzip-encoded to clients that accept it (STL, NPY and text are "
            "stored so). With `EDIBLE_CAUSTICS_DOWNLOADS=redirect` and S3 storage, a link "
            "followed by a browser or a plain HTTP client (no `Sec-Fetch-Mode` other than "
            "`navigate`) gets 307 to a presigned URL instead.",
            responses={200: {"content": {t: {} for t in sorted(set(store.FILES.values()))}},
                       307: {"description": "Redirect to a presigned URL"},
                       **errors(404, 422)})
def get_file(job_id: str, name: str, request: Request, settings: SettingsDep,
             caller: CallerDep, storage: StorageDep) -> Response:
    _owned(storage, caller, job_id)
    media_type = store.FILES.get(name)
    if media_type is None:
        raise HTTPException(status.HTTP_404_NOT_FOUND, "File not found")
    stem, ext = name.rsplit(".", 1)
    download = f"{stem}-{job_id[:8]}.{ext}" if ext in ("stl", "npy", "csv", "md", "ini") else None
    if (settings.downloads == "redirect"
            and request.headers.get("sec-fetch-mode", "navigate") == "navigate"
            and storage.exists(job_id, name)):
        url = storage.url(job_id, name, download, media_type)
        if url is not None:
            return RedirectResponse(url, status_code=307, headers={"Cache-Control": "no-store"})
    obj = storage.open(job_id, name)
    if obj is None:
        raise HTTPException(status.HTTP_404_NOT_FOUND, "File not found")
    return _send(request, obj, media_type, download)


def _stop(redis: Any, storage: JobStorage, job_id: str) -> Job | None:
    """Ask a queued or running job to stop; returns its RQ job."""
    job = store.fetch_rq_job(redis, job_id)
    state = job.get_status(refresh=False) if job is not None else None
    if state in (JobStatus.QUEUED, JobStatus.SCHEDULED, JobStatus.DEFERRED):
        # The flag too, in case a worker takes the job between these two lines.
        redis.set(cancel_key(job_id), 1, ex=CANCEL_TTL_S)
        job.cancel()  # type: ignore[union-attr]
        store.record_cancelled(storage, job_id)
        # no worker will see it: its quota place, the metrics and the webhook, from here
        record_end(redis, storage, job_id, store.stored(storage, job_id), "cancelled", None,
                   None)
    elif state == JobStatus.STARTED:
        # The work horse's watcher sees the flag within a second and stops the design.
        redis.set(cancel_key(job_id), 1, ex=CANCEL_TTL_S)
    return job


@router.post("/{job_id}/cancel", response_model=JobInfo, operation_id="cancel_job",
             summary="Cancel a queued or running job",
             description="A running design stops within a few seconds, at any stage.",
             responses=errors(403, 404, 422, 503))
def cancel_job(job_id: str, redis: RedisDep, queue: QueueDep, caller: CallerDep,
               storage: StorageDep) -> JobInfo:
    _owned(storage, caller, job_id)
    _stop(redis, storage, job_id)  # ended jobs are left as they are: cancelling is idempotent
    store.STATUS.drop(job_id)
    return JobInfo(**store.describe(redis, queue, storage, job_id,
                                    _links(job_id, storage).model_dump()))


@router.delete("/{job_id}", status_code=status.HTTP_204_NO_CONTENT, operation_id="delete_job",
               response_class=Response,
               summary="Delete a job and its files (a running one is stopped first)",
               responses=errors(403, 404, 422, 503))
def delete_job(job_id: str, redis: RedisDep, caller: CallerDep,
               storage: StorageDep) -> Response:
    _owned(storage, caller, job_id)
    job = _stop(redis, storage, job_id)
    if job is not None and job.get_status(refresh=False) == JobStatus.STARTED:
        try:  # the worker kills the horse within a second; the folder goes now
            send_stop_job_command(redis, job_id)
        except Exception:  # noqa: BLE001 - the horse's watcher stops it anyway
            pass
    store.remove_job(redis, storage, job_id)
    return Response(status_code=status.HTTP_204_NO_CONTENT)

