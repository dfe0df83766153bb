"""Edible tags on the API: the form's `tag` field, the refusal of a text too long for the
jelly (422, nothing stored or queued), the preview route read by a real reader, and a tag
alone (no image) designed by a real worker."""

from __future__ import annotations

import io
import json

import numpy as np
from PIL import Image

from tests.conftest import bearer, target_png, wait_for

LONG = "https://shop.example.org/menus/" + "abcdefghij" * 30


def _nothing_queued(settings, redis_conn) -> bool:
    from rq import Queue

    return Queue(settings.queue_name, connection=redis_conn).count == 0 and not any(
        settings.storage_dir.iterdir())


def test_too_long_tag_is_refused_and_nothing_queued(client, settings, redis_conn):
    for files in ({}, {"image": ("t.png", target_png(), "image/png")}):
        r = client.post("/api/jobs", data={"tag": LONG, "shape": "rectangular_prism"},
                        files=files)
        assert r.status_code == 422, r.text
        (err,) = r.json()["detail"]
        assert err["loc"] == ["body", "tag"]
        assert "too long for this jelly" in err["msg"] and "longest start" in err["msg"]
        assert _nothing_queued(settings, redis_conn)


def test_unreadable_tag_mask_is_refused_and_nothing_queued(client, settings, redis_conn):
    """segno's mask 5 of this URL is one OpenCV misses drawn perfectly (test_tag.py)."""
    r = client.post("/api/jobs", data={"tag": "https://pati.example.eu/t/9fQ2",
                                       "shape": "hemisphere", "tag_mask": "5"})
    assert r.status_code == 422, r.text
    (err,) = r.json()["detail"]
    assert err["loc"] == ["body", "tag"] and "tag_mask" in err["msg"] and "mask 5" in err["msg"]
    assert _nothing_queued(settings, redis_conn)
    r = client.post("/api/jobs", data={"tag": "JELLY-7Q", "tag_mask": "8"})
    assert r.status_code == 422 and "tag_mask" in r.text
    assert _nothing_queued(settings, redis_conn)


def test_tag_with_a_round_outline_is_refused_and_nothing_queued(client, settings,
                                                                 redis_conn):
    """A round outline masks the square's corners, where the code's finder patterns are."""
    r = client.post("/api/jobs", data={"tag": "JELLY-7Q", "shape": "hemisphere",
                                       "picture_outline": "round"})
    assert r.status_code == 422, r.text
    (err,) = r.json()["detail"]
    assert err["loc"] == ["body", "tag"] and "round" in err["msg"] and "corners" in err["msg"]
    assert _nothing_queued(settings, redis_conn)


def test_tag_field_is_bounded_and_listed(client, settings, redis_conn):
    r = client.post("/api/jobs", data={"tag": "x" * 401})
    assert r.status_code == 422 and "too long" in r.text
    assert _nothing_queued(settings, redis_conn)
    fields = {f["name"]: f for f in client.get("/api/options").json()["fields"]}
    assert fields["tag"]["kind"] == "text" and fields["tag"]["max_length"] == 400


def test_no_image_and_no_tag_still_needs_an_image(client, settings, redis_conn):
    r = client.post("/api/jobs", data={"shape": "cube"})
    assert r.status_code == 422
    assert r.json()["detail"][0]["loc"] == ["body", "image"]


def test_tag_preview_is_the_code_a_reader_reads(client):
    import zxingcpp

    r = client.get("/api/tag-preview", params={"text": "https://tea.example.net/q/7Kp2"})
    assert r.status_code == 200 and r.headers["content-type"] == "image/png"
    assert (r.headers["x-tag-version"], r.headers["x-tag-error-correction"]) == ("3", "Q")
    img = np.asarray(Image.open(io.BytesIO(r.content)).convert("L"))
    assert [b.text for b in zxingcpp.read_barcodes(img)] == ["https://tea.example.net/q/7Kp2"]
    # beside a picture the code's square is smaller, its modules too
    r2 = client.get("/api/tag-preview", params={"text": "https://tea.example.net/q/7Kp2",
                                                "picture_aspect": "1"})
    assert float(r2.headers["x-tag-module-mm"]) < float(r.headers["x-tag-module-mm"])


def test_tag_preview_refuses_what_the_design_would(client):
    r = client.get("/api/tag-preview", params={"text": LONG, "shape": "rectangular_prism"})
    assert r.status_code == 422 and "longest start" in r.text
    r = client.get("/api/tag-preview", params={"text": "ok", "shape": "teapot"})
    assert r.status_code == 422 and "shape" in r.text
    r = client.get("/api/tag-preview", params={"text": "x" * 401})
    assert r.status_code == 422


def test_tag_alone_is_designed_by_a_worker(client, settings, start_worker):
    """No image: the worker makes the code's target itself and result.json has the tag
    block, whose `ok` is exactly whether its reads matched."""
    form = {"tag": "EC-25", "preset": "standard", "render_res": "96", "heightmap_res": "96",
            "upsampling_steps": "2", "iterations": "40", "spp": "8", "mesh_res": "128",
            "verify_spp": "16", "verify_printed": "false", "dessert_px": "0"}
    r = client.post("/api/jobs", data=form)
    assert r.status_code == 202, r.text
    job_id, auth = r.json()["id"], bearer(r.json()["token"])
    assert not [p for p in (settings.storage_dir / job_id).iterdir()
                if p.name.startswith("upload")]
    start_worker(burst=True)
    done = wait_for(lambda: (s := client.get(f"/api/jobs/{job_id}", headers=auth).json())
                    ["status"] in ("succeeded", "failed") and s, timeout_s=400)
    assert done["status"] == "succeeded", done.get("error")
    res = json.loads(client.get(f"/api/jobs/{job_id}/files/result.json", headers=auth).content)
    t = res["tag"]
    assert t["text"] == "EC-25" and t["version"] == 1
    assert t["ok"] == all(v["text"] == "EC-25" for v in t["reads"].values())
    assert set(t["reads"]) == {"exported"}
    target = client.get(f"/api/jobs/{job_id}/files/target.png", headers=auth)
    img = np.asarray(Image.open(io.BytesIO(target.content)).convert("L"))
    import zxingcpp

    assert [b.text for b in zxingcpp.read_barcodes(img)] == ["EC-25"]
