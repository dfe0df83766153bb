"""What the upload form offers: shapes with their default sizes, presets, limits."""

from __future__ import annotations

from fastapi import APIRouter

from app.api.deps import SettingsDep
from core.form import SPECS
from worker.engine.fabrication.printers import PRINTERS
from worker.engine.geometry.shapes import DEFAULT_SIZES_MM
from worker.engine.params import PRESETS, PRESETS_BY_SHAPE, SHAPES, DesignParams

router = APIRouter(prefix="/api", tags=["options"])

SIZE_HINTS = {
    "hemisphere": "diameter, e.g. 104",
    "cube": "edge, e.g. 67",
    "half_cylinder": "length x diameter, e.g. 94x90",
    "rectangular_prism": "width x depth x height, e.g. 100x60x50",
}


def _default_size_text(kind: str) -> str:
    w, d, h = DEFAULT_SIZES_MM[kind]
    given = {"hemisphere": (w,), "cube": (w,), "half_cylinder": (w, d)}.get(kind, (w, d, h))
    return "x".join(f"{v:g}" for v in given)


@router.get("/options", summary="The form: every design parameter (from DesignParams), "
            "shapes, presets, printers and limits")
async def options(settings: SettingsDep) -> dict:
    # async: answered on the event loop, never queued behind uploads in the thread pool
    return {
        "fields": [spec.as_json() for spec in SPECS.values()],
        "printers": {name: {"summary": p.summary, "technology": p.technology,
                            "layer_mm": p.layer_mm, "finish": p.finish.how}
                     for name, p in PRINTERS.items()},
        "shapes": {k: {"default_size_mm": list(DEFAULT_SIZES_MM[k]),
                       "default_size": _default_size_text(k), "size_hint": SIZE_HINTS[k]}
                   for k in SHAPES},
        "presets": {name: DesignParams.from_preset(name).model_dump(mode="json")
                    for name in PRESETS},
        "shape_presets": PRESETS_BY_SHAPE,  # what a preset sets otherwise on that shape
        "defaults": DesignParams().model_dump(mode="json"),
        "limits": {"max_upload_bytes": settings.max_upload_bytes,
                   "max_image_px": settings.max_image_px, "min_image_px": settings.min_image_px,
                   "anonymous": settings.anonymous,
                   "anonymous_max_active": settings.anonymous_max_active,
                   "standard_max_ray_iterations": settings.standard_max_ray_iterations,
                   "standard_max_memory_gb": settings.standard_max_memory_gb,
                   "anonymous_max_seconds": settings.anonymous_max_seconds,
                   "anonymous_max_stored_mb": settings.anonymous_max_stored_mb},
    }
