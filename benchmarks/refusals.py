#!/usr/bin/env python
"""What a flood of refused uploads costs the API: memory and the answer time of others.

    REDIS_URL=redis://127.0.0.1:6379/N python benchmarks/refusals.py [--uploads 24]
        [--decode-concurrency 2]

Starts a real uvicorn (its own storage folder, queue ``bench-refusals``; the Redis database
given is flushed, so give it one of its own), fills one loopback address's anonymous quota,
then sends ``--uploads`` uploads at once from that address of a small PNG that declares
4096 x 4096 RGBA, while another address asks ``/api/options`` in a loop. It prints the
answers' codes, the API's peak RSS (VmHWM) and the slowest and median ``/api/options``.
``--decode-concurrency`` 24 with ``--fill 0`` (every upload admitted as far as the decode)
shows what the uploads would cost decoded all at once.
"""

from __future__ import annotations

import argparse
import io
import os
import statistics
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))


def main() -> None:
    import httpx
    import numpy as np
    from PIL import Image
    from redis import Redis

    from tests.conftest import free_port, target_png

    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--uploads", type=int, default=24)
    ap.add_argument("--decode-concurrency", type=int, default=1)
    ap.add_argument("--fill", type=int, default=None, help="jobs that fill the address's "
                    "quota first (default: the anonymous quota, 2)")
    a = ap.parse_args()
    url = os.environ.get("REDIS_URL")
    if not url:
        raise SystemExit("set REDIS_URL to a Redis database this may flush")
    Redis.from_url(url).flushdb()
    buf = io.BytesIO()
    Image.fromarray(np.full((4096, 4096, 4), 128, np.uint8), "RGBA").save(buf, "PNG")
    bomb = buf.getvalue()
    with tempfile.TemporaryDirectory(prefix="refusals-") as tmp:
        port = free_port()
        env = {**os.environ, "EDIBLE_CAUSTICS_STORAGE_DIR": tmp,
               "EDIBLE_CAUSTICS_QUEUE_NAME": "bench-refusals",
               "EDIBLE_CAUSTICS_DECODE_CONCURRENCY": str(a.decode_concurrency),
               "EDIBLE_CAUSTICS_ANONYMOUS_MAX_ACTIVE": "2"}
        proc = subprocess.Popen([sys.executable, "-m", "uvicorn", "app.main:app", "--host",
                                 "127.0.0.1", "--port", str(port), "--no-proxy-headers",
                                 "--log-level", "warning"], cwd=ROOT, env=env)
        base = f"http://127.0.0.1:{port}"
        try:
            deadline = time.monotonic() + 30
            while time.monotonic() < deadline:
                try:
                    if httpx.get(f"{base}/api/options", timeout=2).status_code == 200:
                        break
                except httpx.HTTPError:
                    time.sleep(0.2)

            def client(addr: str, timeout: float = 120) -> httpx.Client:
                return httpx.Client(base_url=base, timeout=timeout,
                                    transport=httpx.HTTPTransport(local_address=addr))

            def post(c: httpx.Client, image: bytes) -> int:
                return c.post("/api/jobs", data={"preset": "draft"},
                              files={"image": ("t.png", image, "image/png")}).status_code

            fill = 2 if a.fill is None else a.fill
            with client("127.0.0.7") as c:
                before = [post(c, target_png()) for _ in range(fill)]
            rss0 = _rss(proc.pid)
            codes: list[int] = []
            lat: list[float] = []

            def one() -> None:
                with client("127.0.0.7") as c:
                    codes.append(post(c, bomb))

            threads = [threading.Thread(target=one) for _ in range(a.uploads)]
            t0 = time.perf_counter()
            for t in threads:
                t.start()
            with client("127.0.0.8", timeout=30) as c:
                while any(t.is_alive() for t in threads):
                    s = time.perf_counter()
                    c.get("/api/options").raise_for_status()
                    lat.append(time.perf_counter() - s)
            for t in threads:
                t.join()
            wall = time.perf_counter() - t0
            print(f"filled quota: {before}; {a.uploads} uploads of {len(bomb) / 1e3:.0f} kB "
                  f"declaring 4096 x 4096 RGBA, decode_concurrency {a.decode_concurrency}")
            print(f"answers: {sorted(codes)}")
            print(f"all answered in {wall:.2f} s; API RSS before {rss0:.0f} MB, peak "
                  f"{_peak(proc.pid):.0f} MB")
            print(f"/api/options meanwhile: {len(lat)} answers, median "
                  f"{statistics.median(lat) * 1e3:.0f} ms, slowest {max(lat) * 1e3:.0f} ms")
        finally:
            proc.terminate()
            proc.wait(10)


def _rss(pid: int, field: str = "VmRSS:") -> float:
    for line in open(f"/proc/{pid}/status"):
        if line.startswith(field):
            return int(line.split()[1]) / 1024
    return float("nan")


def _peak(pid: int) -> float:
    return _rss(pid, "VmHWM:")


if __name__ == "__main__":
    main()
