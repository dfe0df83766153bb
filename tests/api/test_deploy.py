"""The deployment files are accepted by the tools that read them."""

from __future__ import annotations

import os
import shutil
import subprocess

import pytest

from tests.conftest import ROOT


def _compose() -> list[str] | None:
    """The v2 plugin (``docker compose``) where it works, else Debian's v1 ``docker-compose``;
    both validate a file with ``config`` and no daemon."""
    if shutil.which("docker"):
        r = subprocess.run(["docker", "compose", "version"], capture_output=True, timeout=30)
        if r.returncode == 0:
            return ["docker", "compose"]
    if shutil.which("docker-compose"):
        return ["docker-compose"]
    return None


def test_compose_file_is_valid():
    cmd = _compose()
    if cmd is None:
        why = "no docker compose client installed (scripts/setup.sh --test installs one)"
        if os.environ.get("CI"):  # CI ran setup.sh --test: a missing client is a failure there
            pytest.fail(why)
        pytest.skip(why)
    r = subprocess.run([*cmd, "-f", "docker-compose.yml", "config", "-q"], cwd=ROOT,
                       capture_output=True, text=True, timeout=60)
    assert r.returncode == 0, r.stderr
    out = subprocess.run([*cmd, "-f", "docker-compose.yml", "config"], cwd=ROOT,
                         capture_output=True, text=True, timeout=60).stdout
    assert "service_healthy" in out and "appendonly" in out


def test_dockerfile_installs_llvm_for_drjit():
    text = (ROOT / "Dockerfile").read_text()
    assert "libllvm19" in text and "DRJIT_LIBLLVM_PATH" in text
    assert "bookworm" in text
