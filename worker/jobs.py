"""The RQ adapter: one job = one design in its own folder.

The API stores ``upload.<ext>`` and ``params.json`` in ``storage/<job id>/`` and enqueues
``"worker.jobs.run_design"`` by name with that folder. ``run_design`` reads them, calls the
engine, reports progress into ``job.meta`` and writes ``status.json`` when it ends, so a
finished job is still listed after Redis has forgotten it.

This module imports nothing heavy at import time: the engine (and with it Mitsuba / Dr.Jit,
whose thread pool does not survive ``fork``) is imported inside ``run_design``, in the work
horse. The API imports the small protocol below (file and key names) from here.
"""

from __future__ import annotations

import json
import logging
import os
import tempfile
import time
from pathlib import Path
from typing import Any

log = logging.getLogger(__name__)

PARAMS_FILE = "params.json"
STATUS_FILE = "status.json"
UPLOAD_PREFIX = "upload"
CANCEL_KEY = "edible-caustics:cancel:{}"
CANCEL_TTL_S = 7 * 24 * 3600

# What a stopped worker looks like to a user (RQ's own message names waitpid and signals).
WORKER_DIED = (
    "The worker running this design stopped unexpectedly (killed or out of memory); "
    "submit it again, or use a smaller preset"
)


def cancel_key(job_id: str) -> str:
    """Redis key whose presence asks the running design ``job_id`` to stop."""
    return CANCEL_KEY.format(job_id)


def write_json_atomic(path: Path, data: dict[str, Any]) -> None:
    """Write ``data`` as JSON to ``path`` through a temporary file and a rename."""
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "w") as f:
            json.dump(data, f, indent=1)
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def find_upload(job_dir: Path) -> Path:
    """The uploaded target image of a job folder."""
    for p in sorted(job_dir.glob(f"{UPLOAD_PREFIX}.*")):
        return p
    raise FileNotFoundError(f"no uploaded image in {job_dir}")


def _one_line(exc: BaseException) -> str:
    text = " ".join(str(exc).split()) or type(exc).__name__
    return text[:500]


def run_design(job_dir: str) -> dict[str, Any]:
    """Run the design stored in ``job_dir``; return a small JSON-able summary.

    Ends in one of three ways, each recorded in ``status.json`` and ``job.meta['state']``:
    succeeded (returns), cancelled (returns, ``state == 'cancelled'``), failed (raises, with
    a one-line reason in ``meta['error']``; the traceback goes to the worker's log only).
    A failure never retries: only a work horse that died (SIGKILL, OOM) is re-queued by
    RQ's ``Retry``, and the new run resumes from ``checkpoint.npz``.
    """
    from rq import get_current_job

    folder = Path(job_dir)
    job = get_current_job()
    meta: dict[str, Any] = job.meta if job is not None else {}
    # RQ decrements retries_left each time it re-queues a job whose work horse died.
    retries = int(meta.get("kill_retries", 0))
    left = job.retries_left if job is not None and job.retries_left is not None else retries
    attempt = 1 + max(0, retries - left)
    started = time.time()
    meta.update(state="running", stage="start", attempt=attempt, pid=os.getpid(),
                started_at=started, error=None)
    if attempt > 1:
        meta["notice"] = "The worker stopped during this design; it resumed from its checkpoint"
    if job is not None:
        job.save_meta()

    def finish(state: str, error: str | None = None, **extra: Any) -> dict[str, Any]:
        status = {"status": state, "error": error, "finished_at": time.time(),
                  "attempt": attempt, **extra}
        write_json_atomic(folder / STATUS_FILE, status)
        if job is not None:
            meta.update(state=state, error=error)
            job.save_meta()
        return status

    def on_progress(p: Any) -> None:
        if job is None:
            return
        meta.update(
            stage=p.stage, iteration=p.iteration, iterations=p.iterations,
            loss=None if p.loss is None else float(p.loss), elapsed_s=float(p.elapsed_s),
            eta_s=None if p.eta_s is None else float(p.eta_s),
            percent=round(100.0 * float(p.fraction), 1),
        )
        job.save_meta()

    def should_cancel() -> bool:
        return job is not None and bool(job.connection.exists(cancel_key(job.id)))

    try:
        # Imported here, in the work horse, never in the forking parent (see module doc).
        from worker.engine.design import Cancelled, design
        from worker.engine.images import load_target
        from worker.engine.params import DesignParams

        stored = json.loads((folder / PARAMS_FILE).read_text())
        params = DesignParams.model_validate(stored["params"])
        target = load_target(find_upload(folder))
        if should_cancel():
            return finish("cancelled")
        try:
            result = design(target, params, folder, on_progress=on_progress,
                            should_cancel=should_cancel)
        except Cancelled:
            log.info("job %s cancelled", folder.name)
            return finish("cancelled")
    except BaseException as exc:
        # Not retried: RQ's Retry is meant for a work horse that died, not for an error.
        if job is not None:
            job.retries_left = 0
        if isinstance(exc, ValueError):
            message = _one_line(exc)
        elif type(exc).__name__ == "JobTimeoutException":
            message = "The design took longer than the time limit; use a smaller preset"
        else:
            message = f"Internal error in the design worker ({type(exc).__name__}); see its log"
        log.exception("job %s failed: %s", folder.name, message)
        finish("failed", message)
        raise
    finish("succeeded", files=sorted(p.name for p in folder.iterdir() if p.is_file()))
    return {"status": "succeeded", "caustic": "caustic.png",
            "summary": {k: v for k, v in result.items() if isinstance(v, (int, float, str))}}
