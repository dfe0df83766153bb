"""The deployment files are accepted by the tools that read them."""

from __future__ import annotations

import shutil
import subprocess

import pytest

from tests.conftest import ROOT


def _compose() -> list[str] | None:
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
        pytest.skip("no docker compose client installed (apt-get install docker-compose)")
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
