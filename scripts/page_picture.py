#!/usr/bin/env python
"""Retake the README's picture of the page: docs/page.png.

    .venv/bin/python scripts/page_picture.py [--out docs/page.png] [--preset standard]

Starts the service as ``make run`` does (``python -m worker.cli serve``: the API, one worker,
the embedded Redis unless EDIBLE_CAUSTICS_REDIS_URL is set) on a free port with a fresh
storage folder, opens the page in Debian's headless Chromium (tests/browser/cdp.py, the
browser tests' own DevTools client), designs examples/heart.png on the hemisphere under a
5 mm lamp as a user would (the upload form), waits until the job is done, the 3D view has
loaded and the recipe and the lamp guidance are shown, and saves a screenshot of the whole
page. Needs the test extra (websocket-client) and chromium: ``scripts/setup.sh --test``.
Exits 1 with a plain message when something does not come up in time.
"""

from __future__ import annotations

import argparse
import os
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def _wait(predicate, timeout_s: float, what: str, interval_s: float = 0.5):
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        try:
            value = predicate()
        except Exception:  # noqa: BLE001 - not up yet
            value = None
        if value:
            return value
        time.sleep(interval_s)
    raise SystemExit(f"page_picture: {what} did not happen within {timeout_s:g} s")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[1])
    ap.add_argument("--out", type=Path, default=ROOT / "docs" / "page.png")
    ap.add_argument("--picture", type=Path, default=ROOT / "examples" / "heart.png")
    ap.add_argument("--preset", default="standard")
    ap.add_argument("--lamp-mm", default="5")
    ap.add_argument("--timeout", type=float, default=600.0, help="seconds for the design")
    a = ap.parse_args(argv)

    import httpx

    from tests.browser.cdp import CHROMIUM, Browser

    if not os.access(CHROMIUM, os.X_OK):
        raise SystemExit(f"page_picture: no Chromium at {CHROMIUM} (scripts/setup.sh --test)")
    storage = Path(tempfile.mkdtemp(prefix="ec-page-"))
    port = _free_port()
    base = f"http://127.0.0.1:{port}"
    env = {**os.environ, "EDIBLE_CAUSTICS_STORAGE_DIR": str(storage)}
    log = open(storage / "serve.log", "wb")
    proc = subprocess.Popen([sys.executable, "-m", "worker.cli", "serve", "--host", "127.0.0.1",
                             "--port", str(port)], cwd=ROOT, env=env, stdout=log,
                            stderr=subprocess.STDOUT, start_new_session=True)
    browser = None
    try:
        _wait(lambda: httpx.get(f"{base}/api/health", timeout=2).json()["workers"] >= 1, 120,
              "the service with its worker")
        browser = Browser(extra_flags=("--window-size=1280,1600",))
        browser.goto(base + "/")
        browser.wait(lambda: browser.eval(
            "document.querySelectorAll('#shapes input').length") == 4, 20, "the shape picker")
        browser.set_file("#image", a.picture)
        browser.eval(f"document.getElementById('preset').value = {a.preset!r};"
                     f"document.querySelector('[name=lamp_diameter_mm]').value = {a.lamp_mm!r};"
                     "document.getElementById('submit').click()")
        browser.wait(lambda: "Done" in browser.eval(
            "document.getElementById('job-status').textContent"), a.timeout, "the design")
        browser.wait(lambda: browser.eval(
            "(v => v.dataset.loaded === '1' || v.textContent.includes('WebGL'))"
            "(document.getElementById('viewer'))"), 60, "the 3D view")
        browser.wait(lambda: browser.eval(
            "!document.getElementById('lamp').hidden && "
            "document.querySelectorAll('#recipe h3, #recipe h4').length > 0"), 30,
            "the lamp guidance and the recipe")
        time.sleep(1.0)  # the 3D view's first frames
        a.out.parent.mkdir(parents=True, exist_ok=True)
        browser.screenshot(a.out)
    finally:
        if browser is not None:
            browser.close()
        proc.send_signal(signal.SIGTERM)
        try:
            proc.wait(60)
        except subprocess.TimeoutExpired:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait(10)
        log.close()
        shutil.rmtree(storage, ignore_errors=True)
    print(f"page_picture: {a.out} ({a.out.stat().st_size // 1024} KiB)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
