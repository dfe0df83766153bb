"""The plate window: what the design's loss sees, the whole plate the light can reach.

A diner sees the whole plate under the jelly, not only the picture's rectangle. The light
through the jelly lands inside its footprint (the jelly is convex and stands on the plate;
light sent past a box shape's side wall is totally reflected back in), so the window is the
footprint's bounding rectangle and a margin, laid at the picture's own pixel pitch with the
picture's pixels on whole pixels of it. The target is the picture inside the window and
black outside: every ray counts, and light that lands beside the picture costs as much as
light missing from it.

Units: millimetres on the plate; images (rows, columns), row 0 at +y, column 0 at -x, the
window centred under the jelly as the extent is.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from ..geometry.shapes import Shape

MARGIN = 0.04  # of the footprint's size, on each side beyond it, and at least ...
MARGIN_PX = 2  # ... this many of the picture's pixels: the tent splat's reach and then some


@dataclass(frozen=True)
class Window:
    """The plate window at a picture's pixel pitch."""

    extent_mm: tuple[float, float]  # (width, height) of the window, mm
    image_hw: tuple[int, int]  # (rows, columns) of the window
    box: tuple[int, int, int, int]  # (row, column, rows, columns) of the picture in it
    round_outline: bool = False  # the picture is the ellipse inside its box (round_picture)

    @property
    def picture_pixels(self) -> int:
        return self.box[2] * self.box[3]

    def embed(self, picture: np.ndarray) -> np.ndarray:
        """The (rows, columns) picture in the window, black outside it."""
        r0, c0, H, W = self.box
        if np.shape(picture) != (H, W):
            raise ValueError(f"picture {np.shape(picture)} is not the window's {(H, W)}")
        out = np.zeros(self.image_hw, np.float64)
        out[r0:r0 + H, c0:c0 + W] = picture
        return out

    def crop(self, image: np.ndarray) -> np.ndarray:
        """The picture's pixels of a window image."""
        r0, c0, H, W = self.box
        return np.asarray(image)[r0:r0 + H, c0:c0 + W]

    def outside(self) -> np.ndarray:
        """(rows, columns) bool: the window's pixels beside the picture."""
        m = np.ones(self.image_hw, bool)
        r0, c0, H, W = self.box
        m[r0:r0 + H, c0:c0 + W] = False
        return m

    def shown(self) -> np.ndarray:
        """(rows, columns) bool: the window's pixels of the picture as the diner sees it, its
        rectangle or, round, the ellipse inside it (where ``round_picture`` keeps over half
        of a pixel)."""
        m = ~self.outside()
        if self.round_outline:
            r0, c0, H, W = self.box
            m[r0:r0 + H, c0:c0 + W] = _ellipse_weight(H, W) > 0.5
        return m

    def distance_outside_px(self) -> np.ndarray:
        """(rows, columns): each pixel's distance in pixels from the picture's rectangle (0
        inside it)."""
        r0, c0, H, W = self.box
        rr, cc = np.mgrid[:self.image_hw[0], :self.image_hw[1]]
        dr_ = np.maximum(np.maximum(r0 - rr, rr - (r0 + H - 1)), 0)
        dc = np.maximum(np.maximum(c0 - cc, cc - (c0 + W - 1)), 0)
        return np.hypot(dr_, dc)


def window(shape: Shape, extent_mm: tuple[float, float], image_hw: tuple[int, int],
           margin: float = MARGIN, margin_px: int = MARGIN_PX, round_outline: bool = False
           ) -> Window:
    """The window that holds ``shape``'s footprint and ``margin`` of it on each side (at
    least ``margin_px`` pixels) around a picture of ``image_hw`` pixels over ``extent_mm``,
    centred; ``round_outline``: the picture is the ellipse inside that rectangle."""
    ex, ey = (float(v) for v in extent_mm)
    H, W = (int(v) for v in image_hw)
    px, py = ex / W, ey / H
    fx, fy = shape.width_mm, shape.depth_mm
    pc = max(margin_px, math.ceil(((fx * (1 + 2 * margin)) - ex) / 2 / px))
    pr = max(margin_px, math.ceil(((fy * (1 + 2 * margin)) - ey) / 2 / py))
    return Window((ex + 2 * pc * px, ey + 2 * pr * py), (H + 2 * pr, W + 2 * pc),
                  (pr, pc, H, W), bool(round_outline))


def _ellipse_weight(H: int, W: int) -> np.ndarray:
    """(H, W) in [0, 1]: each pixel's share inside the ellipse inscribed in the rectangle
    (the edge antialiased over a pixel)."""
    yy, xx = np.mgrid[:H, :W]
    u = (xx + 0.5 - W / 2) / (W / 2)
    v = (yy + 0.5 - H / 2) / (H / 2)
    rho = np.hypot(u, v)
    edge = 2.0 / min(H, W)  # one pixel, in the unit disk's radius
    return np.clip((1.0 - rho) / edge + 0.5, 0.0, 1.0)


def round_picture(picture: np.ndarray) -> np.ndarray:
    """The picture inside the ellipse inscribed in its rectangle, black beyond it (the edge
    antialiased over a pixel)."""
    t = np.asarray(picture, np.float64)
    return t * _ellipse_weight(*t.shape)


def round_extent(shape: Shape, fill: float) -> tuple[float, float] | None:
    """The default extent of a round picture: on the hemisphere the square around a disk of
    ``fill`` of its radius (``auto.round_fill``); None on the other shapes (their own
    default)."""
    if shape.kind != "hemisphere":
        return None
    d = 2.0 * fill * shape.radius_mm
    return d, d


def plate_figures(image: np.ndarray, target: np.ndarray, win: Window,
                  flux_on_plate: float) -> dict[str, object]:
    """Where a render of the plate window (``image``, flux per pixel) puts the light:
    ``in_picture``, the share of all the light landing on the plate that lands on the
    picture (inside its outline: ``Window.shown``); ``around_peak``, the 99th percentile of
    the light per pixel beside it (blurred 1 px, as every reported figure is) over the
    picture's lit level (its mean where the target is brighter than half its white); and
    the window's size."""
    from ..checks.metrics import JUDGE_BLUR_PX, judged

    raw = np.asarray(image, np.float64)
    img = judged(raw)
    t = np.asarray(target, np.float64)
    lit = win.crop(img)[t > 0.5 * float(t.max())]
    level = float(lit.mean()) if lit.size else 0.0
    shown = win.shown()
    beside = img[~shown]
    return {
        "in_picture": round(float(raw[shown].sum()) / flux_on_plate, 4)
        if flux_on_plate > 0 else 0.0,
        "around_peak": round(float(np.percentile(beside, 99)) / level, 4)
        if level > 0 and beside.size else 0.0,
        "window_mm": [round(v, 2) for v in win.extent_mm],
        "blur_px": JUDGE_BLUR_PX,
    }
