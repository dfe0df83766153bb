"""The OpenAPI tells the truth: a bounded schemathesis run against a live uvicorn finds no
server error, no undocumented status code, no body or header that breaks the schema, and
no wrong Allow header. One real job (owned by the run's key) gives the job routes something
to find besides 404."""

from __future__ import annotations

import re
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from tests.conftest import bearer, target_png

MAX_EXAMPLES = 4


def _schemathesis() -> list[str]:
    exe = Path(sys.executable).parent / "schemathesis"
    if exe.exists():
        return [str(exe)]
    if shutil.which("schemathesis"):
        return ["schemathesis"]
    pytest.skip("schemathesis is not installed (pip install -e '.[test]')")


def test_schemathesis_finds_nothing(live_api, settings, tmp_path):
    import httpx

    from core import keys

    cmd = _schemathesis()
    key = keys.create(settings.storage_dir, "schemathesis", max_active=10_000, large=True)
    base = live_api(EDIBLE_CAUSTICS_MAX_QUEUED="100000")
    r = httpx.post(f"{base}/api/jobs", data={"preset": "draft"}, headers=bearer(key),
                   files={"image": ("t.png", target_png(), "image/png")})
    assert r.status_code == 202, r.text
    config = tmp_path / "schemathesis.toml"
    config.write_text(f'[parameters]\njob_id = "{r.json()["id"]}"\n')
    run = subprocess.run(
        [*cmd, "--config-file", str(config), "run", f"{base}/openapi.json",
         "-H", f"Authorization: Bearer {key}", "--max-examples", str(MAX_EXAMPLES),
         "--seed", "1", "--checks", "all",
         # a schema-valid form can still be refused for what a schema cannot say (an image
         # of at least 32 x 32 pixels, a lamp above the jelly): 422 there is correct
         "--exclude-checks", "positive_data_acceptance",
         "--request-timeout", "30", "--max-time", "120", "--no-color"],
        cwd=tmp_path, capture_output=True, text=True, timeout=400)  # its cache goes there
    out = run.stdout + run.stderr
    assert run.returncode == 0, out[-6000:]
    m = re.search(r"(\d+) generated, (\d+) passed", out)
    assert m and int(m.group(1)) >= 200, out[-3000:]
    sys.stderr.write(f"schemathesis: {m.group(0)}\n")
