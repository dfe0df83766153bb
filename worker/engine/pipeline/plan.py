"""A design request checked and fixed before any heavy work: its geometry, extent, image size
and fingerprint. Mitsuba-free (numpy, Pillow, manifold3d), so the API checks a request with
the very rules the engine applies before it enqueues it.
"""

from __future__ import annotations

import hashlib
from dataclasses import dataclass

import numpy as np

from .. import images
from ..fabrication.mold import BED_MM
from ..fabrication.printers import get_printer
from ..fabrication.recipe import check_ior
from ..geometry.shapes import Shape
from ..params import DesignParams
from ..tag import (
    GROUND_SMOOTHING_BY_SHAPE,
    GROUND_SMOOTHING_RAMP_MM,
    default_tag_extent,
    tag_params,
)
from .auto import (
    margin_density,
    picture_fill,
    plate_reach_mm,
    resolved_crease,
    resolved_dark_weight,
    resolved_haze_weight,
    resolved_low_pass_weight,
    resolved_plate_weight,
    resolved_smoothing,
    round_fill,
)
from .plate import Window, round_extent, round_picture, window

PRINTER_BED_MM = BED_MM  # the poster's Creality Ender-3 S1 Pro
MIN_LEVEL_RENDER = 64  # a coarse level's caustic image, long side, px, at the least


@dataclass(frozen=True)
class Plan:
    """A validated design request: everything decided before any heavy work."""

    params: DesignParams
    shape: Shape
    extent_mm: tuple[float, float]
    image_hw: tuple[int, int]
    target: np.ndarray  # (H, W) float64 in [0, 1], resized to image_hw
    fingerprint: str
    print_block: dict  # the printer profile's layers and finish for this shape (printers.py)
    plate: Window  # the plate window around the picture at its pixel pitch (plate.py)


def _image_hw(extent: tuple[float, float], long_side: int) -> tuple[int, int]:
    ex, ey = extent
    if ex >= ey:
        return max(8, round(long_side * ey / ex)), long_side
    return long_side, max(8, round(long_side * ex / ey))


def plan(target: np.ndarray, params: DesignParams) -> Plan:
    """Validate a request and fix its geometry; raises ValueError with what is wrong."""
    target = np.asarray(target, np.float64)
    if target.ndim != 2 or min(target.shape) < 8:
        raise ValueError("the target must be a grayscale image of at least 8 x 8 pixels")
    params = tag_params(params, target.shape[1] / target.shape[0])  # a tag's levels (tag.py)
    if not np.isfinite(target).all() or target.min() < 0:
        raise ValueError("the target has invalid pixel values")
    if target.max() <= 0:
        raise ValueError("the target image is completely black: there is no picture to form")
    shape = Shape.make(params.shape, params.size_mm)
    h_px, w_px = target.shape
    round_ = params.picture_outline == "round"
    extent = params.extent_mm or (round_extent(shape, round_fill(target / target.max()))
                                  if round_ else None) \
        or (default_tag_extent(shape, w_px / h_px) if params.tag
            else shape.default_extent(w_px / h_px, picture_fill(target / target.max(),
                                                               shape.kind)))
    ex, ey = (float(v) for v in extent)
    if not (ex > 0 and ey > 0):
        raise ValueError("the caustic extent must be positive in both directions")
    if round_:  # the ellipse inside the extent must lie under the jelly
        a = np.linspace(0.0, 2.0 * np.pi, 64, endpoint=False)
        inside = shape.contains(0.999 * ex / 2 * np.cos(a), 0.999 * ey / 2 * np.sin(a)).all()
    else:
        inside = shape.contains(np.array([ex / 2, -ex / 2]), np.array([ey / 2, -ey / 2])).all()
    if not inside:
        raise ValueError(
            f"the caustic extent {ex:g} x {ey:g} mm does not fit inside the jelly's footprint "
            f"({shape.width_mm:g} x {shape.depth_mm:g} mm, {shape.kind}); the light passes "
            "through the jelly, so the picture must lie under it"
        )
    _check_bed(shape, params)
    check_ior(params.ior)  # a jelly of agar and sugar can only reach some refractive indices
    if params.light_height_mm <= shape.height_mm + params.max_displacement_mm + 10:
        raise ValueError(
            f"the light at {params.light_height_mm:g} mm is not above the jelly "
            f"({shape.height_mm:g} mm tall); raise it"
        )
    image_hw = _image_hw((ex, ey), params.render_res)
    if round_:  # a round picture shows the picture's middle, cut to the extent's aspect
        target = images.crop_to_aspect(target, ex / ey)
    # (else an extent of another aspect than the image stretches the image to it)
    tgt = np.clip(images.resize_to(target, image_hw), 0.0, 1.0)
    if round_:
        tgt = round_picture(tgt)
        if tgt.max() <= 0:
            raise ValueError("the round picture is completely black: its middle is empty")
    digest = hashlib.sha256()
    digest.update(params.model_dump_json().encode())
    digest.update(np.ascontiguousarray(tgt, np.float32).tobytes())
    # what the defaults resolve to, so that a checkpoint made under other defaults (another
    # version's lambda) is not resumed as this request's
    digest.update(repr((resolved_smoothing(params.smoothing, tgt, shape.kind),
                        resolved_dark_weight(params.dark_weight, tgt),
                        resolved_crease(params.crease, shape.kind),
                        resolved_haze_weight(params.haze_weight, tgt, shape.kind),
                        margin_density(tgt, shape.kind, params.whole_plate),
                        plate_reach_mm(tgt) if params.whole_plate else 0.0,
                        resolved_plate_weight(params.plate_weight, tgt),
                        resolved_low_pass_weight(params.low_pass_weight, tgt,
                                                 shape.kind),
                        (GROUND_SMOOTHING_BY_SHAPE.get(shape.kind), GROUND_SMOOTHING_RAMP_MM)
                        if params.tag else None)
                       ).encode())
    print_block = get_printer(params.printer).print_block(shape)
    return Plan(params, shape, (ex, ey), image_hw, tgt, digest.hexdigest()[:16], print_block,
                window(shape, (ex, ey), image_hw, round_outline=round_))


def _check_bed(shape: Shape, params: DesignParams) -> None:
    """Refuse, before any optimisation, a jelly whose mold or pour box could outgrow the
    printer bed."""
    from ..fabrication.mold import MOLD_LAYER_MM, check_fits_bed, whole_layers_mm
    from ..fabrication.route import pour_box_size_mm

    wall = params.mold_wall_mm
    top = shape.height_mm + params.max_displacement_mm
    check_fits_bed((shape.width_mm + 2 * wall, shape.depth_mm + 2 * wall,
                    whole_layers_mm(top + wall, MOLD_LAYER_MM)), PRINTER_BED_MM)
    check_fits_bed(pour_box_size_mm(shape, top), PRINTER_BED_MM)
