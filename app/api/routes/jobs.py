"""Design jobs: submit, watch, download, cancel."""

from __future__ import annotations

import time
import uuid
from pathlib import Path
from typing import Annotated, Literal

from fastapi import APIRouter, File, Form, HTTPException, Request, UploadFile, status
from fastapi.responses import FileResponse
from rq import Retry
from rq.job import JobStatus

from app.api.deps import QueueDep, RedisDep, SettingsDep
from app.core import store
from app.core.form import build_params, parse_dims
from app.models import JobCreated, JobInfo, JobLinks, JobList
from worker.engine.images import TargetImageError, load_target
from worker.jobs import CANCEL_TTL_S, PARAMS_FILE, UPLOAD_PREFIX, cancel_key, write_json_atomic

router = APIRouter(prefix="/api/jobs", tags=["jobs"])

NOT_FOUND = "Job not found"
_CHUNK = 1 << 20


def _links(request: Request, job_id: str, folder: Path | None = None) -> JobLinks:
    base = f"/api/jobs/{job_id}"
    files = {n: f"{base}/files/{n}" for n in store.existing_files(folder)} if folder else {}
    return JobLinks(self=base, preview=f"{base}/preview.png", cancel=f"{base}/cancel",
                    files=files)


def _folder_or_404(settings: SettingsDep, job_id: str) -> Path:
    folder = store.job_dir(settings.storage_dir, job_id)
    if folder is None:
        raise HTTPException(status.HTTP_404_NOT_FOUND, NOT_FOUND)
    return folder


async def _read_limited(upload: UploadFile, limit: int) -> bytes:
    chunks, size = [], 0
    while chunk := await upload.read(_CHUNK):
        size += len(chunk)
        if size > limit:
            raise HTTPException(status.HTTP_413_CONTENT_TOO_LARGE,
                                f"image: the file is larger than {limit // (1024 * 1024)} MB")
        chunks.append(chunk)
    return b"".join(chunks)


@router.post("", status_code=status.HTTP_202_ACCEPTED, response_model=JobCreated,
             summary="Submit a design: a grayscale target image and the jelly's parameters")
async def create_job(
    request: Request,
    settings: SettingsDep,
    queue: QueueDep,
    image: Annotated[UploadFile, File(description="Target picture (PNG, JPEG, ...)")],
    shape: Annotated[Literal["hemisphere", "cube", "half_cylinder", "rectangular_prism"],
                     Form()] = "hemisphere",
    size_mm: Annotated[str | None, Form(description="'104' or '100x60x50' (mm); empty: the "
                                        "shape's default")] = None,
    preset: Annotated[str, Form(description="draft, standard, fine or paper")] = "standard",
    light_height_mm: Annotated[float | None, Form()] = None,
    ior: Annotated[float | None, Form()] = None,
    smoothing: Annotated[float | None, Form(description="Lambda of the smoothing term")] = None,
    iterations: Annotated[int | None, Form()] = None,
    render_res: Annotated[int | None, Form()] = None,
    heightmap_res: Annotated[int | None, Form()] = None,
    learning_rate: Annotated[float | None, Form()] = None,
    spp: Annotated[int | None, Form()] = None,
    max_displacement_mm: Annotated[float | None, Form()] = None,
    extent_mm: Annotated[str | None, Form(description="Caustic 'WxH' in mm; empty: the "
                                          "largest that fits")] = None,
    mold_wall_mm: Annotated[float | None, Form()] = None,
    renderer: Annotated[Literal["fast", "mitsuba"] | None, Form()] = None,
    init: Annotated[Literal["flat", "ot"] | None, Form()] = None,
    seed: Annotated[int | None, Form()] = None,
) -> JobCreated:
    fields = dict(
        shape=shape, size_mm=parse_dims("size_mm", size_mm, (1, 2, 3)), ior=ior,
        light_height_mm=light_height_mm, smoothing=smoothing, iterations=iterations,
        render_res=render_res, heightmap_res=heightmap_res, learning_rate=learning_rate,
        spp=spp, max_displacement_mm=max_displacement_mm,
        extent_mm=parse_dims("extent_mm", extent_mm, (2,)), mold_wall_mm=mold_wall_mm,
        renderer=renderer, init=init, seed=seed,
    )
    params = build_params(preset, fields)

    data = await _read_limited(image, settings.max_upload_bytes)
    if not data:
        raise HTTPException(status.HTTP_422_UNPROCESSABLE_CONTENT, "image: the file is empty")
    try:
        target = load_target(data, min_px=settings.min_image_px, max_px=settings.max_image_px)
    except TargetImageError as exc:
        raise HTTPException(status.HTTP_422_UNPROCESSABLE_CONTENT, f"image: {exc}") from None

    job_id = str(uuid.uuid4())
    folder = settings.storage_dir / job_id
    folder.mkdir(parents=True)
    suffix = Path(image.filename or "").suffix.lower()
    suffix = suffix if suffix.isascii() and suffix[1:].isalnum() and len(suffix) <= 6 else ".img"
    (folder / f"{UPLOAD_PREFIX}{suffix}").write_bytes(data)
    # params.json last: a folder counts as a job once it is there.
    write_json_atomic(folder / PARAMS_FILE, {
        "id": job_id, "created_at": time.time(), "filename": image.filename,
        "image_px": list(target.shape[::-1]), "params": params.model_dump(mode="json"),
    })
    queue.enqueue(
        "worker.jobs.run_design", str(folder.resolve()), job_id=job_id,
        job_timeout=settings.job_timeout_s, result_ttl=settings.result_ttl_s,
        failure_ttl=settings.failure_ttl_s, ttl=settings.result_ttl_s,
        retry=Retry(max=settings.kill_retries) if settings.kill_retries else None,
        meta={"kill_retries": settings.kill_retries}, description=f"design {job_id}",
    )
    return JobCreated(id=job_id, status="queued", links=_links(request, job_id))


@router.get("", response_model=JobList, summary="Recent jobs, newest first")
def list_jobs(request: Request, settings: SettingsDep, redis: RedisDep,
              queue: QueueDep) -> JobList:
    jobs = [JobInfo(**store.describe(redis, queue, d, _links(request, d.name, d)))
            for d in store.recent_job_dirs(settings.storage_dir, settings.recent_jobs)]
    return JobList(jobs=jobs)


@router.get("/{job_id}", response_model=JobInfo, summary="Status and progress of a job")
def get_job(job_id: str, request: Request, settings: SettingsDep, redis: RedisDep,
            queue: QueueDep) -> JobInfo:
    folder = _folder_or_404(settings, job_id)
    return JobInfo(**store.describe(redis, queue, folder, _links(request, job_id, folder)))


@router.get("/{job_id}/preview.png", summary="Latest caustic preview (final render when done)",
            response_class=FileResponse)
def get_preview(job_id: str, settings: SettingsDep) -> FileResponse:
    folder = _folder_or_404(settings, job_id)
    for name in ("caustic.png", "preview.png"):
        if (folder / name).is_file():
            return FileResponse(folder / name, media_type="image/png",
                                headers={"Cache-Control": "no-store"})
    raise HTTPException(status.HTTP_404_NOT_FOUND, "No preview yet")


@router.get("/{job_id}/files/{name}", summary="Download one of the job's files",
            response_class=FileResponse)
def get_file(job_id: str, name: str, settings: SettingsDep) -> FileResponse:
    folder = _folder_or_404(settings, job_id)
    media_type = store.FILES.get(name)
    if media_type is None or not (folder / name).is_file():
        raise HTTPException(status.HTTP_404_NOT_FOUND, "File not found")
    stem, ext = name.rsplit(".", 1)
    download = f"{stem}-{job_id[:8]}.{ext}" if ext in ("stl", "npy", "csv", "md") else None
    return FileResponse(folder / name, media_type=media_type, filename=download,
                        headers={"Cache-Control": "no-store"})


@router.post("/{job_id}/cancel", response_model=JobInfo, summary="Cancel a queued or running job")
def cancel_job(job_id: str, request: Request, settings: SettingsDep, redis: RedisDep,
               queue: QueueDep) -> JobInfo:
    folder = _folder_or_404(settings, job_id)
    job = store.fetch_rq_job(redis, job_id)
    state = job.get_status(refresh=False) if job is not None else None
    if state in (JobStatus.QUEUED, JobStatus.SCHEDULED, JobStatus.DEFERRED):
        # The flag too, in case a worker takes the job between these two lines.
        redis.set(cancel_key(job_id), 1, ex=CANCEL_TTL_S)
        job.cancel()  # type: ignore[union-attr]
        store.record_cancelled(folder)
    elif state == JobStatus.STARTED:
        # The design polls this flag between iterations and stops at the next one.
        redis.set(cancel_key(job_id), 1, ex=CANCEL_TTL_S)
    # Ended jobs are left as they are: cancelling is idempotent.
    return JobInfo(**store.describe(redis, queue, folder, _links(request, job_id, folder)))


@router.delete("/{job_id}", response_model=JobInfo, summary="Same as POST .../cancel")
def delete_job(job_id: str, request: Request, settings: SettingsDep, redis: RedisDep,
               queue: QueueDep) -> JobInfo:
    return cancel_job(job_id, request, settings, redis, queue)
