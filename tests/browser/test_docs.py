"""/docs and /redoc render in a real headless Chromium with nothing but 127.0.0.1 reachable:
Swagger UI and ReDoc come from the service itself, under its CSP (no violation)."""

from __future__ import annotations

import os

import pytest

# Every host name but the service's own address resolves to nothing: a CDN cannot load.
OFFLINE = ("--host-resolver-rules=MAP * ~NOTFOUND, EXCLUDE 127.0.0.1",)


@pytest.fixture
def offline_browser():
    from tests.browser.cdp import CHROMIUM, Browser

    if not os.access(CHROMIUM, os.X_OK):
        pytest.skip(f"no Chromium at {CHROMIUM} (apt-get install chromium)")
    b = Browser(extra_flags=OFFLINE)
    b.send("Network.enable")
    yield b
    b.close()


def _only_local(urls: list[str], base: str) -> None:
    others = [u for u in urls if not (u.startswith(base + "/") or u.startswith(("data:",
                                                                                 "blob:")))]
    assert not others, others


def test_docs_render_offline(live_api, offline_browser):
    b = offline_browser
    base = live_api()
    b.goto(base + "/docs")
    # Swagger UI 5 has read the OpenAPI 3.1 document and drawn every operation
    b.wait(lambda: b.eval("document.querySelectorAll('.opblock').length") >= 8, 30,
           "Swagger UI to draw the operations")
    text = b.eval("document.querySelector('.swagger-ui').innerText")
    assert "Edible Caustics" in text and "/api/jobs/{job_id}/files/{name}" in text
    assert b.eval("document.querySelector('.swagger-ui .errors-wrapper')") is None
    assert b.eval("window.__csp || []") == [], b.eval("window.__csp")
    _only_local(b.requests, base)
    assert any(u.endswith("/vendor/swagger-ui/swagger-ui-bundle.js") for u in b.requests)

    b.requests.clear()
    b.goto(base + "/redoc")
    b.wait(lambda: b.eval("document.querySelectorAll('[data-section-id]').length") >= 8, 30,
           "ReDoc to draw the operations")
    assert "Submit a design" in b.eval("document.body.innerText")
    assert b.eval("window.__csp || []") == [], b.eval("window.__csp")
    _only_local(b.requests, base)
