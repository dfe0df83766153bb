"""Browser-facing protection, as one pure ASGI middleware (cheap on every status poll).

- Cross-site requests that change something (POST, DELETE, ...) are refused with 403: a
  browser says where a request comes from in ``Sec-Fetch-Site`` (and ``Origin``), so another
  site cannot submit or cancel jobs through a visitor's browser. Clients that are not
  browsers send neither header and are not affected.
- Every answer carries ``X-Content-Type-Options: nosniff``, ``Referrer-Policy: no-referrer``
  (a signed link must not leak to another site) and a CSP whose ``frame-ancestors 'none'``
  forbids framing; the page's CSP allows only its own scripts (and the hash of its one
  inline import map); ``path_csp`` gives other pages theirs (/docs and /redoc:
  ``app.api.docs``).
"""

from __future__ import annotations

import base64
import hashlib
import json
import re
from pathlib import Path

from starlette.types import ASGIApp, Message, Receive, Scope, Send

SAFE_METHODS = {"GET", "HEAD", "OPTIONS"}
_IMPORTMAP = re.compile(r'<script type="importmap">(.*?)</script>', re.S)


def page_csp(index_html: Path | None) -> str:
    scripts = ["'self'"]
    if index_html is not None and index_html.is_file():
        for inline in _IMPORTMAP.findall(index_html.read_text()):
            digest = base64.b64encode(hashlib.sha256(inline.encode()).digest()).decode()
            scripts.append(f"'sha256-{digest}'")
    return ("default-src 'self'; script-src " + " ".join(scripts) + "; style-src 'self'; "
            "img-src 'self' blob: data:; connect-src 'self'; object-src 'none'; "
            "base-uri 'none'; form-action 'self'; frame-ancestors 'none'")




def _cross_site(scope: Scope) -> bool:
    headers = {k.decode("latin-1"): v.decode("latin-1") for k, v in scope["headers"]
               if k in (b"sec-fetch-site", b"origin", b"host")}
    site = headers.get("sec-fetch-site")
    if site is not None:
        return site not in ("same-origin", "none")
    origin = headers.get("origin")
    if origin is None:
        return False
    host = headers.get("host", "")
    return origin == "null" or re.sub(r"^https?://", "", origin) != host


class SecurityMiddleware:
    def __init__(self, app: ASGIApp, index_html: Path | None = None,
                 path_csp: dict[str, str] | None = None) -> None:
        self.app = app
        self.csp = page_csp(index_html).encode()
        self.path_csp = {k: v.encode() for k, v in (path_csp or {}).items()}

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        path: str = scope["path"]
        csp = self.path_csp.get(path, self.csp)
        extra = [(b"x-content-type-options", b"nosniff"), (b"referrer-policy", b"no-referrer"),
                 (b"x-frame-options", b"DENY"), (b"content-security-policy", csp)]

        if scope["method"] not in SAFE_METHODS and _cross_site(scope):
            body = json.dumps({"detail": "Cross-site request refused: use this service's "
                               "own page, or call the API without a browser"}).encode()
            await send({"type": "http.response.start", "status": 403, "headers": [
                (b"content-type", b"application/json"),
                (b"content-length", str(len(body)).encode()), *extra]})
            await send({"type": "http.response.body", "body": body})
            return

        async def send_with_headers(message: Message) -> None:
            if message["type"] == "http.response.start":
                message["headers"] = [*message.get("headers", []), *extra]
            await send(message)

        await self.app(scope, receive, send_with_headers)
