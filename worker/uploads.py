"""A worker's scratch folder, mirrored into the job storage as the design writes it.

The engine writes only into a local folder (``design(..., out_dir)``); ``Uploader`` copies
the job files (``worker.engine.files``: the one list) and the checkpoint into the storage
whenever they appear or change: a background thread looks at most once a second, or when
poked by a progress report, and ``finish`` uploads whatever is left before the job is
recorded as ended. While the storage is unreachable the thread backs off (1 s doubling to
10 s) and the design goes on in its scratch folder; ``finish`` waits for the store up to
``patience_s`` (a file is sent again until it is stored, so nothing made is lost). The
engine writes every file through a temporary name and a rename, so a file is read whole;
a changed one (size or mtime) is sent again. Mitsuba-free.
"""

from __future__ import annotations

import logging
import os
import threading
import time
from pathlib import Path

from core.storage import JobStorage
from worker.engine.files import MEDIA_TYPES

log = logging.getLogger(__name__)


class Uploader(threading.Thread):
    def __init__(self, storage: JobStorage, job_id: str, scratch: Path,
                 extra: tuple[str, ...] = (), interval_s: float = 1.0,
                 patience_s: float = 600.0) -> None:
        super().__init__(name=f"uploader-{job_id[:8]}", daemon=True)
        self.storage, self.job_id, self.scratch = storage, job_id, Path(scratch)
        self.names = frozenset(MEDIA_TYPES) | frozenset(extra)
        self.interval_s, self.patience_s = interval_s, patience_s
        self.sent: dict[str, tuple[int, int]] = {}  # name -> (size, mtime_ns) uploaded
        self.stored: dict[str, int] = {}  # name -> bytes stored (after gzip)
        self.plain: dict[str, int] = {}  # name -> bytes of the file itself
        self.lock = threading.Lock()
        self.wake = threading.Event()
        self.stopping = threading.Event()

    def poke(self) -> None:
        """Something may have changed: look soon (the thread looks at most once a second)."""
        self.wake.set()

    def run(self) -> None:
        backoff = 0.0
        while not self.stopping.is_set():
            self.wake.wait(self.interval_s)
            self.wake.clear()
            if self.stopping.is_set():
                return
            try:
                self.sync()
                backoff = 0.0
            except Exception as exc:  # noqa: BLE001 - storage trouble: the next round retries
                backoff = min(10.0, max(1.0, 2 * backoff))
                log.warning("job %s: upload failed, retrying in %g s: %s", self.job_id,
                            backoff, exc)
                self.stopping.wait(backoff)
            self.stopping.wait(self.interval_s)

    def sync(self) -> int:
        """Upload what is new or changed; returns how many files were sent."""
        sent = 0
        with self.lock:
            try:
                entries = [e for e in os.scandir(self.scratch)
                           if e.name in self.names and e.is_file()]
            except FileNotFoundError:
                return 0
            for e in entries:
                try:
                    fh = open(e.path, "rb")
                except FileNotFoundError:
                    continue
                with fh:
                    st = os.fstat(fh.fileno())  # the file we read, even if renamed over
                    sig = (st.st_size, st.st_mtime_ns)
                    if self.sent.get(e.name) == sig:
                        continue
                    data = fh.read()
                self.stored[e.name] = self.storage.put(self.job_id, e.name, data,
                                                       MEDIA_TYPES.get(e.name))
                self.plain[e.name] = len(data)
                self.sent[e.name] = sig
                sent += 1
        return sent

    def stop(self) -> None:
        self.stopping.set()
        self.wake.set()
        if self.is_alive():
            self.join(timeout=120)

    def finish(self) -> None:
        """Stop the thread and upload everything that is left, retrying with backoff for
        up to ``patience_s``; raises if the storage still refuses then (the job must not be
        recorded as succeeded without its files)."""
        self.stop()
        deadline, delay = time.monotonic() + self.patience_s, 0.5
        while True:
            try:
                self.sync()
                return
            except Exception as exc:  # noqa: BLE001
                if time.monotonic() + delay > deadline:
                    raise
                log.warning("job %s: final upload failed (%s); retrying in %g s",
                            self.job_id, exc, delay)
                time.sleep(delay)
                delay = min(2 * delay, 10.0)
