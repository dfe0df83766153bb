"""Per-target choices that the presets leave to the picture (numpy only).

Line art and text are nearly two-tone: black background, white strokes. They want stronger
smoothing than a photograph (a smooth top keeps the background's light from scattering into
speckle; a photograph's grey levels need the finer relief that less smoothing allows).
``line_art_share`` measures how two-tone a picture is and ``smoothing_for`` picks lambda
between the two values measured best (README, "Presets and units": text 3e7, photograph
3e6; text on the cube with the margin: SSIM 0.44 at 1e7, 0.50 at 3e7).

Line art also wants its black background black. The unit-mean squared error barely sees a
dim haze there (a background at 3 % of the strokes costs 0.03 of a loss near 0.3), yet that
haze is what ruins SSIM: on a black target SSIM's luminance term is C1 / (mu^2 + C1), with
C1 = (0.01 L)^2 and L the target's unit-mean white (about 7 for text), so a haze at 3 %
of the strokes scores 0.1 over most of the picture. ``resolved_dark_weight`` adds, for line
art, the squared error of square roots, on which that haze costs about what a bright error
costs.
``resolved_haze_weight`` adds the background's light times its distance from the nearest
stroke: a per-pixel error, squared or on roots, only spreads a haze evenly over the black
(each ray's gradient comes from its own pixel's neighbours), while this pulls every ray of
it toward the strokes.
"""

from __future__ import annotations

import math

import numpy as np

# With fresh samples every render (fastrender) a photograph no longer needs lambda 1e7 to
# keep the optimiser from fitting sample noise: standard, unseen photographs, the exported
# mesh blurred 1 px, correlation at 1e7 / 3e6: astronaut on the hemisphere 0.861 / 0.913
# (printed and finished 0.838 / 0.872), camera 0.823 / 0.901 (0.796 / 0.861), astronaut on
# the cube 0.921 / 0.912, the prism 0.953 / 0.953, the half-cylinder 0.969 / 0.968. At 1e6
# the hemisphere's SSIM falls (printed 0.43 -> 0.35) for little correlation.
PHOTO_SMOOTHING = 3.0e6
LINE_ART_SMOOTHING = 3.0e7
# The hemisphere's line art wants a smoother top: its vertically displaced steep flanks
# scatter the background's light into a haze that the black target's SSIM punishes (light
# from 40-46 mm off the axis, a tenth of the picture's, is nearly a third of the haze).
# Standard, printed and finished, unseen texts, SSIM at 3e7 / 1e8 (judged at 1024 rays):
# "JELLY CAKE" 0.33 / 0.39, "LOVE YOU" 0.30 (at 256, which reads lower) / 0.34, r 0.96 /
# 0.97 both; the ring r 0.985 / 0.974 (SSIM 0.41 / 0.44). The box shapes do not: text on
# the half-cylinder SSIM 0.61 / 0.53, the prism 0.58 / 0.53 (the cube 0.62 / 0.66, within
# its spread).
LINE_ART_SMOOTHING_BY_SHAPE = {"hemisphere": 1.0e8}
CREASE = 2.0e-5
CREASE_BY_SHAPE = {"cube": 0.0}
# The squared-root term's weight for line art: with the hemisphere's lit-disk start and the
# crease, 8 draws every shape's line art sharper than 3, and 15 no sharper than 8
# (benchmarks/results-haze).
LINE_ART_DARK_WEIGHT = 8.0
# The haze term's weight for line art (optimize.haze_potential; benchmarks/results-haze).
# The box shapes take it strongly; the hemisphere less: pulled harder, its flanks bend light
# outward into paths that meet the top again, and its text comes out hazier
# (benchmarks/results-haze, results-plate/stray.md).
LINE_ART_HAZE_WEIGHT = 3.0
LINE_ART_HAZE_WEIGHT_BY_SHAPE = {"hemisphere": 0.3}
# A photograph's start on the cube and the half-cylinder sends 70 % of the margin's light
# into the picture (ot._canvas_density at 0.3); the hemisphere's printed picture and the
# prism's correlation were worse for it, so they keep the flat density (benchmarks/results-haze).
PHOTO_MARGIN_DENSITY_BY_SHAPE = {"cube": 0.3, "half_cylinder": 0.3}


# The optimal-transport start's density beside the picture when the design sees the whole
# plate: next to none of the light is meant to land there (0 would tear the map).
PLATE_MARGIN_DENSITY = 0.05
# ... rising to the flat top's own at this distance from the picture (ot._canvas_density),
# for line art (its black background takes light that cannot reach its strokes) ...
PLATE_REACH_MM = 15.0
# ... and for a photograph, which has no black to spare: its start sends the light of the
# hemisphere's caps beside a rectangular picture (up to 20 mm deep beside the cat's 3:2) into
# the picture, where the optimiser alone only piles it along the picture's edge. Standard,
# the judge (benchmarks/results-plate/photos.md), cat / camera on the hemisphere, in the
# picture, around, SSIM / r: reach 15: 0.73 / 0.76, 0.801 / 0.913 and 0.77 / 0.56, 0.565 /
# 0.956; 30: 0.82 / 0.50, 0.811 / 0.947 and 0.79 / 0.51, 0.567 / 0.966; 40: 0.86 / 0.41,
# 0.804 / 0.935 and 0.79 / 0.48, 0.564 / 0.965; 80: 0.84 / 0.52, 0.806 / 0.922. At 30 the
# coffee 0.75 / 0.49, 0.771 / 0.961 -> 0.83 / 0.36, 0.792 / 0.968; the cat on the cube 0.89
# / 0.53, 0.797 / 0.885 -> 0.91 / 0.49, 0.794 / 0.891; on the prism unchanged (0.94 / 0.59).
PHOTO_PLATE_REACH_MM = 30.0
# The squared errors' weight beside the picture (resolved_outside_weight).
OUTSIDE_WEIGHT_LINE_ART = 0.2
OUTSIDE_WEIGHT_PHOTO = 0.5
# The plate term's weight: light beside the picture, per pixel of distance from it.
PLATE_WEIGHT = 0.0


def line_art_share(target: np.ndarray) -> float:
    """In [0, 1]: 0 for a photograph, 1 for two-tone line art or text.

    The fraction of pixels within 10 % of black or of the picture's white, mapped linearly
    from 0.5 (and below; photographs measure 0.1-0.25) to 0.9 (and above; text and
    outlines measure 0.98-1.0).
    """
    t = np.asarray(target, np.float64)
    top = float(t.max()) if t.size else 0.0
    if not top > 0:
        raise ValueError("the target is black; there is no picture to judge")
    t = t / top
    two_tone = float(((t < 0.1) | (t > 0.9)).mean())
    return min(1.0, max(0.0, (two_tone - 0.5) / 0.4))


def smoothing_for(target: np.ndarray, shape_kind: str | None = None) -> float:
    """Lambda of the Laplacian term for ``target`` on a shape: geometric between the
    photograph's and the shape's line-art value by ``line_art_share``."""
    w = line_art_share(target)
    line = LINE_ART_SMOOTHING_BY_SHAPE.get(shape_kind or "", LINE_ART_SMOOTHING)
    lam = math.exp((1.0 - w) * math.log(PHOTO_SMOOTHING) + w * math.log(line))
    return float(f"{lam:.3g}")  # 3e7, not 29999999.999999948, in result.json


def resolved_smoothing(smoothing: float | None, target: np.ndarray,
                       shape_kind: str | None = None) -> float:
    """The lambda a design uses: the given one, or ``smoothing_for(target, shape_kind)`` for
    None."""
    return float(smoothing) if smoothing is not None else smoothing_for(target, shape_kind)


def resolved_dark_weight(dark_weight: float | None, target: np.ndarray) -> float:
    """The weight of the square-root image term: the given one, or for None
    ``LINE_ART_DARK_WEIGHT * line_art_share(target)`` (0 for a photograph)."""
    if dark_weight is not None:
        return float(dark_weight)
    return LINE_ART_DARK_WEIGHT * line_art_share(target)


def resolved_haze_weight(haze_weight: float | None, target: np.ndarray,
                         shape_kind: str | None = None) -> float:
    """The weight of the haze term: the given one, or for None the shape's line-art weight
    (``LINE_ART_HAZE_WEIGHT_BY_SHAPE``, default ``LINE_ART_HAZE_WEIGHT``) times
    ``line_art_share(target)`` (0 for a photograph)."""
    if haze_weight is not None:
        return float(haze_weight)
    w = LINE_ART_HAZE_WEIGHT_BY_SHAPE.get(shape_kind or "", LINE_ART_HAZE_WEIGHT)
    return w * line_art_share(target)


def resolved_plate_weight(plate_weight: float | None, target: np.ndarray) -> float:
    """The weight of the plate term (light beside the picture times its distance from it,
    ``optimize``): the given one, or for None ``PLATE_WEIGHT`` for a photograph, 0 for line
    art (by ``line_art_share``): a photograph has no black to spare and takes that light
    anywhere in the picture; line art's would pile up at the picture's edge."""
    if plate_weight is not None:
        return float(plate_weight)
    return PLATE_WEIGHT * (1.0 - line_art_share(target))


def picture_fill(target: np.ndarray, shape_kind: str) -> float:
    """The share of the shape's lit region that the picture's default extent fills
    (``Shape.default_extent``): the shape's ``DEFAULT_FILL`` for line art, which leaves a
    margin where its black background's light can go, 1 for a photograph, which has no
    black to spare and takes that light best in the picture itself (by ``line_art_share``)."""
    from ..geometry.shapes import DEFAULT_FILL

    w = line_art_share(target)
    return float((1.0 - w) * 1.0 + w * DEFAULT_FILL[shape_kind])


# A round picture on the hemisphere (plate.round_extent): a disk of this share of the
# footprint's radius for line art, whose black background near the rim takes the light that
# the rim band cannot steer, and a smaller one for a photograph, which has no black to spare
# and whose tones wash out where the disk reaches into that band
# (benchmarks/results-plate/round.md has the fills tried).
ROUND_FILL_LINE_ART = 0.9
ROUND_FILL_PHOTO = 0.8


def round_fill(target: np.ndarray) -> float:
    """The share of the hemisphere's radius that a round picture's disk takes by default
    (``plate.round_extent``): between ``ROUND_FILL_PHOTO`` and ``ROUND_FILL_LINE_ART`` by
    ``line_art_share``."""
    w = line_art_share(target)
    return float((1.0 - w) * ROUND_FILL_PHOTO + w * ROUND_FILL_LINE_ART)


# The low-pass term's weight for a photograph, per shape (optimize._loss_terms ``low``; 0 on
# the others): on the box shapes a per-pixel error leaves a photograph's light off by 10-30 %
# over blocks of a dozen pixels, which the term evens out; on the prism a larger weight once
# broke the design (the optimiser's picture no longer that of its mesh), and on the
# hemisphere it costs its photographs SSIM (benchmarks/results-plate/low-pass.md).
LOW_PASS_WEIGHT_PHOTO_BY_SHAPE = {"cube": 4.0, "half_cylinder": 4.0, "rectangular_prism": 1.0}


def resolved_low_pass_weight(low_pass_weight: float | None, target: np.ndarray,
                             shape_kind: str | None = None) -> float:
    """The weight of the low-pass term: the given one, or for None the shape's
    ``LOW_PASS_WEIGHT_PHOTO_BY_SHAPE`` (default 0) for a photograph, 0 for line art, linear
    between them by ``line_art_share``."""
    if low_pass_weight is not None:
        return float(low_pass_weight)
    return LOW_PASS_WEIGHT_PHOTO_BY_SHAPE.get(shape_kind or "", 0.0) * (
        1.0 - line_art_share(target))


def resolved_outside_weight(target: np.ndarray) -> float:
    """The weight of the squared errors beside the picture, with the whole plate, against 1
    on it: between ``OUTSIDE_WEIGHT_PHOTO`` and ``OUTSIDE_WEIGHT_LINE_ART`` by
    ``line_art_share``. Light that cannot reach a line drawing's strokes lands either on its
    black background or beside the picture; a diner sees a dim glow beside it far less than
    a haze over the picture's black."""
    w = line_art_share(target)
    return float(math.exp((1.0 - w) * math.log(OUTSIDE_WEIGHT_PHOTO)
                          + w * math.log(OUTSIDE_WEIGHT_LINE_ART)))


def start_refines_image(target: np.ndarray) -> bool:
    """Whether the optimal-transport start ends with its image refinement
    (``ot.refine_image``): for a photograph (``line_art_share`` under one half), not for line
    art. The refinement fits the target at 64 px, where a line drawing's strokes are a pixel
    or two, so on line art it scatters the strokes' light into an even grey that the
    optimiser does not gather again; a photograph's tones are broad enough for it, and its
    correlation needs it (benchmarks/results-plate/README.md)."""
    return line_art_share(target) < 0.5


def plate_reach_mm(target: np.ndarray) -> float:
    """The distance (mm) from the picture over which the optimal-transport start's density
    beside it rises from ``PLATE_MARGIN_DENSITY`` to the flat top's (``ot._canvas_density``
    ``reach_mm``), with the whole plate: ``PHOTO_PLATE_REACH_MM`` for a photograph,
    ``PLATE_REACH_MM`` for line art, linear between them by ``line_art_share``."""
    w = line_art_share(target)
    return float((1.0 - w) * PHOTO_PLATE_REACH_MM + w * PLATE_REACH_MM)


def margin_density(target: np.ndarray, shape_kind: str | None = None,
                   whole_plate: bool = False) -> float:
    """The optimal-transport start's density over the margin between the picture and the
    walls (``ot._canvas_density``; 1 is the flat top's own): 1 for line art, whose black
    background's light goes there; for a photograph, which has no black to spare and draws
    less grain with more of the light, the shape's ``PHOTO_MARGIN_DENSITY_BY_SHAPE``
    (default 1); geometric between them by ``line_art_share``."""
    if whole_plate:
        return PLATE_MARGIN_DENSITY
    photo = PHOTO_MARGIN_DENSITY_BY_SHAPE.get(shape_kind or "", 1.0)
    w = line_art_share(target)
    return float(math.exp((1.0 - w) * math.log(photo)))


def resolved_crease(crease: float | None, shape_kind: str | None = None) -> float:
    """The Laplacian (metres) where the smoothing term turns linear: the given one, or for
    None the shape's ``CREASE_BY_SHAPE`` (default ``CREASE``; 0: the poster's squared
    Laplacian). One value serves line art and photographs (a photograph's design barely
    changes); the cube keeps the squared term, under which its line art is sharper
    (benchmarks/results-haze)."""
    if crease is not None:
        return float(crease)
    return CREASE_BY_SHAPE.get(shape_kind or "", CREASE)
