"""The attacks of issue 24, replayed against the real service: a real uvicorn (its own
process, its own log), a real Redis, real uploads, from several loopback addresses (each
client binds its own 127.0.0.x). Each test names the attack and what it got before."""

from __future__ import annotations

import io
import threading
from http.server import BaseHTTPRequestHandler, HTTPServer

import httpx
import pytest

from tests.conftest import bearer, target_png

DRAFT = {"preset": "draft"}


def _client(base: str, address: str = "127.0.0.1", timeout: float = 60) -> httpx.Client:
    return httpx.Client(base_url=base, timeout=timeout,
                        transport=httpx.HTTPTransport(local_address=address))


def _post(c: httpx.Client, data: dict, image: bytes | None = None, headers=None):
    return c.post("/api/jobs", data=data, headers=headers or {},
                  files={"image": ("t.png", image or target_png(), "image/png")})


def _bomb_png() -> bytes:
    """A small PNG that declares 4096 x 4096 RGBA (a flat grey: it compresses to ~70 kB)."""
    import numpy as np
    from PIL import Image

    buf = io.BytesIO()
    Image.fromarray(np.full((4096, 4096, 4), 128, np.uint8), "RGBA").save(buf, "PNG")
    return buf.getvalue()


def _peak_rss_mb(pid: int) -> float:
    for line in open(f"/proc/{pid}/status"):
        if line.startswith("VmHWM:"):
            return int(line.split()[1]) / 1024
    raise AssertionError("no VmHWM")


# --- admission by true cost -----------------------------------------------------------------
@pytest.mark.parametrize("form, words", [
    # before: 202, then about 12 h of a worker (the page said about 5 minutes)
    ({"heightmap_res": "2048", "upsampling_steps": "0", "iterations": "100000",
      "render_res": "64", "spp": "1"}, ["time limit", "iterations"]),
    ({"heightmap_res": "2048", "upsampling_steps": "0", "iterations": "100000",
      "render_res": "64", "spp": "1", "checkpoint_every": "1"}, ["time limit"]),
    # before: 202, estimated at 5.8 GB, peaked at 8.7 GB and stored 1.26 GB of STLs
    ({"mesh_res": "2048"}, ["memory limit", "mesh_res at most", "stored-files limit"]),
])
def test_costly_anonymous_forms_are_refused_with_what_fits(live_api, settings, redis_conn,
                                                           form, words):
    from rq import Queue

    base = live_api()
    with _client(base) as c:
        r = _post(c, form)
        assert r.status_code == 422, r.text
        msgs = " ".join(d["msg"] for d in r.json()["detail"])
        for w in words:
            assert w in msgs, msgs
        assert "API key allowed large budgets" in msgs
        # the standard preset still fits
        assert _post(c, {"preset": "standard"}).status_code == 202
    assert Queue(settings.queue_name, connection=redis_conn).count == 1


def test_costly_form_open_to_a_key_allowed_large_budgets(client, api_key):
    r = client.post("/api/jobs", data={"mesh_res": "2048"}, headers=bearer(api_key[1]),
                    files={"image": ("t.png", target_png(), "image/png")})
    assert r.status_code == 202, r.text


def test_storage_quota_per_owner(client, settings):
    """Each owner's kept files are counted (by the estimate); beyond the quota, 429."""
    from core.config import get_settings

    # standard keeps about 82 MB; a quota of 200 MB takes two such jobs, not three
    client.app.dependency_overrides[get_settings] = lambda: settings.model_copy(
        update={"anonymous_max_owner_stored_mb": 200.0, "anonymous_max_active": 10})
    ids = []
    for _ in range(2):
        r = client.post("/api/jobs", data={"preset": "standard"},
                        files={"image": ("t.png", target_png(), "image/png")})
        assert r.status_code == 202, r.text
        ids.append(r.json())
    r = client.post("/api/jobs", data={"preset": "standard"},
                    files={"image": ("t.png", target_png(), "image/png")})
    assert r.status_code == 429 and "storage quota is 200 MB" in r.json()["detail"], r.text
    # deleting a job gives its room back
    assert client.delete(f"/api/jobs/{ids[0]['id']}",
                         headers=bearer(ids[0]["token"])).status_code == 204
    r = client.post("/api/jobs", data={"preset": "standard"},
                    files={"image": ("t.png", target_png(), "image/png")})
    assert r.status_code == 202, r.text


# --- cheap checks first ---------------------------------------------------------------------
def test_over_quota_uploads_are_refused_before_decoding(live_api, settings, redis_conn):
    """One address over its quota sends 24 uploads at once of a small PNG declaring
    4096 x 4096 RGBA. Before: each was decoded and planned first; the API went from 150 MB
    to 6.7-6.9 GB and /api/options took 5.5-8 s. Now: all 429, the API's peak RSS stays
    under 1 GB, and /api/options answers meanwhile."""
    base = live_api()
    proc = live_api.procs[-1]
    bomb = _bomb_png()
    assert len(bomb) < 200_000
    with _client(base, "127.0.0.7") as c:
        for _ in range(settings.anonymous_max_active):  # fill its quota
            assert _post(c, DRAFT).status_code == 202
    codes: list[int] = []
    options: list[int] = []

    def one() -> None:
        with _client(base, "127.0.0.7") as c:
            codes.append(_post(c, DRAFT, bomb).status_code)

    threads = [threading.Thread(target=one) for _ in range(24)]
    for t in threads:
        t.start()
    with _client(base, "127.0.0.8", timeout=5) as c:
        while any(t.is_alive() for t in threads):
            options.append(c.get("/api/options").status_code)
    for t in threads:
        t.join(60)
    assert codes == [429] * 24, codes
    assert options and set(options) == {200}
    assert _peak_rss_mb(proc.pid) < 1024


def test_concurrent_big_uploads_are_decoded_a_few_at_a_time(live_api, settings, api_key):
    """Under quota, 24 uploads of the 4096 x 4096 picture at once: at most
    decode_concurrency are decoded at a time, so the API's memory stays bounded."""
    from core import keys

    base = live_api()
    proc = live_api.procs[-1]
    key = keys.create(settings.storage_dir, "many", max_active=1)
    bomb = _bomb_png()
    codes: list[int] = []

    def one() -> None:
        with _client(base) as c:
            codes.append(_post(c, DRAFT, bomb, bearer(key)).status_code)

    threads = [threading.Thread(target=one) for _ in range(24)]
    for t in threads:
        t.start()
    for t in threads:
        t.join(120)
    assert sorted(codes) == [202] + [429] * 23, codes  # one place in its quota
    assert _peak_rss_mb(proc.pid) < 1024


# --- a fair queue ---------------------------------------------------------------------------
def test_anonymous_load_never_locks_a_key_holder_out(live_api, settings, api_key):
    """Anonymous clients from many addresses fill every place they are given. Before: a key
    holder then got 503 'The queue is full'. Now: anonymous work has its own share."""
    base = live_api(EDIBLE_CAUSTICS_MAX_QUEUED="8", EDIBLE_CAUSTICS_ANONYMOUS_MAX_QUEUED="6")
    refused = None
    for n in range(2, 12):
        with _client(base, f"127.0.0.{n}") as c:
            for _ in range(settings.anonymous_max_active):
                r = _post(c, DRAFT)
                if r.status_code != 202:
                    refused = r
                    break
        if refused is not None:
            break
    assert refused is not None and refused.status_code == 503, refused
    assert "share for work without an API key is full" in refused.json()["detail"]
    with _client(base) as c:
        r = _post(c, DRAFT, headers=bearer(api_key[1]))
        assert r.status_code == 202, r.text


def test_forwarded_for_is_believed_from_trusted_proxies_only(live_api, settings):
    """Before: the client's address (its anonymous quota) came from wherever uvicorn chose.
    Now: X-Forwarded-For counts only when the peer is a configured trusted proxy."""
    base = live_api()
    with _client(base, "127.0.0.20") as c:
        for n in range(settings.anonymous_max_active):
            assert _post(c, DRAFT, headers={"X-Forwarded-For": f"198.51.100.{n}"}
                         ).status_code == 202
        # another forged address does not buy another quota
        assert _post(c, DRAFT, headers={"X-Forwarded-For": "198.51.100.99"}).status_code == 429
    base = live_api(EDIBLE_CAUSTICS_TRUSTED_PROXIES='["127.0.0.21"]')
    with _client(base, "127.0.0.21") as proxy:  # a proxy names each client
        for n in range(3):
            h = {"X-Forwarded-For": f"203.0.113.{n}"}
            assert _post(proxy, DRAFT, headers=h).status_code == 202
        # what a client puts before the proxy's own entry is not believed
        h = {"X-Forwarded-For": "203.0.113.50, 203.0.113.0"}
        assert _post(proxy, DRAFT, headers=h).status_code == 202  # 203.0.113.0's 2nd
        assert _post(proxy, DRAFT, headers=h).status_code == 429


# --- tenants by identity --------------------------------------------------------------------
def test_new_key_of_a_revoked_name_sees_nothing(live_api, settings):
    """Before: a new key of a revoked key's name listed, read and deleted the old jobs."""
    from core import keys

    base = live_api()
    old = keys.create(settings.storage_dir, "bakery", max_active=4)
    with _client(base) as c:
        job = _post(c, DRAFT, headers=bearer(old)).json()["id"]
        keys.revoke(settings.storage_dir, "bakery")
        new = keys.create(settings.storage_dir, "bakery", max_active=4)
        assert c.get("/api/jobs", headers=bearer(new)).json()["total"] == 0
        assert c.get(f"/api/jobs/{job}", headers=bearer(new)).status_code == 404
        assert c.delete(f"/api/jobs/{job}", headers=bearer(new)).status_code == 404
        mine = _post(c, DRAFT, headers=bearer(new)).json()["id"]
        assert [j["id"] for j in c.get("/api/jobs", headers=bearer(new)).json()["jobs"]] == [
            mine]
    assert (settings.storage_dir / job / "params.json").is_file()


# --- no secrets in URLs or logs -------------------------------------------------------------
def test_no_secret_in_links_or_the_log(live_api, settings, api_key):
    """Before: the page's links carried ?token= (13 log lines held the job's token). Now:
    links are signed for one job and one file; the log holds no token and no key."""
    base = live_api()
    with _client(base) as c:
        r = _post(c, DRAFT)
        job, token = r.json()["id"], r.json()["token"]
        (settings.storage_dir / job / "target.png").write_bytes(target_png())
        info = c.get(f"/api/jobs/{job}", headers=bearer(token)).json()
        link = info["links"]["files"]["target.png"]
        assert "sig=" in link and token not in link
        assert c.get(link).status_code == 200
        assert c.get(info["links"]["preview"]).status_code in (200, 404)
        # the link is for that file only, and only until it expires
        assert c.get(link.replace("target.png", "params.json")).status_code == 404
        assert c.get(link.replace("sig=", "sig=x")).status_code == 404
        path, _, query = link.partition("?")
        assert c.get(f"{path}?exp=1&{query.split('&')[1]}").status_code == 404
        # a secret in the query is not taken
        assert c.get(f"/api/jobs/{job}?token={token}").status_code == 404
        assert c.get("/api/jobs", headers=bearer(api_key[1])).status_code == 200
    log = (settings.storage_dir.parent / "uvicorn-0.log").read_text()
    assert f"GET {path}?exp=" in log
    for secret in (token, api_key[1]):
        assert secret not in log.replace(f"?token={token}", "")
    assert log.count("token=") == 1  # the one probe above, refused


def test_idempotency_keeps_no_secret_and_replays_to_its_owner(live_api, settings,
                                                               redis_conn):
    """Before: the record held the job token and webhook secret in plain text for 24 h, and
    clients behind one address replayed each other's answers."""
    base = live_api()
    h = {"Idempotency-Key": "order-42"}
    with _client(base, "127.0.0.30") as c:
        first = _post(c, DRAFT, headers=h).json()
        again = _post(c, DRAFT, headers=h).json()
    assert again == first and first["token"].startswith("ect_")
    stored = b"".join(redis_conn.get(k) or b"" for k in redis_conn.keys("edible-caustics:idem:*"))
    assert stored and first["token"].encode() not in stored and b"ect_" not in stored
    with _client(base, "127.0.0.31") as other:  # another client, the same key
        theirs = _post(other, DRAFT, headers=h).json()
    assert theirs["id"] != first["id"] and theirs["token"] != first["token"]


# --- webhooks -------------------------------------------------------------------------------
class _Hook:
    def __init__(self, status: int, location: str | None = None) -> None:
        self.got: list[str] = []
        outer = self

        class Handler(BaseHTTPRequestHandler):
            def do_POST(self):  # noqa: N802
                self.rfile.read(int(self.headers.get("content-length", 0)))
                outer.got.append(self.path)
                self.send_response(status)
                if location:
                    self.send_header("location", location)
                self.send_header("content-length", "0")
                self.end_headers()

            def log_message(self, *args):
                pass

        self.server = HTTPServer(("127.0.0.1", 0), Handler)
        self.url = f"http://127.0.0.1:{self.server.server_port}/hook"
        threading.Thread(target=self.server.serve_forever, daemon=True).start()

    def close(self) -> None:
        self.server.shutdown()
        self.server.server_close()


def test_webhook_redirect_is_not_followed(redis_conn):
    """Before: a 302 to a private address was followed, unchecked."""
    from core import webhooks as hooks
    from worker import webhooks

    inner = _Hook(200)
    outer = _Hook(302, inner.url.replace("/hook", "/internal"))
    try:
        hooks.schedule(redis_conn, outer.url, hooks.new_secret(), {"type": "job.x"})
        assert webhooks.deliver_due(redis_conn, (60.0,), 5.0, True, ()) == 0
        assert outer.got == ["/hook"] and inner.got == []
        assert redis_conn.zcard(hooks.DUE_KEY) == 1  # a failed delivery, to retry
    finally:
        inner.close()
        outer.close()


def test_webhook_ports_and_pinned_address(monkeypatch):
    """Before: the host was resolved again after it was checked (DNS rebinding)."""
    from core import webhooks as hooks
    from worker import webhooks

    with pytest.raises(ValueError, match="port 80 or 443 only"):
        hooks.check_url("http://example.com:6379/x", False)
    with pytest.raises(ValueError, match="public address"):
        hooks.check_url("http://127.0.0.1/x", False)
    # a name that resolves to a public address, then to loopback: the sender looks it up
    # once, checks that, and connects there (this sandbox reaches no public address: the
    # connection is recorded and refused)
    lookups: list[str] = []
    seen: list[tuple[str, int]] = []

    def getaddrinfo(host, port, *a, **k):
        lookups.append(host)
        ip = "93.184.215.14" if len(lookups) == 1 else "127.0.0.1"
        return [(2, 1, 6, "", (ip, port))]

    def create_connection(address, *a, **k):
        seen.append(address)
        raise ConnectionRefusedError("no network here")

    monkeypatch.setattr(hooks.socket, "getaddrinfo", getaddrinfo)  # the check's lookup
    monkeypatch.setattr(webhooks.socket, "create_connection", create_connection)  # the sender's
    with pytest.raises(ConnectionRefusedError):
        webhooks._post("http://hooks.example/x", hooks.new_secret(), "msg_1", b"{}", 5.0,
                       False, (80, 443))
    assert lookups == ["hooks.example"] and seen == [("93.184.215.14", 80)]


# --- deployment defaults --------------------------------------------------------------------
def test_metrics_need_their_key(live_api, settings):
    """Before: /metrics was open to anyone."""
    base = live_api(EDIBLE_CAUSTICS_METRICS_KEY="m" * 32)
    with _client(base) as c:
        assert c.get("/metrics").status_code == 404
        assert c.get("/metrics", headers=bearer("x" * 32)).status_code == 404
        r = c.get("/metrics", headers=bearer("m" * 32))
        assert r.status_code == 200 and "edible_caustics" in r.text


def test_compose_secrets_made_once_and_env_wins(tmp_path):
    import subprocess
    import sys

    from tests.conftest import ROOT

    out = tmp_path / "env"
    env = {"PATH": "/usr/bin:/bin", "PYTHONPATH": str(ROOT), "REDIS_PASSWORD": "from-dot-env"}
    run = [sys.executable, "-m", "app.core.secrets_env", str(out)]
    assert subprocess.run(run, env=env, timeout=60).returncode == 0
    first = out.read_text()
    assert "export REDIS_PASSWORD=from-dot-env" in first
    values = [line.split("=", 1)[1] for line in first.splitlines()]
    assert len(values) == 7 and len(set(values)) == 7
    assert all(len(v) >= 32 for v in values[1:] if v != "from-dot-env")
    assert subprocess.run(run, env={**env, "REDIS_PASSWORD": "other"}, timeout=60
                          ).returncode == 0
    assert out.read_text() == first  # made on first start only
    compose = (ROOT / "docker-compose.yml").read_text()
    assert "change-me" not in compose and "--requirepass" in compose
    assert '"Read:edible-caustics"' in compose
