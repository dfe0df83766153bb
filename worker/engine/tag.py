"""Edible tags: a QR code in the caustic, made from text and read back from the renders.

The code is made by segno (every QR version and error-correction level, exact to ISO/IEC
18004), with the mask pattern that zxing-cpp and OpenCV both read when drawn perfectly
(``readable_mask``: segno's own when they do), and drawn as a phone expects it: dark
modules on a lit ground, with a lit quiet zone of ``quiet_modules`` (readers, OpenCV's among
them, do not read a code drawn inverted; both read a quiet zone of half the ISO standard's
four modules, and a smaller quiet zone leaves larger modules in the same square).

Where the code lies: a square of side ``min(ex, ey)`` of the extent, at its +x end when the
extent is wider than tall (at its -y end otherwise). ``--tag TEXT`` alone makes the extent
that square (the whole picture is the code); with a picture the extent is the picture's
aspect (at most ``PICTURE_SLOT_BY_SHAPE``) plus one square, the picture fitted into the -x
side and the code at the +x side. The layout depends on the extent alone, so the design
reads its own code from ``Plan.extent_mm``.

How large: the modules must be at least ``min_module_mm`` on the plate, the largest of
``MIN_PX_PER_MODULE`` pixels of the optimiser's picture, ``LAMP_BLURS`` times the declared
lamp's blur (``recipe.lamp_blur_mm``: D z / ((H - z) n)) and ``PRINTER_LINES`` times the
thinnest caustic line the printer's printed and finished top resolves
(``RESOLVED_LINE_MM``). The code is the smallest version that holds the text at one of
H, Q, M (the largest modules: the jelly's blur, not damage, is what a reader fights), at
the strongest of those levels that fits it; a text whose code breaks the limit is refused
(``TagTooLong``, a ValueError whose message names the longest prefix of the text that fits).
On the hemisphere a tag's design starts its coarse-to-fine levels where the optimiser's
picture resolves the modules (``tag_params``, which ``plan.plan`` applies).

Reading: ``read_code`` decodes an image with zxing-cpp (the image as it is, then upsampled
to ``READ_PX_PER_MODULE`` pixels a module, then binarised); ``read_block`` is result.json's
``tag`` block. Mitsuba-free (numpy, Pillow, segno, zxing-cpp, OpenCV for the mask): the API
imports it.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from .params import DesignParams
from .pipeline.auto import LINE_ART_DARK_WEIGHT

# Modules of lit quiet zone around the code (``quiet_modules``): ISO/IEC 18004's four, and
# half that on the shapes of QUIET_BY_SHAPE, whose code's square lies inside the lit region:
# there both readers read it, and the larger modules in the same square read more often. The
# cube's code fills its top to the edge and reads less often at two
# (benchmarks/results-tags/after-quiet).
QUIET = 4
QUIET_BY_SHAPE = {"hemisphere": 2, "rectangular_prism": 2}
LEVELS = ("H", "Q", "M")  # error-correction levels tried, most robust first (L: too weak)
MIN_PX_PER_MODULE = 3.0  # the optimiser's picture: pixels a module, at the least
LAMP_BLURS = 2.0  # a module at least this many lamp blurs wide
PRINTER_LINES = 2.0  # ... and this many of the printer's thinnest resolved caustic lines
MIN_MODULE_MM = 0.8  # and never smaller (a phone at a table's distance)
# The thinnest caustic line on the plate (mm) that the printed and finished top resolves,
# per printer profile: benchmarks/results-printing/results.md ("Thinnest resolved caustic
# line", hemisphere, finished column); an unknown profile takes the worst.
RESOLVED_LINE_MM = {"fdm-0.1": 0.3, "fdm-0.2": 0.3, "resin-0.05": 4.0, "resin-0.025": 3.0,
                    "ideal": 0.3}
MAX_TAG_CHARS = 400  # DesignParams.tag's bound; no jelly holds a code this long
TARGET_PX = 512  # the tag target's height in px (plan resamples it to the render size)
READ_PX_PER_MODULE = 8  # readers want a few px a module: renders are upsampled to this
DENOISE_MODULES = 0.2  # the denoising blur, in modules (reader_views)
FLAT_MODULES = (2.0, 1.5)  # the flat fields' scales, in modules
GAMMA = 2.2  # the tone curve of a render shown to a reader
# The mask (readable_mask): both readers must read the code drawn perfectly at these pixels
# a module, with this many dark pixels around it (OpenCV's QRCodeDetector misses some masks
# of some texts; benchmarks/results-tags/after-mask).
MASK_CHECK_PX = (4, 6, 9)
MASK_CHECK_PAD_PX = 20
# A module is faint in a render (``faint_modules``) when its centre's light, the render
# blurred as every figure is (checks.metrics.JUDGE_BLUR_PX), is on the wrong side of these
# shares of the lit modules' median; more than FAINT_SHARE of the code's modules faint in a
# render is a warning in the tag block's summary, which names the next mask to try. The
# designs that read poorly leave more than that faint, the others a small fraction of it
# (benchmarks/results-tags/after-faint).
FAINT_LIT = 0.6
FAINT_DARK = 0.35
FAINT_SHARE = 0.01  # of the code's modules, its quiet zone's included
# A design whose request names no mask looks at its optimiser's own picture FAINT_CHECK of
# the way into its last level; more than FAINT_CHECK_SHARE of the code's modules faint
# there, it starts again with the next readable mask (design.py). Only where that picture
# tells a faint code from a good one (benchmarks/results-tags/after-faint, after-smooth):
# the hemisphere at its tag smoothing (SMOOTHING_BY_SHAPE), with the modules at least
# FAINT_CHECK_MIN_PX of its pixels. Earlier in the level the good masks are still faint;
# later the bad ones have caught up. On the cube (still settling this early in its short
# last level), the prism (every mask alike) and a picture beside a code (every mask faint
# there: ``checks_faint``) the mask is kept and only warned of.
FAINT_CHECK = 40 / 300
FAINT_CHECK_SHARE = 0.0065
FAINT_CHECK_SHAPES = ("hemisphere",)
FAINT_CHECK_MIN_PX = 5.0
MIN_PICTURE_SHARE = 0.25  # with a picture, the picture's part of the extent's width
# A tag's design on these shapes makes at most this many coarse-to-fine steps (tag_params):
# below 128 px the optimiser's picture has under 2 px a module, so the coarse levels draw the
# code as a grey square whose dark modules the finer levels never clear. Hemisphere,
# standard, benchmarks/tags.py (dark/lit: mean light at dark over lit module centres,
# exported): the URL 1/12 reads at 3 steps (dark/lit 0.23), 5/12 at 1 (0.10); the short
# code 12/12 at both (0.03 / 0.04). The cube's URL read 9/12 at 3 steps and 1/12 at 1, so
# it keeps the preset's.
UPSAMPLING_STEPS_BY_SHAPE = {"hemisphere": 1}
# ... and smooths its top more than line art's (auto.LINE_ART_SMOOTHING_BY_SHAPE): a
# smoother top draws fewer faint modules and fewer stray specks; much smoother, the modules
# blur (benchmarks/results-tags/after-smooth).
SMOOTHING_BY_SHAPE = {"hemisphere": 3.0e8}
# ... and beside a picture smoother still: on its lit ground (PICTURE_GROUND_BY_SHAPE) that
# top reads more often than a code alone's smoothing, and much smoother the modules blur
# (benchmarks/results-tags/after-picture-smooth)
PICTURE_SMOOTHING_BY_SHAPE = {"hemisphere": 1.0e9}
# ... and pulls the light out of its dark modules harder than line art's haze term does
# (auto.LINE_ART_HAZE_WEIGHT_BY_SHAPE): the light left in the dark modules of the finders
# and timing lines is what OpenCV's decoder gives up on when it reads a render as it is
# (benchmarks/results-tags/after-haze).
HAZE_BY_SHAPE = {"hemisphere": 1.0}
# ... and beside a picture weighs the light's large-scale balance again (the low-pass term,
# optimize._loss_terms ``low``), without which the picture's lit ground falls dark toward the
# rim and glows about the picture; more of it starts to cost the code's reads
# (benchmarks/results-tags/after-low-pass has the weights tried) ...
PICTURE_LOW_PASS_BY_SHAPE = {"hemisphere": 4.0}
# ... and smooths the top this many times more where its light falls on the picture's side
# (``smoothing_weights``) than under the code: the picture's flat ground is drawn by a gentle
# curvature that the code's smoothing leaves speckled at the pixel's scale, and a top that
# smooth everywhere blurs the code's modules (benchmarks/results-tags/after-ground-smoothing
# and after-ground-30 have the factors tried and the reads; past 30 the heart's strokes
# soften more than its ground gains).
GROUND_SMOOTHING_BY_SHAPE = {"hemisphere": 30.0}
GROUND_SMOOTHING_RAMP_MM = 6.0  # from the code's side's weight to the ground's, on the top
# With a picture, the picture's part is drawn on a lit ground of this share of its white
# (tag_target): a black ground there asks the dome to carry the light that falls on the
# picture's half across to the code's, 20-40 mm sideways, which its relief cannot; the light
# left behind hazed the picture and starved the code (benchmarks/results-tags/after-ground).
PICTURE_GROUND_BY_SHAPE = {"hemisphere": 0.3}
# ... and its part of the extent is at most this many of the code's side wide (the picture
# is fitted into it): inside the hemisphere's lit disk a narrower extent is a taller one, so
# the code's square and its modules are larger, and the readers meet less ray noise a
# module (benchmarks/results-tags/after-slot).
PICTURE_SLOT_BY_SHAPE = {"hemisphere": 0.6}


class TagTooLong(ValueError):
    """The tag's text does not fit on this jelly as a code a phone can read."""


@dataclass(frozen=True)
class TagCode:
    """One code: its text, segno's symbol and where it lies on the plate (mm)."""

    text: str
    version: int
    error: str  # "H", "Q" or "M"
    matrix: np.ndarray  # (n, n) bool, True = dark module, without the quiet zone
    side_mm: float  # the code's square with its quiet zone
    box_mm: tuple[float, float, float, float]  # (x0, y0, x1, y1) of that square, plate mm
    mask: int = 0  # the mask pattern it is drawn with (0-7)
    quiet: int = QUIET  # modules of lit quiet zone around it (``quiet_modules``)

    @property
    def modules(self) -> int:
        return int(self.matrix.shape[0])

    @property
    def module_mm(self) -> float:
        return self.side_mm / (self.modules + 2 * self.quiet)


# --- where and how large -------------------------------------------------------------------
def code_box(extent_mm: tuple[float, float]) -> tuple[float, float, float, float]:
    """The code's square (x0, y0, x1, y1) in plate mm for a centred extent (see the module)."""
    ex, ey = (float(v) for v in extent_mm)
    s = min(ex, ey)
    if ex >= ey:
        return (ex / 2 - s, -ey / 2, ex / 2, ey / 2)
    return (-ex / 2, -ey / 2, ex / 2, -ey / 2 + s)


def tag_extent(params: DesignParams, picture_aspect: float | None) -> tuple[float, float]:
    """The extent of a tag design: ``params.extent_mm``, or ``default_tag_extent`` for a
    square (the code alone) or for the picture's aspect (width / height), at most the
    shape's ``PICTURE_SLOT_BY_SHAPE``, plus one square."""
    if params.extent_mm is not None:
        return (float(params.extent_mm[0]), float(params.extent_mm[1]))
    from .geometry.shapes import Shape

    if picture_aspect is None:
        aspect = 1.0
    else:
        slot = PICTURE_SLOT_BY_SHAPE.get(params.shape, math.inf)
        aspect = min(float(picture_aspect), slot) + 1.0
    return default_tag_extent(Shape.make(params.shape, params.size_mm), aspect)


def default_tag_extent(shape: Any, aspect: float) -> tuple[float, float]:
    """A tag design's default extent of ``aspect`` (width / height) on ``shape``: the shape's
    default extent (``Shape.default_extent``), but for a code alone (a square) where the lit
    region is a square too (the cube; the hemisphere's is its disk's square already): there
    it is all of that region. The margin that the default leaves a line drawing is for its
    black background's light; the code's quiet zone is lit ground that takes it, and larger
    modules read better. The rectangular prism, whose lit region is not a square, keeps the
    default: a code the size of its depth reads no better (benchmarks/results-tags/after-fill)."""
    lx, ly = shape.lit_half_extents()
    whole = _square(aspect) and _square(lx / ly)
    ex, ey = shape.default_extent(aspect, 1.0 if whole else None)
    return (float(ex), float(ey))


def min_module_mm(params: DesignParams, extent_mm: tuple[float, float]) -> dict[str, float]:
    """The smallest module this jelly shows to a reader, and the three limits behind it (mm):
    ``render`` (MIN_PX_PER_MODULE pixels of the optimiser's picture), ``lamp`` (LAMP_BLURS
    lamp blurs), ``printer`` (PRINTER_LINES resolved lines) and ``module`` (the largest)."""
    from .fabrication.recipe import lamp_blur_mm
    from .geometry.shapes import Shape

    shape = Shape.make(params.shape, params.size_mm)
    px_mm = max(extent_mm) / params.render_res
    top = shape.height_mm
    blur = (lamp_blur_mm(params.lamp_diameter_mm, params.light_height_mm, top, params.ior)
            if params.light_height_mm > top else 0.0)
    line = RESOLVED_LINE_MM.get(params.printer, max(RESOLVED_LINE_MM.values()))
    limits = {"render": MIN_PX_PER_MODULE * px_mm, "lamp": LAMP_BLURS * blur,
              "printer": PRINTER_LINES * line, "floor": MIN_MODULE_MM}
    return {**{k: round(v, 3) for k, v in limits.items()}, "module": max(limits.values())}


def _symbol(text: str, error: str, version: int | None = None, mask: int | None = None
            ) -> Any:
    """segno's QR code of ``text`` (never a Micro QR), or None when it does not fit."""
    import segno

    try:
        return segno.make(text, error=error.lower(), version=version, mask=mask, micro=False,
                          boost_error=False)
    except segno.DataOverflowError:
        return None


def _matrix(sym: Any) -> np.ndarray:
    """segno's symbol as an (n, n) bool array, True = dark, without the quiet zone."""
    return np.array([[bool(v) for v in row] for row in sym.matrix], bool)


def quiet_modules(shape: str) -> int:
    """The quiet zone, in modules, of a code on ``shape`` (``QUIET_BY_SHAPE``, else QUIET)."""
    return QUIET_BY_SHAPE.get(shape, QUIET)


def _lit_grid(matrix: np.ndarray, quiet: int = QUIET) -> np.ndarray:
    """(n + 2 quiet)^2 float32, one value a module: 1 lit, 0 dark, the quiet zone lit."""
    n = matrix.shape[0] + 2 * quiet
    grid = np.ones((n, n), np.float32)
    grid[quiet:-quiet, quiet:-quiet] = ~matrix
    return grid


def _both_read(sym: Any, text: str, quiet: int = QUIET) -> bool:
    """zxing-cpp and OpenCV's QRCodeDetector each read ``text`` from the code drawn perfectly
    at every one of MASK_CHECK_PX pixels a module, on MASK_CHECK_PAD_PX of dark plate."""
    import cv2

    grid = (_lit_grid(_matrix(sym), quiet) * 255).astype(np.uint8)
    for ppm in MASK_CHECK_PX:
        img = np.pad(np.kron(grid, np.ones((ppm, ppm), np.uint8)), MASK_CHECK_PAD_PX)
        if zxing_read(img) != [text] or cv2.QRCodeDetector().detectAndDecode(img)[0] != text:
            return False
    return True


@functools.lru_cache(maxsize=1024)
def mask_readable(text: str, error: str, version: int, mask: int, quiet: int = QUIET
                  ) -> bool:
    """Whether both readers read the code of ``text`` drawn perfectly with ``mask`` and a
    quiet zone of ``quiet`` modules."""
    return _both_read(_symbol(text, error, version, mask), text, quiet)


def next_readable_mask(text: str, error: str, version: int, tried: tuple[int, ...] = (),
                       quiet: int = QUIET) -> int | None:
    """The first mask not in ``tried`` that both readers read drawn perfectly, in the order
    segno's own choice (ISO 18004's penalty rule), then 0 to 7; None when none is left."""
    default = int(_symbol(text, error, version).mask)
    for mask in [default] + [m for m in range(8) if m != default]:
        if mask not in tried and mask_readable(text, error, version, mask, quiet):
            return mask
    return None


@functools.lru_cache(maxsize=256)
def readable_mask(text: str, error: str, version: int, quiet: int = QUIET) -> int:
    """The mask pattern the code of ``text`` is drawn with when the request names none:
    segno's own choice when both readers read it drawn perfectly, else the first of the
    other seven that both read (``next_readable_mask``), else segno's. The mask changes
    which modules are dark, never the version or the module size."""
    mask = next_readable_mask(text, error, version, quiet=quiet)
    return int(_symbol(text, error, version).mask) if mask is None else mask


def choose_code(text: str, params: DesignParams, extent_mm: tuple[float, float]) -> TagCode:
    """The code for ``text`` on this jelly: the first of LEVELS whose smallest version keeps
    the modules at least ``min_module_mm``, drawn with ``params.tag_mask`` or, without it,
    ``readable_mask``'s; raises TagTooLong (naming the longest prefix of ``text`` that fits)
    when none does, ValueError for an empty text or a mask a reader misses."""
    if not text:
        raise ValueError("tag: the text is empty; give the text the code should carry")
    box = code_box(extent_mm)
    side = box[2] - box[0]
    need = min_module_mm(params, extent_mm)["module"]
    q = quiet_modules(params.shape)
    best = None  # the smallest version (the largest modules); at a tie the stronger level
    for level in LEVELS:
        sym = _symbol(text, level)
        if sym is not None and (best is None or sym.version < best.version):
            best = sym
    if best is not None and side / (best.symbol_size(border=0)[0] + 2 * q) >= need:
        if params.tag_mask is None:
            mask = readable_mask(text, best.error, int(best.version), q)
        elif mask_readable(text, best.error, int(best.version), params.tag_mask, q):
            mask = params.tag_mask
        else:
            raise ValueError(
                f"tag_mask: zxing-cpp or OpenCV misses this code drawn perfectly with mask "
                f"{params.tag_mask}; choose another mask (0-7) or leave it empty to have one "
                "chosen")
        if mask != best.mask:
            best = _symbol(text, best.error, best.version, mask)
        return TagCode(text, int(best.version), best.error, _matrix(best), side, box,
                       int(best.mask), q)
    raise TagTooLong(_too_long(text, side, need, params, extent_mm))


def _too_long(text: str, side: float, need: float, params: DesignParams,
              extent_mm: tuple[float, float]) -> str:
    """The refusal's message: the longest prefix of ``text`` that fits, or why none can."""
    q = quiet_modules(params.shape)
    max_version = math.floor((side / need - 2 * q - 17) / 4)
    limits = min_module_mm(params, extent_mm)
    why = {"render": f"{MIN_PX_PER_MODULE:g} px of a {params.render_res} px render",
           "lamp": f"{LAMP_BLURS:g} blurs of the {params.lamp_diameter_mm:g} mm lamp",
           "printer": f"{PRINTER_LINES:g} of the finest lines printer {params.printer} makes",
           "floor": "the smallest module a phone reads here"}
    binding = max((k for k in why), key=lambda k: limits[k])
    where = (f"on this {params.shape.replace('_', ' ')} the code's square is {side:.1f} mm and "
             f"its modules must be at least {need:.2f} mm ({why[binding]})")
    if max_version < 1:
        return (f"tag: no QR code fits: {where}, which leaves room for fewer than the "
                f"{21 + 2 * q} modules of the smallest code; use a larger jelly, a smaller lamp, "
                "a finer printer or a larger render_res (the standard preset)")
    level = LEVELS[-1]
    lo, hi = 0, len(text)  # the longest prefix that fits is text[:lo]
    while lo < hi:
        mid = (lo + hi + 1) // 2
        if _symbol(text[:mid], level, max_version) is not None:
            lo = mid
        else:
            hi = mid - 1
    return (f"tag: the text is too long for this jelly ({len(text)} characters): {where}, "
            f"so a code of at most version {max_version} ({17 + 4 * max_version} modules, "
            f"error correction {level}); the longest start of this text that fits is "
            f"{lo} characters: {text[:lo]!r}")


def tag_params(params: DesignParams, target_aspect: float) -> DesignParams:
    """The parameters a tag's design runs with: ``params`` with at most the shape's
    ``UPSAMPLING_STEPS_BY_SHAPE`` coarse-to-fine steps (for a code alone, a target of
    ``target_aspect`` (width / height) 1, fewer levels of as many iterations each as the
    request's: the standard preset's 600 over four levels are 300 over two; beside a picture
    the same iterations over fewer levels, the last taking as many as a level of the
    request's, 150 of the standard 600, and the coarse level the rest) and, unless the
    request sets its own, the shape's ``SMOOTHING_BY_SHAPE`` (beside a picture
    ``PICTURE_SMOOTHING_BY_SHAPE``) and ``HAZE_BY_SHAPE`` (beside a picture also
    ``PICTURE_LOW_PASS_BY_SHAPE``'s low-pass weight), line art's dark weight and plate
    weight (``auto.LINE_ART_DARK_WEIGHT``, 0) and the raw render's loss (``judged_loss``
    False); ``params`` itself without a tag."""
    if not params.tag:
        return params
    update: dict[str, Any] = {}
    alone = _square(target_aspect)  # a code alone (beside a picture the target is wider)
    steps = UPSAMPLING_STEPS_BY_SHAPE.get(params.shape)
    if steps is not None and params.upsampling_steps > steps:
        update["upsampling_steps"] = steps
        from .pipeline.optimize import level_share

        # a level's iterations as the request's levels have them; beside a picture the
        # coarse level takes the rest, so the last, costliest level is a picture's
        per_level = level_share(params)
        if alone:
            update["iterations"] = min(params.iterations, per_level * (steps + 1))
        elif params.last_level_iterations is None:
            update["last_level_iterations"] = min(params.iterations, per_level)
    smoothing = (SMOOTHING_BY_SHAPE if alone else PICTURE_SMOOTHING_BY_SHAPE).get(params.shape)
    if params.smoothing is None and smoothing is not None:
        update["smoothing"] = smoothing
    if params.haze_weight is None and params.shape in HAZE_BY_SHAPE:
        update["haze_weight"] = HAZE_BY_SHAPE[params.shape]
    if not alone and params.low_pass_weight is None and params.shape in PICTURE_LOW_PASS_BY_SHAPE:
        update["low_pass_weight"] = PICTURE_LOW_PASS_BY_SHAPE[params.shape]
    # a code is line art, whatever a lit ground beside it makes of the composed target's
    # tones (auto.line_art_share reads a picture's grey ground as a photograph's)
    if params.dark_weight is None:
        update["dark_weight"] = LINE_ART_DARK_WEIGHT
    if params.plate_weight is None:
        update["plate_weight"] = 0.0
    # the readers read the render as it is: the raw caustic must hold the modules, which a
    # loss blurred as the figures are leaves speckled at the pixel's scale
    # (benchmarks/results-tags/after-slot)
    if params.judged_loss is None:
        update["judged_loss"] = False
    return params.model_copy(update=update) if update else params


def start_refines(params: DesignParams, extent_mm: tuple[float, float]) -> bool:
    """Whether the design's optimal-transport start refines its heights on the image
    (``ot.refine_image``): always, but for a code alone (a tag on a square extent, the
    code's square the whole of it). The refinement fits the target at 64 px, where a module
    is about a pixel: for some codes it scatters the code's light into an even grey that
    scores better there than the map's sharp cells, and the optimiser does not clear that
    grey (benchmarks/results-tags/after-start). A picture beside a code keeps it."""
    ex, ey = extent_mm
    return not (params.tag and _square(ex / ey))


def smoothing_weights(p: Any) -> Any:
    """For a plan (``plan.Plan``) of a picture beside a code on a shape of
    ``GROUND_SMOOTHING_BY_SHAPE``, the smoothing term's weight per heightmap cell
    (``optimize.optimize``'s ``smoothing_weights``): a function of the grid's (rows, columns)
    that gives 1 where the top's light goes to the code and the shape's factor where it goes
    to the picture, rising over ``GROUND_SMOOTHING_RAMP_MM`` of the top; None otherwise
    (a code alone, a picture without a code, the other shapes). Where the light
    goes is read from the light's flux over the undisplaced top, in the order of the axis
    along which the picture and the code lie side by side: the top's share before the split
    is the target's share on the picture's side (a transport map keeps that order)."""
    prm = p.params
    factor = GROUND_SMOOTHING_BY_SHAPE.get(prm.shape)
    ex, ey = (float(v) for v in p.extent_mm)
    if not prm.tag or factor is None or _square(ex / ey):
        return None
    x0, _, _, y1 = code_box((ex, ey))
    t = np.asarray(p.target, np.float64)
    h, w = t.shape
    if ex >= ey:  # the code on the right: the picture where x < x0
        share = float(t[:, (np.arange(w) + 0.5) * ex / w - ex / 2 < x0].sum() / t.sum())
    else:  # the code below: the picture where y > y1
        share = float(t[ey / 2 - (np.arange(h) + 0.5) * ey / h > y1].sum() / t.sum())

    from .geometry.shapes import smoothstep
    from .pipeline.ot import source_flux

    def weights(grid_hw: tuple[int, int]) -> np.ndarray:
        x, y = p.shape.grid_xy(*grid_hw)
        u = (x if ex >= ey else -y).ravel()  # the picture's side first
        m = source_flux(p.shape, prm.light_height_mm, x, y).ravel()
        order = np.argsort(u, kind="stable")
        cum = np.cumsum(m[order])
        split = u[order[min(int(np.searchsorted(cum, share * cum[-1])), u.size - 1)]]
        ramp = smoothstep((split - u.reshape(x.shape)) / GROUND_SMOOTHING_RAMP_MM)
        return 1.0 + (factor - 1.0) * ramp

    return weights


def _square(aspect: float) -> bool:
    """Whether width / height ``aspect`` is a square's: a tag's extent of a code alone."""
    return math.isclose(aspect, 1.0, rel_tol=1e-6)


def plan_tag(params: DesignParams, picture_aspect: float | None = None) -> TagCode:
    """The code of ``params.tag`` on this jelly (see ``choose_code``); ``picture_aspect``
    (width / height) when a picture goes beside it."""
    if not params.tag:
        raise ValueError("tag: the design has no tag")
    if params.picture_outline == "round":
        raise ValueError(
            "tag: a round picture outline would cut off the code's corners, where its finder "
            "patterns are; leave picture_outline as rectangle for a design with a tag")
    extent = tag_extent(params, picture_aspect)
    if picture_aspect is not None and extent[0] < (1 + MIN_PICTURE_SHARE) * extent[1]:
        raise ValueError(
            f"tag: the extent {extent[0]:g} x {extent[1]:g} mm leaves no room for the picture "
            "beside the code; give a wider extent or leave it empty")
    return choose_code(params.tag, params, extent)


# --- the target ----------------------------------------------------------------------------
def code_image(code: TagCode, size_px: int) -> np.ndarray:
    """(size_px, size_px) float in [0, 1]: the code with its quiet zone, 1 lit and 0 dark,
    each pixel the share of it that is lit (module edges area-averaged)."""
    from PIL import Image

    grid = _lit_grid(code.matrix, code.quiet)
    n = grid.shape[0]
    k = max(1, math.ceil(4 * size_px / n))
    fine = np.kron(grid, np.ones((k, k), np.float32))
    img = Image.fromarray(fine).resize((size_px, size_px), Image.Resampling.BOX)
    return np.clip(np.asarray(img, np.float64), 0.0, 1.0)


def tag_target(picture: np.ndarray | None, params: DesignParams) -> np.ndarray:
    """The design's target for ``params.tag``: the code alone (``picture`` None) or the
    picture (H, W in [0, 1]) with the code beside it, laid out over ``tag_extent`` as
    ``code_box`` says, the picture's part on the shape's lit ground
    (``PICTURE_GROUND_BY_SHAPE``: its black at that share of white; black on the other
    shapes); raises TagTooLong / ValueError as ``plan_tag``."""
    aspect = None if picture is None else picture.shape[1] / picture.shape[0]
    code = plan_tag(params, aspect)
    ex, ey = tag_extent(params, aspect)
    h = TARGET_PX
    w = max(8, round(h * ex / ey))
    out = np.zeros((h, w), np.float64)
    r0, c0, side = _code_slot((h, w), (ex, ey), code)
    out[r0:r0 + side, c0:c0 + side] = code_image(code, side)
    if picture is not None:
        from .images import resize_to

        pw = max(1, c0) if ex >= ey else w
        ph = h if ex >= ey else max(1, r0)
        pa = picture.shape[1] / picture.shape[0]
        fw, fh = (pw, max(1, round(pw / pa))) if pw / ph < pa else (max(1, round(ph * pa)), ph)
        pic = np.clip(resize_to(picture, (fh, fw)), 0.0, 1.0)
        ground = PICTURE_GROUND_BY_SHAPE.get(params.shape, 0.0)
        out[:ph, :pw] = ground
        oy, ox = (ph - fh) // 2, (pw - fw) // 2
        out[oy:oy + fh, ox:ox + fw] = ground + (1.0 - ground) * pic
    return out


def _code_slot(hw: tuple[int, int], extent_mm: tuple[float, float], code: TagCode
               ) -> tuple[int, int, int]:
    """(row, column, side) in px of the code's square in a target of ``hw`` pixels over
    ``extent_mm`` (row 0 is the +y edge)."""
    h, w = hw
    ex, ey = extent_mm
    x0, y0, x1, y1 = code.box_mm
    c0 = round((x0 + ex / 2) / ex * w)
    r0 = round((ey / 2 - y1) / ey * h)
    return r0, c0, min(w - c0, h - r0, round((x1 - x0) / ex * w))


def redraw_code(target: np.ndarray, params: DesignParams, extent_mm: tuple[float, float]
                ) -> np.ndarray:
    """``target`` (a tag's target over ``extent_mm``, of any size) with its code's square
    drawn again as ``params`` makes the code (with another ``tag_mask``); the picture beside
    the code is kept."""
    code = choose_code(params.tag, params, extent_mm)
    out = np.array(target, np.float64)
    r0, c0, side = _code_slot(out.shape, extent_mm, code)
    out[r0:r0 + side, c0:c0 + side] = code_image(code, side)
    return out


def design_target(picture: np.ndarray | None, params: DesignParams) -> np.ndarray:
    """What the design is asked to draw: the picture, or with ``params.tag`` the tag's target
    (``tag_target``). The one place the CLI, the API and the worker make it."""
    if params.tag:
        return tag_target(picture, params)
    if picture is None:
        raise ValueError("a design needs a picture, a tag, or both")
    return picture


# --- reading -------------------------------------------------------------------------------
def _to_u8(img: np.ndarray) -> np.ndarray:
    """A render (linear flux) as a camera's 8-bit picture of it: the 99th percentile white,
    the sRGB-like gamma of ``images.save_caustic_png`` (a phone's picture has one too)."""
    a = np.asarray(img, np.float64)
    top = float(np.percentile(a, 99.0)) or float(a.max()) or 1.0
    return (np.clip(a / top, 0.0, 1.0) ** (1 / GAMMA) * 255.0 + 0.5).astype(np.uint8)


def reader_views(img: np.ndarray, px_per_module: float) -> list[tuple[str, np.ndarray]]:
    """The images a reader is shown, in turn: the render as 8-bit grey (``_to_u8``); then
    denoised, as a phone sees the light (a render of finitely many rays is speckled with
    Monte Carlo noise that a lamp's light has not): blurred by DENOISE_MODULES of a module,
    divided by its own light over each of FLAT_MODULES modules (the plate's slow fall-off,
    which a phone's exposure and its reader's local threshold even out) and upsampled to
    READ_PX_PER_MODULE pixels a module; then the first of those binarised at Otsu's
    threshold."""
    from PIL import Image
    from scipy import ndimage

    a = np.asarray(img, np.float64)
    views = [("as is", _to_u8(a))]
    ppm = max(px_per_module, 1e-6)
    soft = ndimage.gaussian_filter(a, DENOISE_MODULES * ppm, mode="nearest")
    f = READ_PX_PER_MODULE / ppm
    floor = 1e-12 * max(float(a.max()), 1e-300)
    for flat_modules in FLAT_MODULES:
        flat = soft / np.maximum(ndimage.gaussian_filter(a, flat_modules * ppm,
                                                         mode="nearest"), floor)
        grey = Image.fromarray(_to_u8(flat))
        if f > 1.25:
            grey = grey.resize((round(a.shape[1] * f), round(a.shape[0] * f)),
                               Image.Resampling.BILINEAR)
        views.append((f"denoised, flat {flat_modules:g}", np.asarray(grey, np.uint8)))
    den = views[1][1]
    views.append(("binarised", np.where(den > _otsu(den), 255, 0).astype(np.uint8)))
    return views


def _otsu(u8: np.ndarray) -> int:
    """Otsu's threshold of an 8-bit image (the between-class variance's maximum)."""
    hist = np.bincount(u8.ravel(), minlength=256).astype(np.float64)
    w = np.cumsum(hist)
    m = np.cumsum(hist * np.arange(256))
    total, mean = w[-1], m[-1]
    with np.errstate(divide="ignore", invalid="ignore"):
        between = (mean * w - m * total) ** 2 / (w * (total - w))
    if not np.isfinite(between).any():  # one grey level: nothing to split
        return int(u8.flat[0]) if u8.size else 0
    return int(np.nanargmax(np.where(np.isfinite(between), between, np.nan)))


def zxing_read(u8: np.ndarray) -> list[str]:
    """The texts of the QR codes zxing-cpp finds in an 8-bit grey image."""
    import zxingcpp

    found = zxingcpp.read_barcodes(np.ascontiguousarray(u8), formats=zxingcpp.BarcodeFormat.QRCode)
    return [b.text for b in found if b.valid]


def read_code(img: np.ndarray, px_per_module: float, reader=zxing_read) -> dict[str, Any]:
    """What ``reader`` reads from a render (any (H, W) non-negative image): ``text`` (None
    when it finds no code) and ``view`` (which of ``reader_views`` it came from). The first
    view that yields a code gives the read."""
    for name, view in reader_views(img, px_per_module):
        texts = reader(view)
        if texts:
            return {"text": texts[0], "view": name}
    return {"text": None, "view": None}


def crop_code(img: np.ndarray, extent_mm: tuple[float, float], code: TagCode,
              margin: float = 0.08) -> tuple[np.ndarray, float]:
    """The code's square of a render over ``extent_mm`` (plus ``margin`` of its side each way,
    within the image) and its pixels per module."""
    h, w = img.shape
    ex, ey = extent_mm
    x0, y0, x1, y1 = code.box_mm
    m = margin * (x1 - x0)
    c0 = max(0, math.floor((x0 - m + ex / 2) / ex * w))
    c1 = min(w, math.ceil((x1 + m + ex / 2) / ex * w))
    r0 = max(0, math.floor((ey / 2 - y1 - m) / ey * h))
    r1 = min(h, math.ceil((ey / 2 - y0 + m) / ey * h))
    return img[r0:r1, c0:c1], code.module_mm * w / ex


def module_levels(img: np.ndarray, extent_mm: tuple[float, float], code: TagCode
                  ) -> np.ndarray:
    """(n + 2 quiet)^2: the light at each module's centre (the quiet zone's included) of a
    render over ``extent_mm``, blurred as every figure is (``metrics.judged``), over the lit
    modules' median."""
    from scipy import ndimage

    from .checks.metrics import judged

    a = judged(np.asarray(img, np.float64))
    h, w = a.shape
    ex, ey = extent_mm
    x0, y0, x1, y1 = code.box_mm
    n = code.modules + 2 * code.quiet
    t = (np.arange(n) + 0.5) / n
    cols = (x0 + t * (x1 - x0) + ex / 2) / ex * w - 0.5
    rows = (ey / 2 - (y1 - t * (y1 - y0))) / ey * h - 0.5
    rr, cc = np.meshgrid(rows, cols, indexing="ij")
    v = ndimage.map_coordinates(a, [rr, cc], order=1, mode="nearest")
    lit = float(np.median(v[_lit_grid(code.matrix, code.quiet) > 0.5]))
    return v / lit if lit > 0 else np.zeros_like(v)


def faint_modules(img: np.ndarray, extent_mm: tuple[float, float], code: TagCode) -> int:
    """How many modules of a render are faint: lit ones under FAINT_LIT of the lit modules'
    median, dark ones over FAINT_DARK of it (``module_levels``)."""
    v = module_levels(img, extent_mm, code)
    lit = _lit_grid(code.matrix, code.quiet) > 0.5
    return int(((lit & (v < FAINT_LIT)) | (~lit & (v > FAINT_DARK))).sum())


def grid_modules(code: TagCode) -> int:
    """The modules ``faint_modules`` looks at: the symbol's and its quiet zone's."""
    return (code.modules + 2 * code.quiet) ** 2


def checks_faint(params: DesignParams, code: TagCode, px_per_module: float,
                 extent_mm: tuple[float, float]) -> bool:
    """Whether a design's optimiser looks for a faint code (``FAINT_CHECK``): no mask named,
    a code alone (a square ``extent_mm``), a shape of FAINT_CHECK_SHAPES, its picture at
    ``px_per_module`` resolving the modules. A code beside a picture is never drawn again:
    the check was measured on codes alone, and beside a picture a code leaves many times the
    check's share faint whatever its mask (benchmarks/results-tags/after-quiet), so the check
    cannot tell one mask from another there."""
    ex, ey = extent_mm
    return (params.tag_mask is None and _square(ex / ey) and params.shape in FAINT_CHECK_SHAPES
            and px_per_module >= FAINT_CHECK_MIN_PX)


def too_faint(faint: int, code: TagCode, share: float = FAINT_SHARE) -> bool:
    """Whether ``faint`` modules are more than ``share`` of ``grid_modules``."""
    return faint > share * grid_modules(code)


def read_render(img: np.ndarray, extent_mm: tuple[float, float], code: TagCode
                ) -> dict[str, Any]:
    """One render's read by zxing-cpp: ``text`` read (None: nothing read), ``exact`` (the
    tag's text exactly), the ``view`` it was read from (``reader_views``) and its
    ``faint_modules``."""
    img = np.asarray(img, np.float64)
    crop, ppm = crop_code(img, extent_mm, code)
    r = read_code(crop, ppm)
    return {**r, "exact": r["text"] == code.text, "px_per_module": round(ppm, 2),
            "faint_modules": faint_modules(img, extent_mm, code)}


def add_read(block: dict[str, Any] | None, p: Any, name: str, img: np.ndarray,
             lamp_mm: float | None = None) -> dict[str, Any]:
    """``block`` (result.json's ``tag`` block so far, or None) with the read of one more
    render of the plan ``p`` (``plan.Plan``): a check the design must pass (``reads``), or,
    with ``lamp_mm``, the design under another lamp (``lamps``, which ``ok`` does not count)."""
    prm = p.params
    code = choose_code(prm.tag, prm, p.extent_mm)
    reads = dict(block["reads"]) if block else {}
    lamps = list(block["lamps"]) if block else []
    r = read_render(img, p.extent_mm, code)
    if lamp_mm is None:
        reads[name] = r
    else:
        lamps.append({"diameter_mm": lamp_mm, **r})
    ex, ey = p.extent_mm
    return read_block(code, prm, reads, min_module_mm(prm, p.extent_mm), lamps,
                      beside_picture=not _square(ex / ey))


def read_block(code: TagCode, params: DesignParams, reads: dict[str, dict[str, Any]],
               limits: dict[str, float], lamps: list[dict[str, Any]] | None = None,
               beside_picture: bool = False) -> dict[str, Any]:
    """result.json's ``tag`` block: the code and what was read from each render
    (``reads``: render name -> ``read_render``), with a one-line ``summary`` that says
    plainly which renders did not read back exactly. ``ok`` only when every one did.
    ``faint``: render name -> its faint modules, for the renders with over FAINT_SHARE of
    them (the summary warns of those, and for a code alone names another mask to try; not
    ``beside_picture``, where every mask leaves many modules faint in designs that read,
    benchmarks/results-tags/after-picture-smooth). ``lamps``: reads of the design under other lamps
    (``largest_lamp_read_mm``: the largest lamp up to which every one read exactly)."""
    lamps = sorted(lamps or [], key=lambda r: r["diameter_mm"])
    largest = None
    for r in lamps:
        if not r["exact"]:
            break
        largest = r["diameter_mm"]
    failed = {k: r for k, r in reads.items() if not r["exact"]}
    if not reads:
        summary = "The code was not read: no render to read."
    elif not failed:
        summary = (f"The code reads back exactly ({code.text!r}) from every render: "
                   + ", ".join(reads) + ".")
    else:
        summary = ("WARNING: the code did not read back exactly from "
                   + "; ".join(f"{k} (read {'nothing' if r['text'] is None else repr(r['text'])})"
                               for k, r in failed.items())
                   + (f". It read exactly from {', '.join(k for k in reads if k not in failed)}."
                      if len(failed) < len(reads) else ".")
                   + " Test it with a phone before serving it.")
    faint = {k: r["faint_modules"] for k, r in reads.items()
             if too_faint(r.get("faint_modules", 0), code)}
    if faint:
        other = None if beside_picture else next_readable_mask(
            code.text, code.error, code.version, (code.mask,), code.quiet)
        total = grid_modules(code)
        summary += (" WARNING: " + "; ".join(f"{n} of its {total} modules are faint in the {k} "
                                           "render" for k, n in faint.items())
                    + ": a phone may miss them. "
                    + (f"Design it again with tag_mask {other} (another mask both readers "
                       "read), or test" if other is not None else "Test")
                    + " it with a phone before serving it.")
    if lamps:
        summary += (f" Under other lamps it reads up to {largest:g} mm." if largest is not None
                    else " Under the other lamps tried it does not read.")
    return {
        "text": code.text, "version": code.version, "error_correction": code.error,
        "modules": code.modules, "quiet_zone_modules": code.quiet,
        "module_mm": round(code.module_mm, 3), "side_mm": round(code.side_mm, 2),
        "box_mm": [round(v, 2) for v in code.box_mm], "min_module_mm": limits,
        "declared_lamp_mm": params.lamp_diameter_mm, "reader": "zxing-cpp",
        "mask": code.mask, "reads": reads, "ok": bool(reads) and not failed,
        "faint": faint, "summary": summary,
        "lamps": lamps, "largest_lamp_read_mm": largest,
    }


def note_redraw(block: dict[str, Any], redrawn: dict[str, Any]) -> dict[str, Any]:
    """The tag block with ``redrawn`` (the mask a design left, how many modules it left
    faint and when) in it and said first in its summary."""
    said = (f"Drawn with mask {block['mask']}: the first design, with mask {redrawn['mask']}, "
            f"left {redrawn['faint_modules']} of {redrawn['modules']} modules faint "
            f"{redrawn['at_iteration']} iterations in, and was started again. ")
    return {**block, "redrawn": redrawn, "summary": said + block["summary"]}


# --- the recipe ----------------------------------------------------------------------------
def scan_markdown(code: TagCode, params: DesignParams, jelly_height_mm: float) -> str:
    """recipe.md's section on scanning the code: the lamp, its height and the room's light."""
    lamp = (f"a lamp whose glowing part is at most {params.lamp_diameter_mm:g} mm across"
            if params.lamp_diameter_mm > 0 else
            "a small bright lamp: a bare LED or a spotlight, its glowing part a few mm across")
    x0, y0, x1, y1 = code.box_mm
    where = ("the whole picture" if abs((x1 - x0) - code.side_mm) < 1e-6 and x0 <= -x1 + 1e-6
             else "the square at the right of the picture, as seen from above")
    return "\n".join([
        "",
        "## Scanning the code",
        "",
        f"The caustic carries a QR code of `{code.text}` (version {code.version}, error "
        f"correction {code.error}): {where}, {code.side_mm:.0f} mm square with its lit border, "
        f"modules {code.module_mm:.1f} mm.",
        "",
        f"1. Light the jelly with {lamp}, hung {params.light_height_mm:g} mm above the plate "
        f"({params.light_height_mm - jelly_height_mm:.0f} mm above the jelly's top), straight "
        "over its centre; a larger lamp or one hung lower blurs the modules together.",
        "2. Darken the room: switch off the other lights and draw the curtains. Any other light "
        "on the plate lifts its dark modules and the code fades.",
        "3. Switch the phone's flash off (it lights the plate evenly and erases the code), hold "
        "the phone 20 to 30 cm above the plate, tilted a little so that neither it nor your "
        "hand shades the lamp, and point its camera or QR reader at the light on the plate.",
        "",
    ])
