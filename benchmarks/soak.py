"""Soak the distributed set-up with drafts and faults (issue 26), and print what happened.

The set-up is the one a bakery runs on several machines, here as processes: one
redis-server with its append-only file on (a free port), SeaweedFS as S3 with signed
requests, one API (uvicorn), two workers (``python -m worker.service worker``, each with
its own storage and scratch folder) and an API key. N drafts are sent at once, 8 clients
(each a process of its own, as phones are) poll every job in turn (about 26 requests a
second), and five faults are injected once each, while a job runs, in an order and at
moments drawn from ``--seed``:

- ``horse``: SIGKILL of a busy work horse;
- ``worker``: SIGKILL of a busy worker and its horse, the worker restarted after 5 s;
- ``redis``: SIGKILL of redis-server, restarted after 5 s (its AOF brings the jobs back);
- ``s3``: SIGKILL of SeaweedFS, restarted after 5 s on the same ports and data;
- ``sigterm``: SIGTERM of a busy worker (it finishes its job and leaves; restarted then).

A fault's window runs from its injection until /api/health says ``ok`` with both workers
again; a poll that overlaps it counts inside. Each client's first request (its connection
set-up) is not counted. The report gives throughput, the jobs' ends and failures, the
polls' codes and percentiles outside and inside the windows (and the slowest outside),
connection errors, each fault's effect (the
jobs it touched, how they ended, the time until such a job ran again, until health said
ok), and, after every job is deleted, the objects and bytes left in the bucket and in the
workers' scratch folders. ``--out`` writes it as JSON.

    .venv/bin/python benchmarks/soak.py [--jobs 30] [--seed 7] [--out results.json]
"""

from __future__ import annotations

import argparse
import json
import os
import random
import shutil
import signal
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

FAULTS = ("horse", "worker", "redis", "s3", "sigterm")
ENDED = ("succeeded", "failed", "cancelled")


def _pct(values: list[float], q: float) -> float | None:
    if not values:
        return None
    v = sorted(values)
    return round(v[min(len(v) - 1, int(q * len(v)))], 1)


class Redis:
    """redis-server with AOF on a fixed port and folder (so a restart finds its data)."""

    def __init__(self, root: Path, port: int) -> None:
        self.root, self.port = root, port
        self.proc: subprocess.Popen | None = None

    def start(self) -> None:
        self.root.mkdir(parents=True, exist_ok=True)
        exe = shutil.which("redis-server") or str(Path(sys.executable).parent / "redis-server")
        self.proc = subprocess.Popen(
            [exe, "--port", str(self.port), "--bind", "127.0.0.1", "--dir", str(self.root),
             "--appendonly", "yes", "--appendfsync", "everysec", "--save", ""],
            stdout=open(self.root / "redis.log", "ab"), stderr=subprocess.STDOUT,
            start_new_session=True)
        from redis import Redis as Client

        deadline = time.monotonic() + 30
        while time.monotonic() < deadline:
            try:
                if Client(port=self.port, socket_connect_timeout=1).ping():
                    return
            except Exception:  # noqa: BLE001 - still loading
                pass
            time.sleep(0.1)
        raise RuntimeError("redis-server did not come up")

    def kill(self) -> None:
        self.proc.kill()
        self.proc.wait(10)

    @property
    def url(self) -> str:
        return f"redis://127.0.0.1:{self.port}/0"


class Soak:
    def __init__(self, args: argparse.Namespace) -> None:
        from tests.api.cluster import Cluster
        from tests.conftest import free_port

        self.args = args
        self.rng = random.Random(args.seed)
        self.tmp = Path(tempfile.mkdtemp(prefix="ec-soak-"))
        self.redis = Redis(self.tmp / "redis", free_port())
        self.c = Cluster(self.tmp, self.redis.url, extra_env={
            "EDIBLE_CAUSTICS_WORKER_NICE": str(args.worker_nice)})
        self.t0 = time.time()
        self.poll_procs: list[subprocess.Popen] = []
        self.jobs: dict[str, dict] = {}  # id -> {"auth":..., "states": [...], ...}
        self.polls: list[tuple[float, float, int, str]] = []  # (t, ms, code, what)
        self.health: list[tuple[float, int, dict]] = []
        self.windows: list[dict] = []
        self.stop = threading.Event()
        self.extra = 0  # drafts sent beyond --jobs so that each fault meets a running job
        self.lock = threading.Lock()

    # ---- the set-up ---------------------------------------------------------------------
    def start(self) -> None:
        from core import keys

        self.redis.start()
        self.c.start_s3()
        (self.tmp / "api").mkdir(parents=True, exist_ok=True)
        self.key = keys.create(self.tmp / "api", "soak", max_active=self.args.jobs + 5)
        self.c.start_api()
        self.c.start_worker("a")
        self.c.start_worker("b")
        self._wait(lambda: self._health_now().get("workers") == 2, 90, "two live workers")

    def _health_now(self) -> dict:
        import httpx

        try:
            return httpx.get(f"{self.c.base}/api/health", timeout=10).json()
        except Exception:  # noqa: BLE001
            return {}

    @staticmethod
    def _wait(pred, timeout_s: float, what: str):
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            v = pred()
            if v:
                return v
            time.sleep(0.25)
        raise RuntimeError(f"timed out after {timeout_s:g} s waiting for {what}")

    def now(self) -> float:
        return time.time() - self.t0  # the wall clock: the pollers' processes share it

    # ---- load ---------------------------------------------------------------------------
    def submit_all(self) -> None:
        import httpx

        from tests.api.cluster import PRESET
        from tests.conftest import target_png

        image = target_png()
        headers = {"Authorization": f"Bearer {self.key}"}

        self._submit_one = lambda i: one(i)

        def one(i: int) -> None:
            for _ in range(20):
                try:
                    r = httpx.post(f"{self.c.base}/api/jobs", data=PRESET, headers=headers,
                                   files={"image": (f"j{i}.png", image, "image/png")},
                                   timeout=60)
                except httpx.HTTPError:
                    time.sleep(1)
                    continue
                if r.status_code == 202:
                    job_id = r.json()["id"]
                    with self.lock:
                        self.jobs[job_id] = {"submitted": self.now(), "states": {},
                                             "attempts": 1, "last": None}
                        with (self.tmp / "ids.txt").open("a") as fh:
                            fh.write(job_id + "\n")
                    return
                time.sleep(float(r.headers.get("retry-after", 1)))
            raise RuntimeError(f"submission {i} refused: {r.status_code} {r.text}")

        threads = [threading.Thread(target=one, args=(i,)) for i in range(self.args.jobs)]
        for t in threads:
            t.start()
        for t in threads:
            t.join()

    def start_pollers(self) -> None:
        """The polling clients, each a process of its own (as the phones of real users are):
        their timings are not held up by this process's submissions and fault injection,
        which share one interpreter lock. Each writes a line a poll; ``tail_polls`` reads
        them back."""
        self.poll_procs = [
            subprocess.Popen([sys.executable, __file__, "--poller", str(k), self.c.base,
                              str(self.tmp / "ids.txt"), str(self.tmp / f"polls-{k}.jsonl"),
                              str(self.args.poll_interval)],
                             env={**os.environ, "SOAK_KEY": self.key, "SOAK_T0": repr(self.t0)})
            for k in range(self.args.clients)]

    def tail_polls(self) -> None:
        offsets = dict.fromkeys(range(self.args.clients), 0)
        while True:
            stopping = self.stop.is_set()
            for k in offsets:
                path = self.tmp / f"polls-{k}.jsonl"
                if not path.exists():
                    continue
                with path.open("rb") as fh:
                    fh.seek(offsets[k])
                    chunk = fh.read()
                end = chunk.rfind(b"\n") + 1
                offsets[k] += end
                for line in chunk[:end].splitlines():
                    t, ms, code, what, job_id, info = json.loads(line)
                    if info is not None:
                        rec = self.jobs[job_id]
                        rec["last"] = info
                        rec["states"].setdefault(info["status"], t)
                        rec["attempts"] = max(rec["attempts"], int(info.get("attempt") or 1))
                    with self.lock:
                        self.polls.append((t, ms, code, what))
            if stopping:
                return
            time.sleep(0.2)

    def health_watch(self) -> None:
        import httpx

        while not self.stop.is_set():
            t = self.now()
            try:
                r = httpx.get(f"{self.c.base}/api/health", timeout=10)
                self.health.append((t, r.status_code, r.json()))
            except Exception as exc:  # noqa: BLE001
                self.health.append((t, 0, {"error": str(exc)[:100]}))
            time.sleep(0.5)

    # ---- faults -------------------------------------------------------------------------
    def _running(self) -> list[tuple[str, dict]]:
        from redis import Redis as Client
        from rq.job import Job

        out = []
        conn = Client.from_url(self.redis.url, socket_connect_timeout=2)
        for job_id in list(self.jobs):
            try:
                job = Job.fetch(job_id, connection=conn)
            except Exception:  # noqa: BLE001
                continue
            if job.get_status() == "started" and job.meta.get("pid") and \
                    job.meta.get("stage") in ("optimize", "init", "export", "verify"):
                out.append((job_id, job.meta))
        return out

    def _worker_of(self, horse_pid: int) -> str | None:
        try:
            ppid = int(Path(f"/proc/{horse_pid}/stat").read_text().rsplit(")", 1)[1].split()[1])
        except OSError:
            return None
        return next((n for n, p in self.c.workers.items() if p.pid == ppid), None)

    def _healthy(self) -> bool:
        h = self._health_now()
        return h.get("status") == "ok" and h.get("workers") == 2

    def inject(self, fault: str) -> dict:
        import httpx

        from tests.api.cluster import alive

        def running():
            return [(j, m) for j, m in self._running() if self._worker_of(m["pid"])]

        target = None
        for _ in range(20):
            try:
                target = self._wait(running, 30, "a running job")
                break
            except RuntimeError:  # every job has ended: one more draft to fault
                self._submit_one(len(self.jobs))
                self.extra += 1
        if target is None:
            raise RuntimeError("no job ran for the fault")
        job_id, meta = self.rng.choice(target)
        horse = meta["pid"]
        name = self._worker_of(horse)
        touched = [j for j, _ in self._running()] if fault in ("redis", "s3") else [job_id]
        before = {j: self.jobs[j]["attempts"] for j in touched}
        w = {"fault": fault, "at": round(self.now(), 1), "worker": name, "touched": touched,
             "attempt_before": before}
        if fault == "horse":
            os.kill(horse, signal.SIGKILL)
        elif fault == "worker":
            self.c.kill_worker(name, horse)
            time.sleep(5)
            self.c.start_worker(name)
        elif fault == "redis":
            self.redis.kill()
            time.sleep(5)
            self.redis.start()
        elif fault == "s3":
            self.c.kill_s3()
            time.sleep(5)
            self.c.start_s3()
        elif fault == "sigterm":
            p = self.c.workers[name]
            os.killpg(p.pid, signal.SIGTERM)
            self._wait(lambda: p.poll() is not None, 600, "the SIGTERMed worker to leave")
            self.c.start_worker(name)
        if fault in ("horse", "worker"):
            killed = w["at"]

            def again():
                # The job itself, asked every quarter second: the pollers walk every job in
                # turn, so with 200 jobs they see this one only about once a minute.
                rec = self.jobs[job_id]
                try:
                    r = httpx.get(f"{self.c.base}/api/jobs/{job_id}", timeout=5,
                                  headers={"Authorization": f"Bearer {self.key}"})
                    if r.status_code == 200:
                        rec["attempts"] = max(rec["attempts"], int(r.json().get("attempt") or 1))
                        rec["last"] = r.json()
                except httpx.HTTPError:
                    pass
                info = rec["last"] or {}
                return (info.get("status") == "running" and rec["attempts"] > before[job_id]) \
                    or info.get("status") in ENDED
            try:
                self._wait(again, 120, "the killed job to run again")
                w["ran_again_after_s"] = round(self.now() - killed, 1)
            except RuntimeError:
                w["ran_again_after_s"] = None
            assert not alive(horse)
        self._wait(self._healthy, 300, "health ok with two workers")
        w["ok_after_s"] = round(self.now() - w["at"], 1)
        w["end"] = round(self.now(), 1)
        return w

    def run_faults(self) -> None:
        order = list(FAULTS)
        self.rng.shuffle(order)
        self.order = order
        for fault in order:
            time.sleep(self.rng.uniform(1.0, 5.0))  # the moment: a few seconds on
            w = self.inject(fault)
            self.windows.append(w)
            sys.stderr.write(f"{self.now():7.1f} s  {json.dumps(w)}\n")

    # ---- the run ------------------------------------------------------------------------
    def run(self) -> dict:
        import httpx

        self.start()
        self.start_pollers()
        threads = [threading.Thread(target=self.tail_polls, daemon=True),
                   threading.Thread(target=self.health_watch, daemon=True)]
        started = self.now()
        for t in threads:
            t.start()
        self.submit_all()
        self.submitted_at = self.now()
        faults = threading.Thread(target=self.run_faults)
        faults.start()

        def all_ended():
            return all((r["last"] or {}).get("status") in ENDED for r in self.jobs.values())

        self._wait(all_ended, self.args.timeout_s, "every job to end")
        faults.join(timeout=900)
        self._wait(all_ended, 600, "every job to end")
        ended_at = self.now()
        for p in self.poll_procs:
            p.terminate()
            p.wait(30)
        self.stop.set()
        for t in threads:
            t.join(timeout=30)

        headers = {"Authorization": f"Bearer {self.key}"}
        downloads_ok = 0
        succeeded = [j for j, r in self.jobs.items() if r["last"]["status"] == "succeeded"]
        for j in succeeded:
            ok = all(httpx.get(f"{self.c.base}/api/jobs/{j}/files/{n}", headers=headers,
                               timeout=60).status_code == 200 for n in ("jelly.stl", "mold.stl"))
            downloads_ok += ok
        for j in self.jobs:
            for _ in range(10):
                r = httpx.delete(f"{self.c.base}/api/jobs/{j}", headers=headers, timeout=60)
                if r.status_code in (204, 404):
                    break
                time.sleep(1)
        time.sleep(5)
        objects = self.c.s3.client().list_objects_v2(Bucket=self.c.s3.bucket,
                                                     Prefix=self.c.prefix + "/")
        left = objects.get("Contents", [])
        return self.report(started, ended_at, downloads_ok, left)

    def report(self, started: float, ended_at: float, downloads_ok: int, left: list) -> dict:
        def in_window(t: float, ms: float = 0.0) -> dict | None:
            """The fault window a poll overlaps (one sent just before a kill is inside)."""
            return next((w for w in self.windows if w["at"] <= t + ms / 1000 and t <= w["end"]),
                        None)

        outside = [ms for t, ms, code, _ in self.polls if in_window(t, ms) is None and code]
        inside = [ms for t, ms, code, _ in self.polls if in_window(t, ms) is not None and code]
        slowest_outside = sorted(((t, ms, code) for t, ms, code, _ in self.polls
                                  if in_window(t, ms) is None and code), key=lambda p: -p[1])[:10]
        codes: dict[str, int] = {}
        bad = []
        for t, _ms, code, what in self.polls:
            codes[str(code)] = codes.get(str(code), 0) + 1
            if code == 0 or (code >= 500 and (code != 503 or what.startswith("503 without"))):
                bad.append({"t": round(t, 1), "code": code, "what": what})
        ends: dict[str, int] = {}
        failures = []
        for j, r in self.jobs.items():
            st = r["last"]["status"]
            ends[st] = ends.get(st, 0) + 1
            if st != "succeeded":
                failures.append({"id": j, "status": st, "error": r["last"].get("error")})
        for w in self.windows:
            w["jobs"] = {j: {"status": self.jobs[j]["last"]["status"],
                             "attempts": self.jobs[j]["attempts"]} for j in w["touched"]}
            pc: dict[str, int] = {}
            for t, _ms, code, _ in self.polls:
                if w["at"] <= t <= w["end"]:
                    pc[str(code)] = pc.get(str(code), 0) + 1
            w["poll_codes"] = pc
            w["health_down_seen"] = sorted({
                k for t, _c, h in self.health if w["at"] <= t <= w["end"]
                for k in ("redis", "storage") if h.get(k) == "unreachable"})
        span = max(1e-9, ended_at - started)
        return {
            "jobs": self.args.jobs, "extra_jobs": self.extra, "clients": self.args.clients,
            "seed": self.args.seed, "worker_nice": self.args.worker_nice,
            "order": self.order, "cpus": os.cpu_count(),
            "load_at_end": round(os.getloadavg()[0], 1),
            "wall_s": round(span, 1), "jobs_per_min": round(60 * len(self.jobs) / span, 2),
            "ends": ends, "failures": failures,
            "downloads_ok": downloads_ok,
            "polls": len(self.polls), "poll_rate": round(len(self.polls) / span, 1),
            "poll_codes": codes, "bad_answers": bad[:50], "bad_answer_count": len(bad),
            "polls_outside_ms": {"n": len(outside), "p50": _pct(outside, 0.5),
                                 "p99": _pct(outside, 0.99),
                                 "max": _pct(outside, 1.0)},
            "slowest_outside": [{"t": round(t, 1), "ms": round(ms, 1), "code": code}
                                for t, ms, code in slowest_outside],
            "submitted_s": round(self.submitted_at - started, 1),
            "polls_inside_ms": {"n": len(inside), "p50": _pct(inside, 0.5),
                                "p99": _pct(inside, 0.99), "max": _pct(inside, 1.0)},
            "faults": self.windows,
            "left_after_delete": {"objects": len(left),
                                  "bytes": sum(int(o["Size"]) for o in left),
                                  "keys": [o["Key"] for o in left][:20],
                                  "scratch_bytes": self.c.scratch_bytes()},
        }

    def close(self) -> None:
        self.stop.set()
        for p in self.poll_procs:
            if p.poll() is None:
                p.kill()
        self.c.stop()
        if self.redis.proc is not None and self.redis.proc.poll() is None:
            self.redis.kill()
        if not self.args.keep:
            shutil.rmtree(self.tmp, ignore_errors=True)


def poller_main(k: int, base: str, ids_file: str, out_file: str, interval: float) -> int:
    """One polling client: every job in turn (client k starts at the k-th), one line a poll:
    [t, ms, code, what, job id, the answer (200) or null]."""
    import httpx

    t0 = float(os.environ["SOAK_T0"])
    signal.signal(signal.SIGTERM, lambda *_: sys.exit(0))
    ids: list[str] = []
    read_at = 0.0
    i = k
    with httpx.Client(timeout=30, headers={"Authorization": f"Bearer {os.environ['SOAK_KEY']}"}
                      ) as http, open(out_file, "w", buffering=1) as out:
        # One request first, not counted: the client's connection and httpx's own first-call
        # set-up (20-40 ms each, seen in every client's first poll).
        try:
            http.get(f"{base}/api/health")
        except httpx.HTTPError:
            pass
        while True:
            if time.monotonic() - read_at > 1.0:
                try:
                    ids = Path(ids_file).read_text().split()
                except OSError:
                    pass
                read_at = time.monotonic()
            if not ids:
                time.sleep(0.1)
                continue
            job_id = ids[i % len(ids)]
            i += 1
            t = time.time() - t0
            t1 = time.perf_counter()
            info = None
            try:
                r = http.get(f"{base}/api/jobs/{job_id}")
                code, what = r.status_code, ""
                if code == 200:
                    info = r.json()
                elif code >= 500:
                    what = r.text[:200]
                    if code == 503 and not r.headers.get("retry-after"):
                        what = "503 without Retry-After: " + what
            except httpx.HTTPError as exc:
                code, what = 0, f"{type(exc).__name__}: {exc}"[:200]
            ms = 1000 * (time.perf_counter() - t1)
            out.write(json.dumps([round(t, 3), round(ms, 2), code, what, job_id, info]) + "\n")
            time.sleep(max(0.0, interval - ms / 1000))


def main() -> int:
    if len(sys.argv) > 1 and sys.argv[1] == "--poller":
        k, base, ids_file, out_file, interval = sys.argv[2:7]
        return poller_main(int(k), base, ids_file, out_file, float(interval))
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--jobs", type=int, default=30)
    ap.add_argument("--clients", type=int, default=8)
    ap.add_argument("--poll-interval", type=float, default=0.3,
                    help="each client's pause between polls (8 clients: ~27/s)")
    ap.add_argument("--seed", type=int, default=26)
    ap.add_argument("--worker-nice", type=int, default=10, help="the workers' CPU niceness "
                    "(EDIBLE_CAUSTICS_WORKER_NICE)")
    ap.add_argument("--timeout-s", type=float, default=3600)
    ap.add_argument("--out", type=Path)
    ap.add_argument("--keep", action="store_true", help="keep the temporary folder (logs)")
    args = ap.parse_args()
    soak = Soak(args)
    try:
        result = soak.run()
    finally:
        sys.stderr.write(f"logs in {soak.tmp}\n")
        soak.close()
    text = json.dumps(result, indent=1)
    if args.out:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(text + "\n")
    print(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
