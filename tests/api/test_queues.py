"""A worker serves the queues it is told (`worker --queue NAME --variant V`), as a GPU
machine serves its own; the job's status says where it ran. (cuda_ad_rgb itself needs an
NVIDIA GPU: here the variant is llvm_ad_rgb, chosen explicitly.)"""

from __future__ import annotations

import subprocess
import sys

from tests.conftest import ROOT, submit, wait_for, worker_env


def test_worker_on_its_own_queue_records_where_it_ran(client, settings, tmp_path):
    from core.config import get_settings

    own = settings.model_copy(update={"queue_name": "test-gpu"})
    client.app.dependency_overrides[get_settings] = lambda: own
    job_id, auth = submit(client, {"preset": "draft", "size_mm": "60"})
    log = open(tmp_path / "worker-queue.log", "wb")
    # its environment names the default queue; --queue overrides it
    proc = subprocess.Popen([sys.executable, "-m", "worker.service", "worker", "--burst",
                             "--queue", "test-gpu", "--variant", "llvm_ad_rgb"], cwd=ROOT,
                            env=worker_env(settings), stdout=log, stderr=subprocess.STDOUT)
    try:
        info = wait_for(lambda: (lambda i: i if i["status"] in ("succeeded", "failed") else
                                 None)(client.get(f"/api/jobs/{job_id}", headers=auth).json()),
                        240, 0.5, what="the design on the worker's own queue")
        assert proc.wait(60) == 0
    finally:
        if proc.poll() is None:
            proc.kill()
    assert info["status"] == "succeeded", info
    ran = info["ran_on"]
    assert ran["queue"] == "test-gpu" and ran["variant"] == "llvm_ad_rgb"
    assert "host" not in ran  # no host names to clients
