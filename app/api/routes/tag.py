"""The edible tag's preview: the QR code a design would carry, before the design starts.

Cheap and bounded: the text is at most ``DesignParams.tag``'s length, the code is made by
segno (no design, no queue) and drawn at most ``MAX_PREVIEW_PX`` pixels wide.
"""

from __future__ import annotations

import io

from fastapi import APIRouter, Query, Request, Response
from fastapi.exceptions import RequestValidationError

from app.models import errors
from core.form import SPECS, build_params, error

router = APIRouter(prefix="/api", tags=["options"])

MAX_PREVIEW_PX = 480
TAG_MAX = SPECS["tag"].max_length or 400


@router.get(
    "/tag-preview", operation_id="tag_preview",
    summary="The QR code of a tag's text on this jelly, as a PNG, before any design",
    description="Any design field may be given as a query parameter (shape, size_mm, "
    "printer, preset, lamp_diameter_mm, ...): the code's version, error correction and "
    "module size are chosen for that jelly (headers `X-Tag-Version`, "
    "`X-Tag-Error-Correction`, `X-Tag-Module-Mm`). `picture_aspect` (width / height) when "
    "a picture goes beside the code. A text too long for the jelly: 422 naming the longest "
    "text that fits.",
    responses={200: {"content": {"image/png": {}}}, **errors(422)})
def tag_preview(request: Request,
                text: str = Query(min_length=1, max_length=TAG_MAX),
                picture_aspect: float | None = Query(None, gt=0.05, lt=20.0)) -> Response:
    from PIL import Image

    from worker.engine.tag import code_image, plan_tag

    fields = {k: v for k, v in request.query_params.items()
              if k not in ("text", "picture_aspect")}
    params = build_params({**fields, "tag": text})
    try:
        code = plan_tag(params, picture_aspect)
    except ValueError as exc:
        raise RequestValidationError([{**error("text", str(exc), text),
                                       "loc": ["query", "text"]}]) from None
    n = code.modules + 2 * code.quiet
    px = n * max(1, MAX_PREVIEW_PX // n)
    img = Image.fromarray((code_image(code, px) * 255 + 0.5).astype("uint8"))
    buf = io.BytesIO()
    img.save(buf, format="PNG")
    return Response(buf.getvalue(), media_type="image/png", headers={
        "X-Tag-Version": str(code.version), "X-Tag-Error-Correction": code.error,
        "X-Tag-Module-Mm": f"{code.module_mm:.3f}", "X-Tag-Side-Mm": f"{code.side_mm:.2f}",
        "Cache-Control": "no-store"})
