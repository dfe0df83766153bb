"""The RQ adapter: one job = one design in its own folder.

The API stores ``upload.<ext>`` and ``params.json`` in ``storage/<job id>/`` and enqueues
``"worker.jobs.run_design"`` by name with that folder. ``run_design`` reads them, calls the
engine, reports progress into ``job.meta`` and writes ``status.json`` when it ends, so a
finished job is still listed after Redis has forgotten it.

Redis is a convenience to a running design, not a lifeline: progress writes and the cancel
check are best-effort, so a design rides through a Redis outage and ``status.json`` tells
how it ended. A watcher thread stops a cancelled design within seconds at any stage, also
inside a long render that never returns to the iteration loop.

This module imports nothing heavy at import time: the engine (and with it Mitsuba / Dr.Jit,
whose thread pool does not survive ``fork``) is imported inside ``run_design``, in the work
horse. The API imports the small protocol below (file and key names) from here.
"""

from __future__ import annotations

import json
import logging
import os
import threading
import time
from pathlib import Path
from typing import Any

log = logging.getLogger(__name__)

PARAMS_FILE = "params.json"
STATUS_FILE = "status.json"
WEBHOOK_FILE = "webhook.json"
CHECKPOINT_FILE = "checkpoint.npz"
UPLOAD_PREFIX = "upload"
CANCEL_KEY = "edible-caustics:cancel:{}"
ACTIVE_KEY = "edible-caustics:active:{}"
METRICS_KEY = "edible-caustics:metrics"
CANCEL_TTL_S = 7 * 24 * 3600
CANCEL_GRACE_S = 2.0  # the design's own between-iterations check gets this long first
# Job durations are counted in these buckets (seconds) for /metrics.
DURATION_BUCKETS_S = (10, 30, 60, 120, 300, 600, 1800, 3600, 7200)

# What a stopped worker looks like to a user (RQ's own message names waitpid and signals).
WORKER_DIED = (
    "The worker running this design stopped unexpectedly (killed or out of memory); "
    "submit it again, or use a smaller preset"
)


def cancel_key(job_id: str) -> str:
    """Redis key whose presence asks the running design ``job_id`` to stop."""
    return CANCEL_KEY.format(job_id)


def active_key(owner: str) -> str:
    """Redis set of an owner's queued and running job ids (the API's quota)."""
    return ACTIVE_KEY.format(owner)


def write_json_atomic(path: Path, data: dict[str, Any]) -> None:
    """Write ``data`` as JSON to ``path`` through a temporary file and a rename."""
    from worker.engine.files import atomic_write

    atomic_write(path, json.dumps(data, indent=1))


def find_upload(job_dir: Path) -> Path:
    """The uploaded target image of a job folder."""
    for p in sorted(job_dir.glob(f"{UPLOAD_PREFIX}.*")):
        return p
    raise FileNotFoundError(f"no uploaded image in {job_dir}")


def _one_line(exc: BaseException) -> str:
    text = " ".join(str(exc).split()) or type(exc).__name__
    return text[:500]


def _read_json(path: Path) -> dict[str, Any] | None:
    try:
        return json.loads(path.read_text())
    except (OSError, ValueError):
        return None


def record_end(conn: Any, folder: Path, stored: dict[str, Any], state: str,
               error: str | None, seconds: float | None) -> None:
    """Best-effort bookkeeping when a job ends: the owner's quota, the metrics, the webhook."""
    from redis.exceptions import RedisError

    job_id = folder.name
    try:
        pipe = conn.pipeline()
        if stored.get("owner"):
            pipe.srem(active_key(stored["owner"]), job_id)
        pipe.hincrby(METRICS_KEY, f"ended:{state}", 1)
        if seconds is not None and state == "succeeded":
            pipe.hincrbyfloat(METRICS_KEY, "duration_sum", seconds)
            pipe.hincrby(METRICS_KEY, "duration_count", 1)
            for b in DURATION_BUCKETS_S:
                if seconds <= b:
                    pipe.hincrby(METRICS_KEY, f"duration_le:{b}", 1)
        pipe.execute()
    except RedisError as exc:
        log.warning("job %s: could not record its end in Redis: %s", job_id, exc)
    hook = _read_json(folder / WEBHOOK_FILE)
    if hook:
        from worker.webhooks import schedule

        event = {"type": f"job.{state}", "timestamp": time.strftime(
            "%Y-%m-%dT%H:%M:%SZ", time.gmtime()), "data": {
            "id": job_id, "status": state, "error": error,
            "links": {"self": f"/api/jobs/{job_id}"}}}
        for wait in (0.0, 1.0, 2.0, 4.0):  # a Redis blip must not lose the only notice
            time.sleep(wait)
            try:
                schedule(conn, hook["url"], hook["secret"], event)
                break
            except RedisError as exc:
                log.warning("job %s: webhook not queued yet: %s", job_id, exc)


class _CancelWatcher(threading.Thread):
    """Polls the cancel flag (and the job folder: a deleted job stops too). Once set, the
    design's own check gets ``CANCEL_GRACE_S``; if the work horse is still busy then (in a
    long render, the mesh export, the OT start), the watcher records the job as cancelled
    and asks this job's RQ worker to stop it (``send_stop_job_command``: the job ends
    STOPPED, never re-queued)."""

    def __init__(self, job: Any, folder: Path, on_hard_stop: Any, interval_s: float = 0.5):
        super().__init__(name="cancel-watcher", daemon=True)
        self.job, self.folder, self.on_hard_stop = job, folder, on_hard_stop
        self.interval_s = interval_s
        self.requested = threading.Event()
        self.done = threading.Event()

    def flagged(self) -> bool:
        from redis.exceptions import RedisError

        if not (self.folder / PARAMS_FILE).is_file():
            return True
        try:
            return bool(self.job.connection.exists(cancel_key(self.job.id)))
        except RedisError:
            return False  # Redis down: keep designing

    def run(self) -> None:
        while not self.done.wait(self.interval_s):
            if self.flagged():
                self.requested.set()
                break
        else:
            return
        if self.done.wait(CANCEL_GRACE_S):
            return
        from rq.command import send_stop_job_command

        log.info("job %s: cancel requested and the design is busy; stopping it", self.job.id)
        self.on_hard_stop()
        conn = self.job.connection
        for _ in range(20):
            try:
                conn.hset(self.job.key, "retries_left", 0)
                send_stop_job_command(conn, self.job.id)
                break
            except Exception as exc:  # Redis down or the worker gone: try again
                log.warning("job %s: stop command failed: %s", self.job.id, exc)
                if self.done.wait(1.0):
                    return
        if not self.done.wait(10.0):
            os._exit(1)  # the worker did not stop us: end the horse ourselves


def run_design(job_dir: str) -> dict[str, Any]:
    """Run the design stored in ``job_dir``; return a small JSON-able summary.

    Ends in one of three ways, each recorded in ``status.json`` and ``job.meta['state']``:
    succeeded (returns), cancelled (returns, ``state == 'cancelled'``, or the work horse is
    stopped by its worker when the design did not stop by itself), failed (raises, with a
    one-line reason in ``meta['error']``; the traceback goes to the worker's log only).
    A failure never retries: only a work horse that died (SIGKILL, OOM) is re-queued by
    RQ's ``Retry``, and the new run resumes from ``checkpoint.npz``.
    """
    from redis.exceptions import RedisError
    from rq import get_current_job

    folder = Path(job_dir)
    job = get_current_job()
    stored = _read_json(folder / PARAMS_FILE) or {}
    ended = _read_json(folder / STATUS_FILE)
    if ended is not None and ended.get("status") in ("succeeded", "cancelled"):
        # Re-queued after it had ended (its worker died while telling Redis): nothing to do.
        return {"status": ended["status"]}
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
    last_warning = [0.0]

    def save_meta() -> None:
        if job is None:
            return
        try:
            job.save_meta()
        except RedisError as exc:  # best-effort: the design goes on without Redis
            if time.monotonic() - last_warning[0] > 30:
                last_warning[0] = time.monotonic()
                log.warning("job %s: progress not saved (Redis: %s)", folder.name, exc)

    save_meta()
    finished = threading.Lock()
    recorded: list[str] = []

    def finish(state: str, error: str | None = None, **extra: Any) -> dict[str, Any]:
        with finished:
            status = {"status": state, "error": error, "finished_at": time.time(),
                      "attempt": attempt, **extra}
            if not (folder / PARAMS_FILE).is_file():  # deleted meanwhile: leave no trace
                if job is not None and not recorded:
                    recorded.append(state)
                    record_end(job.connection, folder, stored, "cancelled", None, None)
                return status
            if (folder / STATUS_FILE).is_file() and state != "succeeded":
                old = _read_json(folder / STATUS_FILE) or {}
                if old.get("status") == "cancelled":
                    return old
            write_json_atomic(folder / STATUS_FILE, status)
            meta.update(state=state, error=error)
            save_meta()
            if job is not None and not recorded:
                recorded.append(state)
                record_end(job.connection, folder, stored, state, error,
                           time.time() - started)
            return status

    watcher = _CancelWatcher(job, folder, lambda: finish("cancelled")) if job else None

    def should_cancel() -> bool:
        return watcher is not None and (watcher.requested.is_set() or watcher.flagged())

    def on_progress(p: Any) -> None:
        from worker.engine.files import FILES

        meta.update(
            stage=p.stage, iteration=p.iteration, iterations=p.iterations,
            loss=None if p.loss is None else float(p.loss), elapsed_s=float(p.elapsed_s),
            eta_s=None if p.eta_s is None else float(p.eta_s),
            percent=round(100.0 * float(p.fraction), 1),
            final_files=[FILES[k] for k in p.files], figures=p.figures,
        )
        save_meta()

    if watcher is not None:
        watcher.start()
    try:
        # Imported here, in the work horse, never in the forking parent (see module doc).
        from worker.engine.design import Cancelled, design
        from worker.engine.images import load_target
        from worker.engine.params import DesignParams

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
        if isinstance(exc, ValueError) or type(exc).__name__ == "CheckFailed":
            message = _one_line(exc)  # CheckFailed: names the files that are still good
        elif type(exc).__name__ == "JobTimeoutException":
            message = "The design took longer than the time limit; use a smaller preset"
        else:
            message = f"Internal error in the design worker ({type(exc).__name__}); see its log"
        log.exception("job %s failed: %s", folder.name, message)
        finish("failed", message, final_files=meta.get("final_files", []))
        raise
    finally:
        if watcher is not None:
            watcher.done.set()
    (folder / CHECKPOINT_FILE).unlink(missing_ok=True)  # only a stopped design resumes
    finish("succeeded", files=sorted(p.name for p in folder.iterdir() if p.is_file()))
    return {"status": "succeeded", "caustic": "caustic.png",
            "summary": {k: v for k, v in result.items() if isinstance(v, (int, float, str))}}
