"""A worker's scratch folder, mirrored into the job storage as the design writes it.

The engine writes only into a local folder (``design(..., out_dir)``); ``Uploader`` copies
the job files (``worker.engine.files``: the one list) and the checkpoint into the storage
whenever they appear or change: a background thread looks at most once a second, or when
poked by a progress report, and ``finish`` uploads whatever is left before the job is
recorded as ended. The engine writes every file through a temporary name and a rename, so a
file is read whole; a changed one (size or mtime) is sent again. Mitsuba-free.
"""

from __future__ import annotations

import logging
import os
import threading
import time
from pathlib import Path

from app.core.storage import JobStorage
from worker.engine.files import MEDIA_TYPES

log = logging.getLogger(__name__)


class Uploader(threading.Thread):
    def __init__(self, storage: JobStorage, job_id: str, scratch: Path,
                 extra: tuple[str, ...] = (), interval_s: float = 1.0) -> None:
        super().__init__(name=f"uploader-{job_id[:8]}", daemon=True)
        self.storage, self.job_id, self.scratch = storage, job_id, Path(scratch)
        self.names = frozenset(MEDIA_TYPES) | frozenset(extra)
        self.interval_s = interval_s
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
        while not self.stopping.is_set():
            self.wake.wait(self.interval_s)
            self.wake.clear()
            if self.stopping.is_set():
                return
            try:
                self.sync()
            except Exception as exc:  # noqa: BLE001 - storage trouble: the next round retries
                log.warning("job %s: upload failed, retrying: %s", self.job_id, exc)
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

    def finish(self, attempts: int = 4) -> None:
        """Stop the thread and upload everything that is left; raises if the storage keeps
        refusing (the job must not be recorded as succeeded without its files)."""
        self.stop()
        for i in range(attempts):
            try:
                self.sync()
                return
            except Exception as exc:  # noqa: BLE001
                if i == attempts - 1:
                    raise
                log.warning("job %s: final upload failed (%s); retrying", self.job_id, exc)
                time.sleep(2.0 * (i + 1))
