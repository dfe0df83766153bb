"""The RQ adapter: one job = one design in a local scratch folder, its files in the storage.

The API stores ``upload.<ext>`` and ``params.json`` under the job's id in the job storage
(``core.storage``: a folder, or an S3 bucket) and enqueues ``"worker.jobs.run_design"``
by name with the job's id: no path travels through the queue. ``run_design`` fetches the
inputs (and a checkpoint, when the job resumes after its worker died, maybe on another
machine) into ``<scratch>/<job id>/``, calls the engine there, uploads the files as they
appear (``worker.uploads``), reports progress into ``job.meta`` and writes ``status.json``
when it ends, so a finished job is still listed after Redis has forgotten it.

Redis is a convenience to a running design, not a lifeline: progress writes and the cancel
check are best-effort, so a design rides through a Redis outage and ``status.json`` tells
how it ended. An unreachable job storage is waited out the same way: the job's own storage
calls retry with backoff (``core.storage.Patient``, ``EDIBLE_CAUSTICS_STORAGE_PATIENCE_S``)
and the uploads are sent again once the store is back. Nothing of a job stays in a scratch
folder: a design that ends removes its own, and a worker sweeps those of dead work horses
(``sweep_scratch``). A watcher thread stops a cancelled design within seconds at any stage,
also inside a long render that never returns to the iteration loop.

This module imports nothing heavy at import time: the engine (and with it Mitsuba / Dr.Jit,
whose thread pool does not survive ``fork``) is imported inside ``run_design``, in the work
horse. The file and key names the API shares with it, and the bookkeeping when a job ends,
are ``core.contract``.
"""

from __future__ import annotations

import logging
import os
import shutil
import socket
import threading
import time
from pathlib import Path
from typing import Any

from core.contract import PARAMS_FILE, STATUS_FILE, cancel_key, record_end, upload_name

log = logging.getLogger(__name__)

CHECKPOINT_FILE = "checkpoint.npz"  # in the job's storage: a killed design resumes from it
CANCEL_GRACE_S = 2.0  # the design's own between-iterations check gets this long first
OWNER_FILE = ".owner"  # in a scratch folder: "<host> <pid>" of the work horse designing there


def _one_line(exc: BaseException) -> str:
    text = " ".join(str(exc).split()) or type(exc).__name__
    return text[:500]


class _CancelWatcher(threading.Thread):
    """Polls the cancel flag (and, every ``exists_every`` polls, the job's params.json in the
    storage: a deleted job stops too), and ends the work horse, leaving its scratch folder
    empty, when its worker process has died or the job was handed to another worker (its
    registry entry expired while this worker could not beat): one design runs a job at a
    time. Once the flag is set, the design's own check gets ``CANCEL_GRACE_S``; if the work
    horse is still busy then (in a long render, the mesh export, the OT start), the watcher
    records the job as cancelled, removes its checkpoint and scratch folder, and asks this
    job's RQ worker to stop it (``send_stop_job_command``: the job ends STOPPED, never
    re-queued)."""

    def __init__(self, job: Any, storage: Any, job_id: str, on_hard_stop: Any,
                 interval_s: float = 0.5, exists_every: int = 1, scratch: Path | None = None,
                 owner_every: int = 4):
        super().__init__(name="cancel-watcher", daemon=True)
        self.job, self.storage, self.job_id = job, storage, job_id
        self.scratch, self.owner_every = scratch, owner_every
        self.worker_name = getattr(job, "worker_name", None)
        self.on_hard_stop = on_hard_stop
        self.interval_s, self.exists_every, self.polls = interval_s, exists_every, 0
        self.requested = threading.Event()
        self.done = threading.Event()

    def flagged(self, storage_too: bool = False) -> bool:
        """The cancel flag is set (or, with ``storage_too``, the job is deleted)."""
        from redis.exceptions import RedisError

        if storage_too:
            try:
                if not self.storage.exists(self.job_id, PARAMS_FILE):
                    return True
            except Exception:  # noqa: BLE001 - storage unreachable: keep designing
                pass
        try:
            return bool(self.job.connection.exists(cancel_key(self.job.id)))
        except RedisError:
            return False  # Redis down: keep designing

    def taken_over(self) -> bool:
        """RQ's record says another worker runs this job now (or it was re-queued)."""
        from redis.exceptions import RedisError

        if not self.worker_name:
            return False
        try:
            state, worker = self.job.connection.hmget(self.job.key, "status", "worker_name")
        except RedisError:
            return False
        state = state.decode() if state else None
        worker = worker.decode() if worker else None
        return (state in ("queued", "scheduled") or
                (state == "started" and worker not in (None, self.worker_name)))

    def _leave(self, why: str, code: int) -> None:
        log.warning("job %s: %s; stopping its design here", self.job_id, why)
        if self.scratch is not None:
            shutil.rmtree(self.scratch, ignore_errors=True)
        os._exit(code)

    def run(self) -> None:
        parent = os.getppid()
        while not self.done.wait(self.interval_s):
            self.polls += 1
            if os.getppid() != parent:
                # The worker that forked us is gone (killed with its machine's share of
                # processes, say): its job is re-queued for another worker, so this horse
                # must not go on designing it beside that one.
                self._leave("the worker process died", 1)
            if self.polls % self.owner_every == 0 and self.taken_over():
                # exit 0: our worker (alive but slow to beat) must not count this as a
                # failure of the job that another worker now runs
                self._leave("another worker has taken this job over", 0)
            if self.flagged(storage_too=self.polls % self.exists_every == 0):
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


def run_design(job_ref: str) -> dict[str, Any]:
    """Run the design of job ``job_ref`` (its id; a job folder's path, as older APIs sent,
    names the same job); return a small JSON-able summary.

    Ends in one of three ways, each recorded in ``status.json`` and ``job.meta['state']``:
    succeeded (returns), cancelled (returns, ``state == 'cancelled'``, or the work horse is
    stopped by its worker when the design did not stop by itself), failed (raises, with a
    one-line reason in ``meta['error']``; the traceback goes to the worker's log only).
    A failure never retries: only a work horse that died (SIGKILL, OOM, its worker gone) is
    re-queued by RQ's ``Retry``, and the new run, on whichever worker takes it, resumes
    from the ``checkpoint.npz`` uploaded to the storage.
    """
    from redis.exceptions import RedisError
    from rq import get_current_job

    from core.config import get_settings
    from core.storage import Patient, storage_for
    from worker.uploads import Uploader

    settings = get_settings()
    raw_storage = storage_for(settings)
    # Every call of the job's own waits out a storage outage (within the patience); the
    # watcher and the progress reports use the store as it is and carry on without it.
    storage: Any = Patient(raw_storage, settings.storage_patience_s)
    job_id = Path(job_ref).name
    job = get_current_job()
    meta: dict[str, Any] = job.meta if job is not None else {}
    stored = storage.get_json(job_id, PARAMS_FILE)
    if stored is None:
        message = (f"The job's files are not in this worker's storage ({storage.where(job_id)}):"
                   " the API and its workers must use the same EDIBLE_CAUSTICS_STORAGE_URL")
        log.error("job %s: %s", job_id, message)
        meta.update(state="failed", error=message)
        if job is not None:
            job.retries_left = 0
            job.save_meta()
        raise RuntimeError(message)
    ended = storage.get_json(job_id, STATUS_FILE)
    if ended is not None and ended.get("status") in ("succeeded", "cancelled"):
        # Re-queued after it had ended (its worker died while telling Redis): nothing to do.
        return {"status": ended["status"]}
    # RQ decrements retries_left each time it re-queues a job whose work horse died.
    retries = int(meta.get("kill_retries", 0))
    left = job.retries_left if job is not None and job.retries_left is not None else retries
    attempt = 1 + max(0, retries - left)
    started = time.time()
    ran_on = {"host": socket.gethostname(), "queue": job.origin if job is not None else None,
              "worker": job.worker_name if job is not None else None,
              "variant": os.environ.get("EDIBLE_CAUSTICS_VARIANT") or None}
    meta.update(state="running", stage="start", attempt=attempt, pid=os.getpid(),
                started_at=started, error=None, ran_on=ran_on)
    if attempt > 1:  # on_progress says from where, once the design has read its checkpoint
        meta["notice"] = "The worker stopped during this design; it started again"
    last_warning = [0.0]

    def save_meta() -> None:
        if job is None:
            return
        try:
            job.save_meta()
        except RedisError as exc:  # best-effort: the design goes on without Redis
            if time.monotonic() - last_warning[0] > 30:
                last_warning[0] = time.monotonic()
                log.warning("job %s: progress not saved (Redis: %s)", job_id, exc)

    save_meta()
    finished = threading.Lock()
    recorded: list[str] = []

    def finish(state: str, error: str | None = None, **extra: Any) -> dict[str, Any]:
        with finished:
            status = {"status": state, "error": error, "finished_at": time.time(),
                      "attempt": attempt, "ran_on": ran_on, **extra}
            if not storage.exists(job_id, PARAMS_FILE):  # deleted meanwhile: leave no trace
                uploader.stop()
                storage.delete_job(job_id)  # what the uploader sent after the API deleted
                if job is not None and not recorded:
                    recorded.append(state)
                    record_end(job.connection, raw_storage, job_id, stored, "cancelled",
                               None, None)
                return status
            if state != "succeeded":
                old = storage.get_json(job_id, STATUS_FILE) or {}
                if old.get("status") == "cancelled":
                    return old
            storage.put_json(job_id, STATUS_FILE, status)
            meta.update(state=state, error=error)
            save_meta()
            if job is not None and not recorded:
                recorded.append(state)
                record_end(job.connection, storage, job_id, stored, state, error,
                           time.time() - started)
            return status

    scratch = settings.effective_scratch_dir / job_id
    uploader = Uploader(raw_storage, job_id, scratch, extra=(CHECKPOINT_FILE,),
                        patience_s=settings.storage_patience_s)

    def hard_stop() -> None:
        """Cancelled while busy: record it, and leave nothing behind before the horse is
        stopped (the checkpoint, the scratch folder)."""
        uploader.stop()
        finish("cancelled")
        discard(True)

    watcher = (_CancelWatcher(job, raw_storage, job_id, hard_stop,
                              exists_every=1 if storage.kind == "local" else 6,
                              scratch=scratch)
               if job else None)

    def should_cancel() -> bool:
        return watcher is not None and (watcher.requested.is_set() or watcher.flagged())

    def on_progress(p: Any) -> None:
        from worker.engine.files import FILES

        final = [FILES[k] for k in p.files]
        if len(final) > len(meta.get("final_files") or ()):
            # files just became final: store them before the status offers them
            try:
                uploader.sync()
            except Exception as exc:  # noqa: BLE001 - offered once the uploader has them
                log.warning("job %s: final files not stored yet: %s", job_id, exc)
                final = list(meta.get("final_files") or [])
        resumed = (p.figures or {}).get("resumed_from_iteration")
        if attempt > 1 and resumed is not None:
            meta["notice"] = ("The worker stopped during this design; it resumed from its "
                              f"checkpoint at iteration {resumed}")
        meta.update(
            stage=p.stage, iteration=p.iteration, iterations=p.iterations,
            loss=None if p.loss is None else float(p.loss), elapsed_s=float(p.elapsed_s),
            eta_s=None if p.eta_s is None else float(p.eta_s),
            percent=round(100.0 * float(p.fraction), 1),
            final_files=final, figures=p.figures,
        )
        save_meta()
        uploader.poke()

    def discard(checkpoint: bool) -> None:
        """Drop the scratch folder (and the stored checkpoint: only a killed design resumes)."""
        shutil.rmtree(scratch, ignore_errors=True)
        if checkpoint:
            try:
                storage.delete(job_id, CHECKPOINT_FILE)
            except Exception as exc:  # noqa: BLE001 - the reaper deletes it with the job
                log.warning("job %s: checkpoint not deleted: %s", job_id, exc)

    if watcher is not None:
        watcher.start()
    try:
        _prepare_scratch(settings, storage, job_id, scratch)
        uploader.start()
        # Imported here, in the work horse, never in the forking parent (see module doc).
        from worker.engine.design import Cancelled, design
        from worker.engine.images import load_target
        from worker.engine.params import DesignParams

        params = DesignParams.model_validate(stored["params"])
        from worker.engine.tag import design_target

        name = upload_name(storage.names(job_id))  # none for a tag alone
        target = design_target(load_target(scratch / name) if name else None, params)
        if should_cancel():
            uploader.stop()
            discard(True)
            return finish("cancelled")
        try:
            result = design(target, params, scratch, on_progress=on_progress,
                            should_cancel=should_cancel)
        except Cancelled:
            log.info("job %s cancelled", job_id)
            uploader.stop()
            discard(True)
            return finish("cancelled")
        ran_on["variant"] = (result.get("engine") or {}).get("variant") or ran_on["variant"]
        meta["ran_on"] = ran_on
        (scratch / CHECKPOINT_FILE).unlink(missing_ok=True)  # only a stopped design resumes
        uploader.finish()  # every file is stored before the job counts as succeeded
        # (waiting up to the patience for a store that is down)
    except BaseException as exc:
        # Not retried: RQ's Retry is meant for a work horse that died, not for an error.
        if job is not None:
            job.retries_left = 0
        if isinstance(exc, ValueError) or type(exc).__name__ == "CheckFailed":
            message = _one_line(exc)  # CheckFailed: names the files that are still good
        elif type(exc).__name__ == "JobTimeoutException":
            message = "The design took longer than the time limit; use a smaller preset"
        elif type(exc).__name__ == "StorageUnavailable":
            message = (f"The job storage stayed unreachable for more than "
                       f"{settings.storage_patience_s:g} s; submit the design again")
        else:
            message = f"Internal error in the design worker ({type(exc).__name__}); see its log"
        log.exception("job %s failed: %s", job_id, message)
        uploader.stop()
        kept = list(meta.get("final_files") or [])
        if kept:  # the files that were final before the failure stay good: store them
            try:
                uploader.sync()
            except Exception as exc:  # noqa: BLE001 - then none of them is kept
                log.warning("job %s: final files not stored: %s", job_id, exc)
                kept = []
        discard(True)
        finish("failed", message, final_files=kept)
        raise
    finally:
        if watcher is not None:
            watcher.done.set()
    discard(True)
    files = sorted(n for n in storage.names(job_id) if n in uploader.names)
    finish("succeeded", files=files, stored_at=storage.where(job_id),
           stored_bytes=sum(uploader.stored.values()), file_bytes=sum(uploader.plain.values()))
    return {"status": "succeeded", "caustic": "caustic.png",
            "summary": {k: v for k, v in result.items() if isinstance(v, (int, float, str))}}


STALE_SCRATCH_S = 24 * 3600


def _pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    try:  # a zombie is dead too
        return Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0] != "Z"
    except OSError:
        return True


def sweep_scratch(root: Path, keep: Path | None = None) -> list[str]:
    """Remove the scratch folders under ``root`` whose work horse (``OWNER_FILE``: this host,
    a pid) is gone: left by a horse or worker that was killed. Folders of other hosts (a
    shared disk) and of live horses stay. Returns the removed folders' names."""
    host, gone = socket.gethostname(), []
    try:
        entries = list(root.iterdir())
    except OSError:
        return gone
    for d in entries:
        if d == keep or not d.is_dir():
            continue
        try:
            owner_host, pid = (d / OWNER_FILE).read_text().split()
        except (OSError, ValueError):
            continue  # no marker: the day-old rule (_prepare_scratch) takes it
        if owner_host == host and not _pid_alive(int(pid)):
            shutil.rmtree(d, ignore_errors=True)
            gone.append(d.name)
    return gone


def _prepare_scratch(settings: Any, storage: Any, job_id: str, scratch: Path) -> None:
    """Fill ``scratch`` with the job's inputs: the uploaded image and, when the storage has
    one, the checkpoint of an earlier attempt (it wins over a local leftover). Refuses (a
    ValueError for the user) when the scratch disk is nearly full; removes other jobs'
    scratch folders untouched for a day (left by a killed worker)."""
    root = scratch.parent
    root.mkdir(parents=True, exist_ok=True)
    now = time.time()
    for d in root.iterdir():
        try:
            if d != scratch and d.is_dir() and d.stat().st_mtime < now - STALE_SCRATCH_S:
                shutil.rmtree(d, ignore_errors=True)
        except OSError:
            pass
    if shutil.disk_usage(root).free < settings.min_free_bytes:
        raise ValueError("The design worker's scratch disk is nearly full; try again later")
    sweep_scratch(root, keep=scratch)
    scratch.mkdir(exist_ok=True)
    (scratch / OWNER_FILE).write_text(f"{socket.gethostname()} {os.getpid()}")
    name = upload_name(storage.names(job_id))
    if name is None:  # a tag alone has no image (its params.json says so)
        if not (storage.get_json(job_id, PARAMS_FILE) or {}).get("params", {}).get("tag"):
            raise ValueError("The job's uploaded image is missing; submit it again")
    elif not storage.fetch(job_id, name, scratch / name):
        raise ValueError("The job's uploaded image is missing; submit it again")
    if storage.fetch(job_id, CHECKPOINT_FILE, scratch / CHECKPOINT_FILE):
        log.info("job %s: resuming from the stored checkpoint", job_id)
