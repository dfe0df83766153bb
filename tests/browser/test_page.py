"""The page in a real headless Chromium against a real uvicorn and a real worker."""

from __future__ import annotations

import os
import socket
import subprocess
import sys
from pathlib import Path

import pytest

from tests.conftest import ROOT, target_png, wait_for, worker_env

pytestmark = pytest.mark.slow
SCREENSHOT = Path(os.environ.get("EDIBLE_CAUSTICS_SCREENSHOT", "/tmp/page.png"))


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture
def server(settings, start_worker, tmp_path):
    import httpx

    port = _free_port()
    log = open(tmp_path / "uvicorn.log", "wb")
    proc = subprocess.Popen([sys.executable, "-m", "uvicorn", "app.main:app", "--host",
                             "127.0.0.1", "--port", str(port)], cwd=ROOT,
                            env=worker_env(settings), stdout=log, stderr=subprocess.STDOUT,
                            start_new_session=True)
    base = f"http://127.0.0.1:{port}"

    def up():
        try:
            return httpx.get(f"{base}/api/health", timeout=2).status_code == 200
        except httpx.HTTPError:
            return False

    try:
        wait_for(up, 30, what="uvicorn to answer")
        start_worker(burst=False)
        wait_for(lambda: httpx.get(f"{base}/api/health").json()["workers"] >= 1, 30,
                 what="the worker to register")
        yield base
    finally:
        proc.terminate()
        proc.wait(10)


@pytest.fixture
def browser():
    from tests.browser.cdp import CHROMIUM, Browser

    if not os.access(CHROMIUM, os.X_OK):
        pytest.skip(f"no Chromium at {CHROMIUM} (apt-get install chromium)")
    b = Browser()
    yield b
    b.close()


def test_upload_watch_and_download(server, browser, tmp_path):
    image = tmp_path / "ring.png"
    image.write_bytes(target_png(128))
    browser.goto(server + "/")
    assert browser.eval("document.title") == "Edible Caustics"
    # the shape picker is filled from /api/options with the default sizes
    browser.wait(lambda: browser.eval("document.querySelectorAll('#shapes input').length") == 4,
                 10, "the shape picker")
    assert "104" in browser.eval("document.getElementById('shapes').textContent")

    # an API error is shown in plain words
    browser.set_file("#image", image)
    browser.eval("document.getElementById('preset').value = 'draft';"
                 "document.querySelector('[name=ior]').value = '7';"
                 "document.getElementById('submit').click()")
    err = browser.wait(lambda: browser.eval(
        "(e => !e.hidden && e.textContent)(document.getElementById('form-error'))"), 10,
        "the error message")
    assert "ior" in err and "2.5" in err

    browser.eval("document.querySelector('[name=ior]').value = '';"
                 "document.getElementById('submit').click()")
    browser.wait(lambda: browser.eval("!document.getElementById('job').hidden"), 10,
                 "the job panel")
    browser.wait(lambda: browser.eval(
        "(i => !i.hidden && i.naturalWidth > 0)(document.getElementById('preview-img'))"),
        120, "the caustic preview")
    href = browser.wait(lambda: browser.eval(
        "(a => !document.getElementById('result').hidden && a.getAttribute('href'))"
        "(document.getElementById('dl-mold'))"), 240, "the mold download link")
    assert href.endswith("/files/mold.stl")
    browser.wait(lambda: "Done" in browser.eval(
        "document.getElementById('job-status').textContent"), 10, "the done status")
    # the 3D view loads the STL (or says plainly that this browser has no WebGL)
    browser.wait(lambda: browser.eval(
        "(v => v.dataset.loaded === '1' || v.textContent.includes('WebGL'))"
        "(document.getElementById('viewer'))"), 60, "the 3D view")
    browser.wait(lambda: browser.eval(
        "document.getElementById('recipe').textContent.length > 20"), 10, "the recipe")
    status = browser.eval(f"fetch('{href}').then(r => r.status)")
    assert status == 200
    assert browser.eval("getComputedStyle(document.getElementById('cancel')).display") == "none"
    browser.eval("window.scrollTo(0, 0)")
    browser.screenshot(SCREENSHOT)
    assert SCREENSHOT.stat().st_size > 10_000
