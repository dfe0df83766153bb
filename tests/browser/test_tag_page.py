"""The edible tag on the page, in a real headless Chromium against a real uvicorn and a real
worker: the code previewed (and read by a real reader) before the design, a text too long
refused in words, and the decoded text beside the caustic preview."""

from __future__ import annotations

import base64
import io

import numpy as np
import pytest
from PIL import Image

from tests.browser.test_page import browser, server  # noqa: F401 (fixtures)

pytestmark = pytest.mark.slow


def test_tag_preview_and_read_back(server, browser):  # noqa: F811
    import zxingcpp

    browser.goto(server + "/")
    browser.wait(lambda: browser.eval("document.querySelectorAll('#shapes input').length") == 4,
                 10, "the form")
    # too long for a rectangular prism: said in words before anything is submitted
    browser.eval("document.querySelector('#shapes input[value=rectangular_prism]').click();"
                 "(t => { t.value = 'https://shop.example.org/' + 'abcdefghij'.repeat(30);"
                 " t.dispatchEvent(new Event('input')); })(document.getElementById('tag'))")
    msg = browser.wait(lambda: browser.eval(
        "(e => !e.hidden && e.classList.contains('error') && e.textContent)"
        "(document.getElementById('tag-info'))"), 10, "the refusal")
    assert "too long for this jelly" in msg and "longest start" in msg
    # a short text: its code is previewed, and a real reader reads the preview
    browser.eval("document.querySelector('#shapes input[value=hemisphere]').click();"
                 "(t => { t.value = 'EC-25'; t.dispatchEvent(new Event('input')); })"
                 "(document.getElementById('tag'))")
    info = browser.wait(lambda: browser.eval(
        "(e => !e.hidden && !e.classList.contains('error') && e.textContent)"
        "(document.getElementById('tag-info'))"), 10, "the preview")
    assert "version 1" in info and "error correction H" in info
    png = browser.wait(lambda: browser.eval(
        "(i => !i.hidden && i.naturalWidth > 0 && (c => { c.width = i.naturalWidth;"
        " c.height = i.naturalHeight; c.getContext('2d').drawImage(i, 0, 0);"
        " return c.toDataURL('image/png'); })(document.createElement('canvas')))"
        "(document.getElementById('tag-preview'))"), 10, "the preview image")
    img = np.asarray(Image.open(io.BytesIO(base64.b64decode(png.split(",")[1]))).convert("L"))
    assert [b.text for b in zxingcpp.read_barcodes(img)] == ["EC-25"]
    # no picture: the code alone, a small design; the page shows what was read back
    small = {"render_res": 96, "heightmap_res": 96, "upsampling_steps": 2, "iterations": 40,
             "spp": 8, "mesh_res": 128, "verify_spp": 16, "dessert_px": 0}
    browser.eval("".join(f"document.querySelector('[name={k}]').value = '{v}';"
                         for k, v in small.items())
                 + "document.querySelector('[name=verify_printed]').value = 'false';"
                 "document.getElementById('submit').click()")
    text = browser.wait(lambda: browser.eval(
        "(f => !f.hidden && document.getElementById('job').dataset.status === 'succeeded'"
        " && document.getElementById('tag-read').textContent)"
        "(document.getElementById('tag-read-fig'))"), 300, "the code read back")
    ok = browser.eval("document.getElementById('tag-read-fig').dataset.ok")
    assert "EC-25" in text and "as exported" in text
    assert ("Does NOT read" in text) == (ok == "false")
    assert browser.eval("window.__csp || []") == []
