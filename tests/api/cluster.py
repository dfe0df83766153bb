"""The distributed set-up as processes on this machine, for the fault tests and
``benchmarks/soak.py``: SeaweedFS (S3, signed requests), an API (uvicorn) and workers
(``python -m worker.service worker``), each worker with its own storage and scratch folder,
all on one Redis. Every process has a session of its own, so a fault can SIGKILL one
process (or a worker with its work horse) and nothing else."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
import uuid
from dataclasses import dataclass, field
from pathlib import Path

from tests.api import seaweed
from tests.conftest import ROOT, free_port

PRESET = {"shape": "hemisphere", "preset": "draft", "size_mm": "60", "printer": "fdm-0.1"}


def alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    try:
        return Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0] != "Z"
    except OSError:
        return False


def _up(base: str) -> bool:
    import httpx

    try:
        return httpx.get(f"{base}/api/options", timeout=2).status_code == 200
    except httpx.HTTPError:
        return False


@dataclass
class Cluster:
    root: Path
    redis_url: str
    extra_env: dict[str, str] = field(default_factory=dict)
    s3: object = None
    prefix: str = ""
    api: subprocess.Popen | None = None
    base: str = ""
    workers: dict[str, subprocess.Popen] = field(default_factory=dict)
    logs: list = field(default_factory=list)

    def start_s3(self) -> None:
        if self.s3 is None:
            self.s3 = seaweed.start(self.root / "seaweedfs")
            self.prefix = f"t-{uuid.uuid4().hex[:8]}"
        else:  # again, on the same ports and data
            from worker.s3server import start_seaweedfs

            old = self.s3
            self.s3 = start_seaweedfs(old.root, old.bucket, old.access_key, old.secret_key,
                                      ports=old.ports)
            self.s3.env["AWS_SHARED_CREDENTIALS_FILE"] = old.env["AWS_SHARED_CREDENTIALS_FILE"]

    def kill_s3(self) -> None:
        os.killpg(self.s3.proc.pid, signal.SIGKILL)
        self.s3.proc.wait(10)

    def env(self, **extra: str) -> dict[str, str]:
        env = {k: v for k, v in os.environ.items()
               if not k.startswith(("AWS_", "EDIBLE_CAUSTICS_", "REDIS_URL"))}
        env.update(self.s3.env, REDIS_URL=self.redis_url, PYTHONUNBUFFERED="1",
                   EDIBLE_CAUSTICS_STORAGE_URL=f"s3://{self.s3.bucket}/{self.prefix}",
                   EDIBLE_CAUSTICS_QUEUE_NAME="faults",
                   EDIBLE_CAUSTICS_STORAGE_DIR=str(self.root / "api"), **self.extra_env)
        env.update(extra)
        return env

    def _log(self, name: str):
        fh = open(self.root / f"{name}.log", "ab")
        self.logs.append(fh)
        return fh

    def start_api(self) -> str:
        port = free_port()
        log = self._log("api")
        self.api = subprocess.Popen(
            [sys.executable, "-m", "uvicorn", "app.main:app", "--host", "127.0.0.1", "--port",
             str(port), "--log-level", "warning"], cwd=ROOT, env=self.env(), stdout=log,
            stderr=subprocess.STDOUT, start_new_session=True)
        self.base = f"http://127.0.0.1:{port}"
        deadline = time.monotonic() + 60
        while not _up(self.base):
            if time.monotonic() > deadline or self.api.poll() is not None:
                raise RuntimeError("the API did not come up; see " + str(self.root / "api.log"))
            time.sleep(0.2)
        return self.base

    def scratch(self, name: str) -> Path:
        return self.root / f"{name}-scratch"

    def start_worker(self, name: str) -> subprocess.Popen:
        log = self._log(f"worker-{name}")
        p = subprocess.Popen([sys.executable, "-m", "worker.service", "worker"], cwd=ROOT,
                             env=self.env(EDIBLE_CAUSTICS_STORAGE_DIR=str(self.root / name),
                                          EDIBLE_CAUSTICS_SCRATCH_DIR=str(self.scratch(name))),
                             stdout=log, stderr=subprocess.STDOUT, start_new_session=True)
        self.workers[name] = p
        return p

    def kill_worker(self, name: str, horse_pid: int | None = None) -> None:
        """SIGKILL worker ``name`` (its session) and, when given, its work horse (which RQ
        puts in a process group of its own)."""
        p = self.workers[name]
        os.killpg(p.pid, signal.SIGKILL)
        if horse_pid is not None:
            try:
                os.kill(horse_pid, signal.SIGKILL)
            except ProcessLookupError:
                pass
        p.wait(10)

    def bucket_keys(self) -> list[str]:
        return seaweed.keys(self.s3, self.prefix + "/")

    def scratch_bytes(self) -> int:
        total = 0
        for name in self.workers:
            d = self.scratch(name)
            if d.is_dir():
                total += sum(f.stat().st_size for f in d.rglob("*") if f.is_file())
        return total

    def stop(self) -> None:
        procs = [*self.workers.values(), self.api]
        for p in procs:
            if p is not None and p.poll() is None:
                try:
                    os.killpg(p.pid, signal.SIGTERM)
                except ProcessLookupError:
                    pass
        for p in procs:
            if p is None:
                continue
            try:
                p.wait(10)
            except subprocess.TimeoutExpired:
                os.killpg(p.pid, signal.SIGKILL)
                p.wait(5)
        if self.s3 is not None:
            self.s3.stop()
        for fh in self.logs:
            fh.close()

    def tail(self, name: str, chars: int = 3000) -> str:
        p = self.root / f"{name}.log"
        return p.read_text(errors="replace")[-chars:] if p.is_file() else ""
