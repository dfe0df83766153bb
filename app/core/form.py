"""Turning the upload form's fields into ``DesignParams``, with errors that name the field."""

from __future__ import annotations

import math
from typing import Any

from fastapi.exceptions import RequestValidationError
from pydantic import ValidationError

from worker.engine.params import PRESETS, SHAPES, DesignParams
from worker.engine.shapes import resolve_size


def _error(field: str, msg: str, value: Any = None) -> RequestValidationError:
    # FastAPI's own 422 shape: {"detail": [{"loc": [...], "msg": ..., "type": ...}]}
    return RequestValidationError(
        [{"loc": ("body", field), "msg": msg, "type": "value_error", "input": value}]
    )


def parse_dims(field: str, text: str | None, count: tuple[int, ...]) -> tuple[float, ...] | None:
    """'104', '100x60x50' or '100 x 60' (x, X, * or ×) as millimetres; None when empty."""
    if text is None or not text.strip():
        return None
    parts = text.lower().replace("×", "x").replace("*", "x").split("x")
    try:
        values = tuple(float(p.strip().removesuffix("mm").strip()) for p in parts)
    except ValueError:
        raise _error(field, f"{field} must be numbers of mm separated by 'x', e.g. "
                     f"{'100x60x50' if 3 in count else '80x60'}", text) from None
    if len(values) not in count:
        want = " or ".join(str(c) for c in count)
        raise _error(field, f"{field} takes {want} number(s), got {len(values)}", text)
    if any(not math.isfinite(v) or v <= 0 for v in values):
        raise _error(field, f"{field} must be positive millimetres", text)
    return values


def build_params(preset: str, fields: dict[str, Any]) -> DesignParams:
    """The preset's parameters with the given fields replaced; raises RequestValidationError."""
    if preset not in PRESETS:
        raise _error("preset", f"unknown preset {preset!r}; choose one of "
                     f"{', '.join(PRESETS)}", preset)
    shape = fields.get("shape") or "hemisphere"
    if shape not in SHAPES:
        raise _error("shape", f"unknown shape {shape!r}; choose one of {', '.join(SHAPES)}",
                     shape)
    try:
        size = resolve_size(shape, fields.get("size_mm"))
    except ValueError as exc:
        raise _error("size_mm", str(exc), fields.get("size_mm")) from None
    try:
        return DesignParams.from_preset(preset, **{**fields, "shape": shape, "size_mm": size})
    except ValidationError as exc:
        errors = []
        for e in exc.errors(include_url=False, include_context=False):
            field = str(e["loc"][0]) if e["loc"] else "params"
            msg = e["msg"].removeprefix("Value error, ")
            errors.append({"loc": ["body", field], "msg": f"{field}: {msg}", "type": e["type"],
                           "input": e.get("input") if e["loc"] else None})
        raise RequestValidationError(errors) from None
    except ValueError as exc:
        raise _error("params", str(exc)) from None
