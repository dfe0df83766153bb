"""The page in a real headless Chromium against a real uvicorn and a real worker."""

from __future__ import annotations

import os
from pathlib import Path

import pytest

from tests.conftest import target_png, wait_for

pytestmark = pytest.mark.slow
SCREENSHOT = Path(os.environ.get("EDIBLE_CAUSTICS_SCREENSHOT", "/tmp/page.png"))


@pytest.fixture
def server(live_api, start_worker):
    import httpx

    base = live_api()
    start_worker(burst=False)
    wait_for(lambda: httpx.get(f"{base}/api/health").json()["workers"] >= 1, 30,
             what="the worker to register")
    return base


@pytest.fixture
def browser():
    from tests.browser.cdp import CHROMIUM, Browser

    if not os.access(CHROMIUM, os.X_OK):
        pytest.skip(f"no Chromium at {CHROMIUM} (apt-get install chromium)")
    b = Browser()
    yield b
    b.close()


def test_upload_watch_and_download(server, browser, tmp_path, settings):
    storage = settings.storage_dir
    image = tmp_path / "ring.png"
    image.write_bytes(target_png(128))
    browser.goto(server + "/")
    assert browser.eval("document.title") == "Edible Caustics"
    # the shape picker is filled from /api/options with the default sizes
    browser.wait(lambda: browser.eval("document.querySelectorAll('#shapes input').length") == 4,
                 10, "the shape picker")
    assert "104" in browser.eval("document.getElementById('shapes').textContent")
    # the form follows DesignParams: every field but the four with their own controls is in
    # the advanced grid, and the printer list comes with its summaries
    fields = browser.eval("fetch('/api/options').then(r => r.json()).then(o => o.fields"
                          ".map(f => f.name))")
    names = browser.eval("[...document.querySelectorAll('#advanced [name]')].map(e => e.name)")
    assert sorted(names) == sorted(set(fields) - {"shape", "size_mm", "preset", "printer",
                                                  "tag"})
    assert browser.eval("document.getElementById('tag').name") == "tag"  # its own text box
    assert browser.eval("[...document.getElementById('printer').options].map(o => o.value)"
                        ) == ["fdm-0.1", "fdm-0.2", "resin-0.05", "resin-0.025", "ideal"]
    assert "FDM" in browser.eval("document.getElementById('printer-summary').textContent")
    # the advanced fields' placeholders are the chosen preset's values for the chosen shape
    hm = "document.querySelector('[name=heightmap_res]').placeholder"
    assert browser.eval(hm) == "256"  # the hemisphere
    browser.eval("(i => { i.checked = true; i.dispatchEvent(new Event('change', "
                 "{bubbles: true})); })(document.querySelector('#shapes input[value=cube]'))")
    assert browser.eval(hm) == "512"
    browser.eval("(i => { i.checked = true; i.dispatchEvent(new Event('change', "
                 "{bubbles: true})); })(document.querySelector('#shapes input[value=hemisphere]'))")
    assert browser.eval(hm) == "256"

    # an API error is shown in plain words
    browser.set_file("#image", image)
    browser.eval("document.getElementById('preset').value = 'draft';"
                 "document.querySelector('[name=ior]').value = '7';"
                 "document.getElementById('submit').click()")
    err = browser.wait(lambda: browser.eval(
        "(e => !e.hidden && e.textContent)(document.getElementById('form-error'))"), 10,
        "the error message")
    assert "ior" in err and "2.5" in err

    # the printed verification on (the draft preset leaves it off) gives the checks after the
    # export several seconds: the mold is offered while they run
    browser.eval("document.querySelector('[name=ior]').value = '';"
                 "document.querySelector('[name=verify_printed]').value = 'true';"
                 "document.querySelector('[name=lamp_diameter_mm]').value = '5';"
                 "document.getElementById('submit').click()")
    browser.wait(lambda: browser.eval("!document.getElementById('job').hidden"), 10,
                 "the job panel")
    browser.wait(lambda: browser.eval(
        "(i => !i.hidden && i.naturalWidth > 0)(document.getElementById('preview-img'))"),
        120, "the caustic preview")
    early = browser.wait(lambda: browser.eval(
        "(a => !document.getElementById('result').hidden && a.offsetParent !== null"
        " && a.getClientRects().length > 0 && a.getAttribute('href')"
        " && document.getElementById('job').dataset.status === 'running'"
        " && [a.getAttribute('href'), document.getElementById('job-status').textContent,"
        "     document.getElementById('result-state').textContent])"
        "(document.getElementById('dl-mold'))"), 240, "the mold link while the checks run")
    href, status_text, state_text = early
    # links are signed for the one file: no token in them
    assert "/files/mold.stl?exp=" in href and "&sig=" in href and "ect_" not in href
    assert "Done" not in status_text and "still running" in state_text
    job_id = href.split("/")[3]
    token = browser.eval("JSON.parse(localStorage.getItem('edible-caustics:jobs'))[0].token")
    # the service agrees: not yet succeeded, the mold final and served
    info = browser.eval(f"fetch('/api/jobs/{job_id}', {{headers: {{Authorization: "
                        f"'Bearer {token}'}}}}).then(r => r.json())")
    assert info["status"] == "running", info
    assert {"mold.stl", "jelly.stl", "recipe.md"} <= set(info["final_files"]), info
    assert "result.json" not in info["final_files"]
    assert browser.eval(f"fetch('{href}').then(r => r.status)") == 200
    stored = browser.eval("JSON.parse(localStorage.getItem('edible-caustics:jobs'))")
    assert stored[0]["id"] == job_id and stored[0]["token"].startswith("ect_")
    browser.wait(lambda: "Done" in browser.eval(
        "document.getElementById('job-status').textContent"), 180, "the done status")
    assert "llvm_ad_rgb" in browser.eval("document.getElementById('engine-info').textContent")
    assert browser.eval("document.getElementById('result-state').hidden")
    # the 3D view loads the STL (or says plainly that this browser has no WebGL)
    browser.wait(lambda: browser.eval(
        "(v => v.dataset.loaded === '1' || v.textContent.includes('WebGL'))"
        "(document.getElementById('viewer'))"), 60, "the 3D view")
    browser.wait(lambda: browser.eval(
        "document.getElementById('recipe').textContent.length > 20"), 10, "the recipe")
    # the recipe is formatted text: headings and list items, no Markdown marks left
    assert browser.eval("document.querySelectorAll('#recipe h3, #recipe h4').length") >= 4
    assert browser.eval("document.querySelectorAll('#recipe ol li').length") >= 8
    recipe_text = browser.eval("document.getElementById('recipe').innerText")
    assert "Ingredients" in recipe_text and "The lamp" in recipe_text
    assert "## " not in recipe_text and "\n- " not in recipe_text
    # the lamp guidance, for the 5 mm lamp the design was made for
    browser.wait(lambda: browser.eval("!document.getElementById('lamp').hidden"), 10,
                 "the lamp guidance")
    lamp = browser.eval("document.getElementById('lamp').innerText")
    assert "5 mm across" in lamp and "300 mm above the plate" in lamp
    assert "the other way" in lamp and "Lamp size" in lamp
    # the 3D view shows what the route prints first, the master, and switches to the others
    if browser.eval("document.getElementById('viewer').dataset.loaded === '1'"):
        assert browser.eval("document.getElementById('viewer').dataset.model") == "master"
        assert browser.eval("[...document.querySelectorAll('#viewer-switch button')]"
                            ".map(b => b.dataset.model)") == ["master", "pour_box", "mold"]
        browser.eval("document.querySelector('#viewer-switch [data-model=pour_box]').click()")
        browser.wait(lambda: browser.eval(
            "(v => v.dataset.model === 'pour_box' && v.dataset.loaded === '1')"
            "(document.getElementById('viewer'))"), 30, "the pour box in the 3D view")
    status = browser.eval(f"fetch('{href}').then(r => r.status)")
    assert status == 200
    assert browser.eval("getComputedStyle(document.getElementById('cancel')).display") == "none"
    # the page's own list: its jobs, from the tokens this browser keeps
    browser.wait(lambda: job_id[:8] in browser.eval(
        "document.getElementById('recent-list').textContent"), 10, "the job in the list")
    # without the token (another browser) the job is not reachable
    assert browser.eval(f"fetch('/api/jobs/{job_id}').then(r => r.status)") == 404
    assert browser.eval("window.__csp || []") == [], "the page broke its own CSP"
    browser.eval("window.scrollTo(0, 0)")
    browser.screenshot(SCREENSHOT)
    assert SCREENSHOT.stat().st_size > 10_000

    # a reload finds the job again from localStorage and shows its result, with what
    # result.json adds when the engine writes it (keys fixed in the issue; the files are
    # stand-ins copied from this design's own)
    import json

    from core.storage import LocalStorage

    files = LocalStorage(storage)  # the job's files as the service stores them (STLs gzipped)
    for name in ("caustic_raw.png", "caustic_finished.png", "dessert.png"):
        files.put(job_id, name, files.get(job_id, "caustic.png"))
    files.put(job_id, "master.stl", files.get(job_id, "mold.stl"))
    files.put(job_id, "pour_box.stl", files.get(job_id, "mold.stl"))
    files.put(job_id, "prusaslicer.ini", b"layer_height = 0.1\n")
    result = json.loads(files.get(job_id, "result.json"))
    result.update(
        print={"printer": "fdm-0.1", "layer_mm": 0.1, "layer_axis": "x",
               "layer_origin_mm": -52.0, "finish": {"kind": "levelling-coat", "sigma_mm": 0.1}},
        printed={"raw": {"ssim": 0.2, "correlation": 0.61},
                 "finished": {"ssim": 0.4, "correlation": 0.87}},
        fidelity={**result["fidelity"], "ceiling": {"ssim": 0.9, "correlation": 0.97}},
        tolerance={"summary": "holds within 0.05 correlation for +-2 mm of lamp height",
                   "cases": [{"case": "lamp +2 mm", "correlation": 0.9, "ssim": 0.5}]},
        files={**result.get("files", {}), "master": "master.stl", "pour_box": "pour_box.stl",
               "printer_config": "prusaslicer.ini"})
    files.put(job_id, "result.json", json.dumps(result).encode())
    browser.goto("about:blank")
    browser.goto(f"{server}/#job={job_id}")
    browser.wait(lambda: browser.eval("!document.getElementById('printed').hidden"), 30,
                 "the printed caustics after a reload")
    browser.wait(lambda: browser.eval(
        "(i => !document.getElementById('dessert').hidden && i.naturalWidth > 0)"
        "(document.getElementById('dessert-img'))"), 20, "the dessert picture")
    text = browser.eval("document.getElementById('result').textContent")
    assert "correlation 0.61" in text and "correlation 0.87" in text
    # beside each figure, what a perfect caustic of the picture scores (fidelity.ceiling)
    assert "correlation 0.87 (a perfect caustic: 0.97)" in text
    assert "holds within 0.05" in text and "fdm-0.1" in text and "levelling-coat" in text
    for key, name in (("master", "master.stl"), ("pour_box", "pour_box.stl"),
                      ("printer_config", "prusaslicer.ini")):
        href = browser.eval(f"document.getElementById('dl-{key}').getAttribute('href')")
        assert f"/files/{name}?exp=" in href and "ect_" not in href
        assert browser.eval(f"fetch('{href}').then(r => r.status)") == 200
    assert browser.eval("window.__csp || []") == []
    browser.screenshot(SCREENSHOT.with_name(SCREENSHOT.stem + "-print.png"))
    # and Delete removes it, here and on the server
    browser.eval("document.getElementById('delete').click()")
    browser.wait(lambda: browser.eval(
        "JSON.parse(localStorage.getItem('edible-caustics:jobs')).length") == 0, 10,
        "the job to be forgotten")
    assert not (storage / job_id).exists()
    # the service's log (uvicorn's access log included) holds none of the job's secrets,
    # though it logged every request the page and its links made
    log = (tmp_path / "uvicorn-0.log").read_text(errors="replace")
    assert f"GET /api/jobs/{job_id}/files/mold.stl?exp=" in log
    assert f"GET /api/jobs/{job_id}/preview.png?exp=" in log
    assert token not in log and "token=" not in log and "ect_" not in log, log[-2000:]
