"""Design jobs: submit, watch, download, cancel, delete. Every job belongs to an owner (an
API key's id, or for the page without a key the job's own token); a job route answers 404 to
anyone else, as it does for a job that does not exist. Secrets travel in the Authorization
header only; a link that must work without one (an image, a download) is signed for one job
and one file for a short time (``app.core.links``).

A submission is refused cheaply before it costs anything: the quota, the queue and the
storage quota are checked before the body is read, the body's size while it streams, the
picture's declared size before it is decoded, and no more than ``decode_concurrency``
uploads are decoded and planned at once; then the design's estimated cost
(``worker.engine.pipeline.cost``) decides whether it is open to this caller."""

from __future__ import annotations

import base64
import contextlib
import hashlib
import hmac
import json
import math
import secrets
import threading
import time
import uuid
from pathlib import Path
from typing import Annotated, Any

import anyio
import anyio.to_thread
from fastapi import APIRouter, HTTPException, Query, Request, Response, status
from fastapi.exceptions import RequestValidationError
from fastapi.responses import FileResponse, JSONResponse, RedirectResponse, StreamingResponse
from redis.exceptions import TimeoutError as RedisTimeoutError
from rq import Retry
from rq.command import send_stop_job_command
from rq.job import Job, JobStatus
from starlette.concurrency import run_in_threadpool
from starlette.datastructures import UploadFile
from starlette.formparsers import FormParser, MultiPartException, MultiPartParser

from app.api.deps import CallerDep, QueueDep, RedisDep, SettingsDep, StorageDep
from app.core import links, store
from app.core.metrics import REFUSED, SUBMITTED
from app.models import JobCreated, JobInfo, JobLinks, JobList, errors
from core.config import Settings
from core.contract import (
    CANCEL_TTL_S,
    PARAMS_FILE,
    UPLOAD_PREFIX,
    WEBHOOK_FILE,
    active_key,
    cancel_key,
    record_end,
)
from core.form import SPECS, build_params, error
from core.keys import digest
from core.storage import JobStorage, Stored
from worker.engine.images import TargetImageError, load_target

router = APIRouter(prefix="/api/jobs", tags=["jobs"])

NOT_FOUND = "Job not found"
FORM_OVERHEAD = 64 * 1024  # the form's text fields and multipart framing, beyond the image
IDEM_KEY = "edible-caustics:idem:{}"
POLL_AFTER_S = 2
LIVE = {b"queued", b"started", b"scheduled", b"deferred"}


ANON_ACTIVE = "edible-caustics:active:anonymous"  # every anonymous job queued or running


def _links(job_id: str, storage: JobStorage | None = None,
           settings: Settings | None = None) -> JobLinks:
    """The job's links; with ``settings``, the preview and the files are signed links (for
    an answer to a caller who may see the job)."""
    base = f"/api/jobs/{job_id}"
    names = store.existing_files(storage, job_id) if storage is not None else []
    if settings is None:
        return JobLinks(self=base, preview=f"{base}/preview.png", cancel=f"{base}/cancel",
                        files={n: f"{base}/files/{n}" for n in names})
    return JobLinks(self=base, preview=links.signed(settings, job_id, links.PREVIEW),
                    cancel=f"{base}/cancel",
                    files={n: links.signed(settings, job_id, n) for n in names})


def _signed_info(info: dict[str, Any], settings: Settings) -> dict[str, Any]:
    """A (cached) status answer with freshly signed links."""
    job_id = info["id"]
    files = info.get("links", {}).get("files", {})
    signed = JobLinks(self=f"/api/jobs/{job_id}", cancel=f"/api/jobs/{job_id}/cancel",
                      preview=links.signed(settings, job_id, links.PREVIEW),
                      files={n: links.signed(settings, job_id, n) for n in files})
    return {**info, "links": signed.model_dump()}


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
    if caller.key is not None and p.get("owner") == caller.key.owner:
        return job_id
    if caller.secret and hmac.compare_digest(digest(caller.secret), p.get("token_sha256", "")):
        return job_id
    raise HTTPException(status.HTTP_404_NOT_FOUND, NOT_FOUND)


SignedExp = Annotated[str | None, Query(max_length=20, description="A signed link's expiry "
                                        "(Unix seconds), as the job's links give it")]
SignedSig = Annotated[str | None, Query(max_length=64, description="A signed link's "
                                        "signature, as the job's links give it")]


def _owned_or_signed(settings: Settings, storage: JobStorage, caller: Any, job_id: str,
                     name: str, exp: str | None, sig: str | None) -> str:
    """A file route's check: the caller may see the job, or the link is signed for this
    job and this file and has not expired."""
    if exp is not None and sig is not None and store.job_exists(storage, job_id) \
            and links.valid(settings, job_id, name, exp, sig):
        return job_id
    return _owned(storage, caller, job_id)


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


def _active_jobs(redis: Any, owner: str | None) -> int:
    """How many of the owner's jobs (None: anonymous jobs, all owners) are queued or
    running (ended ones leave the set)."""
    key = active_key(owner) if owner is not None else ANON_ACTIVE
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
    return None


def _over_limits(settings: Settings, params: Any, cost: Any) -> list[str]:
    """What of the estimated cost passes the limits open to everyone, each with what fits."""
    from worker.engine.pipeline.cost import STORED_BASE, STORED_PER_CELL, STORED_PER_VERTEX

    out = []
    limit_s = settings.anonymous_max_seconds
    if cost.seconds > limit_s:
        loop = cost.stages.get("optimize", 0.0) + cost.stages.get("checkpoints", 0.0)
        per_it = loop / max(1, params.iterations)
        fits = math.floor((limit_s - (cost.seconds - loop)) / per_it) if per_it > 0 else 0
        hint = (f"iterations {fits} fits with the rest unchanged" if fits >= 1 else
                "use a smaller heightmap_res, render_res, spp or mesh_res")
        took = (f"{cost.seconds / 3600:.1f} h" if cost.seconds >= 7200
                else f"{cost.seconds / 60:.0f} min")
        out.append(f"the design would take about {took}, more than the time limit open to "
                   f"everyone ({limit_s / 60:g} min): {hint}, or use an API key allowed "
                   "large budgets")
    limit_b = settings.standard_max_memory_gb * 1e9
    if cost.memory_bytes > limit_b:
        m = math.isqrt(max(0, int((limit_b - params.MEM_BASE) / params.MEM_PER_VERTEX)))
        out.append(f"the design would need about {cost.memory_bytes / 1e9:.1f} GB of memory, "
                   f"more than the memory limit open to everyone "
                   f"({settings.standard_max_memory_gb:g} GB): mesh_res at most {m} fits "
                   "(and fewer render_res x spp rays or a smaller heightmap_res), or use an "
                   "API key allowed large budgets")
    limit_st = settings.anonymous_max_stored_mb * 1e6
    if cost.stored_bytes > limit_st:
        cells = params.heightmap_res ** 2
        m = math.isqrt(max(0, int((limit_st - STORED_BASE - STORED_PER_CELL * cells)
                                  / STORED_PER_VERTEX)))
        out.append(f"the design's files would take about {cost.stored_bytes / 1e6:.0f} MB, "
                   f"more than the stored-files limit open to everyone "
                   f"({settings.anonymous_max_stored_mb:g} MB): mesh_res at most {m} fits, "
                   "or use an API key allowed large budgets")
    return out


def _check_cost(settings: Settings, caller: Any, params: Any, cost: Any) -> None:
    """422 naming each limit open to everyone that the cost passes (keys allowed large
    budgets have none)."""
    if caller.key is not None and caller.key.large:
        return
    over = _over_limits(settings, params, cost)
    if over:
        REFUSED.labels("cost").inc()
        raise RequestValidationError([error("params", m) for m in over])


def _stand_in(data: bytes) -> Any:
    """A flat picture of the upload's declared aspect, read from its header alone (None if
    the header cannot be read: the decode then says what is wrong): the cost depends on the
    picture's aspect only, not on its pixels."""
    import io

    import numpy as np
    from PIL import Image

    try:
        with Image.open(io.BytesIO(data)) as img:
            w, h = img.size
    except Exception:  # noqa: BLE001 - any unreadable header: load_target explains
        return None
    if w < 1 or h < 1:
        return None
    long_side = 256
    shape = ((max(8, round(long_side * h / w)), long_side) if w >= h
             else (long_side, max(8, round(long_side * w / h))))
    return np.full(shape, 0.5)


def _storage_quota(settings: Settings, caller: Any) -> float:
    return (settings.key_max_stored_mb if caller.key is not None
            else settings.anonymous_max_owner_stored_mb) * 1e6


def _check_room(settings: Settings, redis: Any, queue: Any, caller: Any,
                more_bytes: float = 0.0) -> None:
    """The queue, the anonymous share of it, the caller's quota of active jobs and of stored
    bytes: a few Redis reads, no more. 503 / 429 when there is no room."""
    if queue.count >= settings.max_queued:
        raise _refuse(503, "queue_full", "The queue is full; try again later",
                      settings.retry_after_s)
    if caller.key is None and _active_jobs(redis, None) >= settings.anonymous_max_queued:
        raise _refuse(503, "anonymous_share_full", "The queue's share for work without an API "
                      "key is full; try again later", settings.retry_after_s)
    quota = caller.key.max_active if caller.key else settings.anonymous_max_active
    if _active_jobs(redis, caller.owner) >= quota:
        raise _refuse(429, "quota", f"You have {quota} job(s) queued or running, your "
                      "limit; wait for one to end or cancel one", settings.retry_after_s)
    kept = store.owner_stored_bytes(redis, caller.owner)
    limit = _storage_quota(settings, caller)
    if kept + more_bytes > limit:
        this = f", this one about {more_bytes / 1e6:.0f} MB" if more_bytes else ""
        raise _refuse(429, "storage_quota", f"Your jobs' files take about {kept / 1e6:.0f} MB"
                      f"{this}; your storage quota is {limit / 1e6:g} MB: delete jobs you "
                      "no longer need")


def _early_checks(settings: Settings, redis: Any, queue: Any, caller: Any,
                  idem: str | None) -> None:
    """Before the body is read: room for one more job (a replay of an idempotent request
    needs none)."""
    if idem is not None and 1 <= len(idem) <= 200 and redis.exists(_idem_key(caller, idem)):
        return
    _check_room(settings, redis, queue, caller)


_DECODERS: dict[int, threading.BoundedSemaphore] = {}
_DECODERS_LOCK = threading.Lock()
DECODE_WAIT_S = 20.0


def _decoders(n: int) -> threading.BoundedSemaphore:
    with _DECODERS_LOCK:
        if n not in _DECODERS:
            _DECODERS[n] = threading.BoundedSemaphore(n)
        return _DECODERS[n]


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
    # Cheap checks first: no body is read, no image decoded, no design planned for a caller
    # who has no room.
    await run_in_threadpool(_early_checks, settings, redis, queue, caller,
                            request.headers.get("idempotency-key"))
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
        idem_key = _idem_key(caller, idem)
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
            return None, _replayed(settings, seen)
    salt = secrets.token_urlsafe(16) if idem_key is not None else None
    try:
        created, headers = _admit(settings, storage, redis, queue, caller, fields, filename,
                                  data, salt)
    except BaseException:
        if idem_key is not None:
            redis.delete(idem_key)
        raise
    if idem_key is not None:
        # no secret is kept: the replay makes the token and the webhook secret again
        answer = created.model_dump(mode="json", exclude={"token", "webhook_secret"})
        redis.set(idem_key, json.dumps({"body": body_sha, "response": answer,
                                        "salt": salt, "hook": created.webhook_secret is not None,
                                        "headers": headers}), ex=settings.idempotency_ttl_s)
    return created, headers


def _idem_key(caller: Any, idem: str) -> str:
    return IDEM_KEY.format(hashlib.sha256(f"{caller.owner}\n{idem}".encode()).hexdigest())


def _job_secrets(settings: Settings, job_id: str, salt: str | None) -> tuple[str, str]:
    """(job token, webhook secret): random, or for an idempotent request made from the
    server's key and the request's salt, so that a replay can give them again."""
    if salt is None:
        from core.webhooks import new_secret

        return "ect_" + secrets.token_urlsafe(32), new_secret()
    tok = links.derived(settings, "job-token", job_id, salt, n=32)
    hook = links.derived(settings, "webhook-secret", job_id, salt, n=24)
    return ("ect_" + base64.urlsafe_b64encode(tok).decode().rstrip("="),
            "whsec_" + base64.b64encode(hook).decode())


def _replayed(settings: Settings, seen: dict[str, Any]) -> dict[str, Any]:
    response = dict(seen["response"])
    token, hook = _job_secrets(settings, response["id"], seen.get("salt"))
    response["token"] = token
    response["webhook_secret"] = hook if seen.get("hook") else None
    return {"response": response, "headers": seen.get("headers", {})}


def _admit(settings: Settings, storage: JobStorage, redis: Any, queue: Any, caller: Any,
           fields: dict[str, str], filename: str | None, data: bytes | None,
           salt: str | None = None) -> tuple[JobCreated, dict[str, str]]:
    callback_url = fields.pop("callback_url", "").strip() or None
    params = build_params(fields)
    if callback_url is not None:
        from core.webhooks import check_url

        try:
            check_url(callback_url, settings.webhook_allow_private, settings.webhook_ports)
        except ValueError as exc:
            raise RequestValidationError([error("callback_url", str(exc))]) from None
    if data is None and not params.tag:  # a tag alone needs no image
        raise RequestValidationError([{"loc": ["body", "image"], "msg": "Field required",
                                       "type": "missing"}])
    if data is not None:
        if len(data) > settings.max_upload_bytes:
            raise _refuse(413, "too_large", f"image: the file is larger than the "
                          f"{settings.max_upload_bytes / (1024 * 1024):g} MB upload limit")
        if not data:
            raise RequestValidationError([error("image", "image: the file is empty")])
    large = _needs_large(settings, params)
    if large and not (caller.key is not None and caller.key.large):
        raise _refuse(403, "budget", f"This request needs {large}: only API keys allowed "
                      "large budgets may submit it; use a smaller preset")
    from worker.engine.pipeline.cost import estimate
    from worker.engine.pipeline.plan import plan

    # The cost from the picture's declared size (its header: nothing decoded yet); a form
    # beyond the limits open to everyone is refused before the picture is decoded.
    stand_in = _stand_in(data) if data is not None and not params.tag else None
    cost = None
    if stand_in is not None:
        try:
            cost = estimate(plan(stand_in, params))
        except ValueError as exc:
            raise RequestValidationError([error("params", str(exc))]) from None
        _check_cost(settings, caller, params, cost)

    decoders = _decoders(settings.decode_concurrency)
    if not decoders.acquire(timeout=DECODE_WAIT_S):
        raise _refuse(503, "busy", "The service is busy reading other uploads; try again "
                      "shortly", settings.retry_after_s)
    try:
        # a place may have gone while this upload waited: look again, cheaply, first
        _check_room(settings, redis, queue, caller)
        picture = None
        if data is not None:
            try:  # load_target refuses a picture by its declared size before it decodes it
                picture = load_target(data, min_px=settings.min_image_px,
                                      max_px=settings.max_image_px)
            except TargetImageError as exc:
                raise RequestValidationError([error("image", f"image: {exc}")]) from None
        from worker.engine.tag import design_target

        try:  # the tag's code fits this jelly (else the longest text that does is named)
            target = design_target(picture, params)
        except ValueError as exc:
            raise RequestValidationError([error("tag", str(exc), params.tag)]) from None
        del picture
        planned_px = target.shape[::-1]
        try:  # the engine's own checks: extent, lamp above the top, printer bed, ...
            planned = plan(target, params)
        except ValueError as exc:
            raise RequestValidationError([error("params", str(exc))]) from None
        del target
        if cost is None:
            cost = estimate(planned)
        del planned
    finally:
        decoders.release()
    _check_cost(settings, caller, params, cost)

    owner = caller.owner
    with redis.lock(f"edible-caustics:admit:{owner}", timeout=10, blocking_timeout=5):
        _check_room(settings, redis, queue, caller, cost.stored_bytes)
        job_id = str(uuid.uuid4())
        token, hook_secret = _job_secrets(settings, job_id, salt)
        created_at = time.time()
        try:
            suffix = Path(filename or "").suffix.lower()
            ok = suffix.isascii() and suffix[1:].isalnum() and len(suffix) <= 6
            if data is not None:
                storage.put(job_id, f"{UPLOAD_PREFIX}{suffix if ok else '.img'}", data)
            if callback_url is not None:
                storage.put_json(job_id, WEBHOOK_FILE, {"url": callback_url,
                                                        "secret": hook_secret})
            else:
                hook_secret = None
            # params.json last: a job counts as one once it is there.
            storage.put_json(job_id, PARAMS_FILE, {
                "id": job_id, "created_at": created_at, "filename": filename,
                "image_px": [int(v) for v in planned_px], "params": params.model_dump(mode="json"),
                "owner": owner, "token_sha256": digest(token), "callback_url": callback_url,
                "estimate": {"seconds": round(cost.seconds, 1),
                             "memory_bytes": int(cost.memory_bytes),
                             "stored_bytes": int(cost.stored_bytes)},
            })
            store.index_job(redis, owner, job_id, created_at, int(cost.stored_bytes))
            # The id, never a path: the worker finds the files in its own view of the storage.
            queue.enqueue(
                "worker.jobs.run_design", job_id, job_id=job_id,
                job_timeout=settings.job_timeout_s, result_ttl=settings.redis_ttl_s,
                failure_ttl=settings.redis_ttl_s, ttl=settings.redis_ttl_s,
                retry=(Retry(max=settings.kill_retries, enqueue_at_front=True)
                       if settings.kill_retries else None),  # a killed job goes on first
                meta={"kill_retries": settings.kill_retries}, description=f"design {job_id}",
            )
            redis.sadd(active_key(owner), job_id)
            if caller.key is None:
                redis.sadd(ANON_ACTIVE, job_id)
        except BaseException:
            with contextlib.suppress(Exception):  # Redis may be what failed
                store.unindex_job(redis, owner, job_id)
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
    page, total = store.owner_jobs(redis, storage, caller.owner, offset, limit)
    jobs = [JobInfo(**store.describe(redis, queue, storage, i,
                                     _links(i, storage, settings).model_dump())) for i in page]
    nxt = (f"/api/jobs?limit={limit}&offset={offset + limit}"
           if offset + limit < total else None)
    return JobList(jobs=jobs, total=total, next=nxt)


# A status poll's Redis reads answer by then, or the poll is a 503: each read has its own
# socket timeout (deps._redis_for, 5 s), which does not bound a poll of several reads, and a
# poll must never hang while a backing service is down.
POLL_DEADLINE_S = 8.0


async def _within_poll_deadline(fn: Any) -> Any:
    """``fn()`` in the thread pool, given up after ``POLL_DEADLINE_S`` as Redis unreachable
    (a 503 with Retry-After); the thread is left to finish or fail on its own."""
    with anyio.move_on_after(POLL_DEADLINE_S):
        return await anyio.to_thread.run_sync(fn, abandon_on_cancel=True)
    raise RedisTimeoutError(f"no answer within {POLL_DEADLINE_S:g} s")  # the deadline passed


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
        def answer() -> dict[str, Any]:
            info = store.describe(redis, queue, storage, job_id, {})
            info["links"] = _links(job_id, storage).model_dump()  # after: an ended job's
            return info                                          # files, freshly listed

        info = await _within_poll_deadline(answer)
        store.STATUS.put(job_id, info)
    return JobInfo(**_signed_info(info, settings))


@router.get("/{job_id}/preview.png", operation_id="get_preview",
            summary="Latest caustic preview (final render when done)",
            response_class=FileResponse,
            responses={200: {"content": {"image/png": {}}}, **errors(404, 422)})
def get_preview(job_id: str, request: Request, settings: SettingsDep, caller: CallerDep,
                storage: StorageDep, exp: SignedExp = None, sig: SignedSig = None
                ) -> Response:
    _owned_or_signed(settings, storage, caller, job_id, links.PREVIEW, exp, sig)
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
             caller: CallerDep, storage: StorageDep, exp: SignedExp = None,
             sig: SignedSig = None) -> Response:
    _owned_or_signed(settings, storage, caller, job_id, name, exp, sig)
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
def cancel_job(job_id: str, settings: SettingsDep, redis: RedisDep, queue: QueueDep,
               caller: CallerDep, storage: StorageDep) -> JobInfo:
    _owned(storage, caller, job_id)
    _stop(redis, storage, job_id)  # ended jobs are left as they are: cancelling is idempotent
    store.STATUS.drop(job_id)
    return JobInfo(**store.describe(redis, queue, storage, job_id,
                                    _links(job_id, storage, settings).model_dump()))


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

