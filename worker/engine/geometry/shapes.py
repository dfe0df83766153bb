"""Starting shapes of the jelly and the heightmap's coordinate contract.

Every module (mesh export, renderers, optimal-transport start) uses these definitions, so
that the optimiser's surface and the exported mesh are the same surface.

Coordinates: millimetres, z up, the jelly's flat base on z = 0, footprint centred at
x = y = 0, the point light at (0, 0, light_height_mm).

The top surface is ``P(x, y) = S(x, y) + fade(x, y) * h(x, y) * e_z`` where ``S`` is the
undisplaced top (``Shape.top``), ``h`` the heightmap in mm and ``fade`` a weight that is 1
inside and falls smoothly to 0 at the footprint's boundary, so the sides stay as the shape
has them. The displacement is vertical, so the top stays a heightfield over the footprint:
every vertical line through it crosses the top exactly once, and the jelly releases from a
rigid mold (displacing along the normal of a steep curved top folds it over wherever the
displacement changes quickly: an undercut).

Heightmap grid (vertex-aligned, the same orientation as an image seen from above):
``h`` has shape ``(ny, nx)``; row ``i`` lies at ``y = +hy - 2 hy i / (ny - 1)`` (row 0 is the
+y edge) and column ``j`` at ``x = -hx + 2 hx j / (nx - 1)`` (column 0 is the -x edge), where
``(hx, hy)`` are the footprint's half extents.

Caustic images (targets and renders) cover the extent rectangle ``ex x ey`` centred at the
origin on the plane z = 0, pixel-centred: pixel ``(r, c)`` of an ``H x W`` image has its centre
at ``x = -ex/2 + (c + 0.5) ex / W``, ``y = +ey/2 - (r + 0.5) ey / H``. Brighter means more light.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from scipy import ndimage

# the shapes' names and sizes live in the lowest module (params validates with them)
from .sizes import DEFAULT_SIZES_MM, SHAPES, resolve_size  # noqa: F401

# The default extent's share of a box-like lit region's side (see Shape.default_extent).
# Measured with the renderer's fresh samples per call (standard, two unseen texts and an
# unseen photograph, judge SSIM / correlation blurred 1 px): the cube and the half-cylinder
# keep text sharpest at 0.7 (cube text 0.67 / 0.64 at 0.7, 0.60 / 0.54 at 0.85); the prism's
# square picture is set by its 60 mm side and has its 100 mm side's ends beyond it for the
# background's light, so it wants more: text 0.52 / 0.58 and the photograph r 0.81 at 0.6,
# 0.62 / 0.65 and r 0.90 at 0.85.
DEFAULT_FILL: dict[str, float] = {"hemisphere": 1.0, "cube": 0.7, "half_cylinder": 0.7,
                                  "rectangular_prism": 0.85}


def smoothstep(t: np.ndarray) -> np.ndarray:
    """3 t^2 - 2 t^3 of ``t`` clipped to [0, 1]."""
    t = np.clip(t, 0.0, 1.0)
    return t * t * (3.0 - 2.0 * t)


@dataclass(frozen=True)
class Shape:
    """An undisplaced starting shape. All arrays are float64 numpy, lengths in mm."""

    kind: str
    width_mm: float
    depth_mm: float
    height_mm: float

    @classmethod
    def make(cls, kind: str, size_mm: tuple[float, ...] | None = None) -> Shape:
        w, d, h = resolve_size(kind, size_mm)
        return cls(kind, w, d, h)

    # --- footprint ---------------------------------------------------------------------
    @property
    def half_extents(self) -> tuple[float, float]:
        """(hx, hy): the footprint's bounding box is [-hx, hx] x [-hy, hy]."""
        return self.width_mm / 2.0, self.depth_mm / 2.0

    @property
    def radius_mm(self) -> float:
        """Radius of the curved top (hemisphere, half-cylinder); 0 for flat tops."""
        if self.kind == "hemisphere":
            return self.width_mm / 2.0
        if self.kind == "half_cylinder":
            return self.depth_mm / 2.0
        return 0.0

    @property
    def flat_top(self) -> bool:
        return self.kind in ("cube", "rectangular_prism")

    def contains(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        """Bool mask: (x, y) lies inside the footprint (boundary included)."""
        x, y = np.asarray(x, float), np.asarray(y, float)
        hx, hy = self.half_extents
        if self.kind == "hemisphere":
            return x * x + y * y <= hx * hx * (1 + 1e-12)
        return (np.abs(x) <= hx * (1 + 1e-12)) & (np.abs(y) <= hy * (1 + 1e-12))

    def boundary_distance(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        """Distance in mm from (x, y) to the footprint's boundary (negative outside)."""
        x, y = np.asarray(x, float), np.asarray(y, float)
        hx, hy = self.half_extents
        if self.kind == "hemisphere":
            return hx - np.hypot(x, y)
        return np.minimum(hx - np.abs(x), hy - np.abs(y))

    @property
    def fade_margin_mm(self) -> float:
        """Width of the band along the boundary where the displacement fades to zero."""
        return max(2.0, 0.06 * min(self.width_mm, self.depth_mm))

    def fade(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        """Weight in [0, 1] of the displacement: 0 on the boundary, 1 a margin inside."""
        return smoothstep(self.boundary_distance(x, y) / self.fade_margin_mm)

    # --- the undisplaced top -------------------------------------------------------------
    def top(self, x: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Undisplaced top surface over (x, y): height z0 (...) and outward unit normal (..., 3).

        Outside the footprint z0 is clamped to the rim height (0 for curved tops).
        """
        x, y = np.asarray(x, float), np.asarray(y, float)
        n = np.zeros(x.shape + (3,))
        if self.flat_top:
            z0 = np.full(x.shape, self.height_mm)
            n[..., 2] = 1.0
            return z0, n
        r = self.radius_mm
        if self.kind == "hemisphere":
            rho2 = np.minimum(x * x + y * y, r * r)
            z0 = np.sqrt(r * r - rho2)
            scale = np.sqrt(np.maximum(x * x + y * y, 1e-300) / np.maximum(rho2, 1e-300))
            n[..., 0], n[..., 1], n[..., 2] = x / scale / r, y / scale / r, z0 / r
            return z0, n
        yc = np.clip(y, -r, r)
        z0 = np.sqrt(r * r - yc * yc)
        n[..., 1], n[..., 2] = yc / r, z0 / r
        return z0, n

    def displaced_top(self, x: np.ndarray, y: np.ndarray, h: np.ndarray) -> np.ndarray:
        """P(x, y) = S + fade * h * e_z for heights h (same shape as x), as (..., 3)."""
        z0, _ = self.top(x, y)
        return np.stack([np.asarray(x, float), np.asarray(y, float),
                         z0 + self.fade(x, y) * np.asarray(h, float)], axis=-1)

    def volume_mm3(self) -> float:
        """Volume of the undisplaced shape."""
        r = self.radius_mm
        if self.kind == "hemisphere":
            return 2.0 / 3.0 * math.pi * r**3
        if self.kind == "half_cylinder":
            return 0.5 * math.pi * r * r * self.width_mm
        return self.width_mm * self.depth_mm * self.height_mm

    # --- heightmap grid and caustic extent ------------------------------------------------
    def grid_shape(self, res: int) -> tuple[int, int]:
        """(ny, nx) of a heightmap whose long side has ``res`` samples."""
        w, d = self.width_mm, self.depth_mm
        if w >= d:
            return max(4, round(res * d / w)), res
        return res, max(4, round(res * w / d))

    def grid_xy(self, ny: int, nx: int) -> tuple[np.ndarray, np.ndarray]:
        """Coordinates (x, y), each (ny, nx), of the vertex-aligned heightmap grid."""
        hx, hy = self.half_extents
        xs = np.linspace(-hx, hx, nx)
        ys = np.linspace(hy, -hy, ny)
        return np.meshgrid(xs, ys)

    def lit_half_extents(self) -> tuple[float, float]:
        """(hx, hy) of the largest centred rectangle of the plate that the design can light:
        the footprint for flat tops (light sent past a side wall is totally reflected back
        in), less the fade band along a curved rim (there the displacement vanishes and the
        light grazes, so no design steers light into it; in y only for the half-cylinder).
        The hemisphere's lit region is its disk less that band, not a rectangle; this is
        its bounding square."""
        hx, hy = self.half_extents
        m = self.fade_margin_mm
        if self.kind == "hemisphere":
            return hx - m, hy - m
        if self.kind == "half_cylinder":
            return hx, hy - m
        return hx, hy

    def default_extent(self, aspect: float, fill: float | None = None
                       ) -> tuple[float, float]:
        """Largest centred rectangle (ex, ey) with ex / ey = aspect that the design can light,
        scaled by ``fill`` (default ``DEFAULT_FILL[kind]``; 1 is the whole lit region).

        The hemisphere's extent is the largest rectangle inside its lit disk (the disk less
        the fade band), which leaves the disk's caps beyond it: there the light that belongs
        to a dark background can go. The other shapes' lit regions are rectangles; there
        ``fill`` < 1 leaves a margin between the picture and the walls for that light.
        (Text on the cube, standard, the verification render blurred 1 px: SSIM 0.35 with
        the whole footprint -- the background's light has nowhere to go but the picture --,
        0.60 at fill 0.8 and 0.63 at 0.7; see ``ot._canvas_density`` for the start.)
        """
        if not (aspect > 0 and math.isfinite(aspect)):
            raise ValueError("aspect ratio must be a positive number")
        fill = DEFAULT_FILL[self.kind] if fill is None else float(fill)
        if not 0.0 < fill <= 1.0:
            raise ValueError("the extent's fill must be in (0, 1]")
        lx, ly = self.lit_half_extents()
        if self.kind == "hemisphere":
            ey = 2.0 * lx / math.sqrt(1.0 + aspect * aspect)
            return aspect * ey, ey
        ey = min(2.0 * ly, 2.0 * lx / aspect) * fill
        return aspect * ey, ey


def catmull_rom_weights(t: np.ndarray) -> tuple[np.ndarray, ...]:
    """The four Catmull-Rom weights at fractional position t in [0, 1]."""
    t2, t3 = t * t, t * t * t
    return (0.5 * (-t3 + 2.0 * t2 - t), 0.5 * (3.0 * t3 - 5.0 * t2 + 2.0),
            0.5 * (-3.0 * t3 + 4.0 * t2 + t), 0.5 * (t3 - t2))


def sample_heightmap(h: np.ndarray, shape: Shape, x: np.ndarray, y: np.ndarray,
                     order: int | str = "catmull-rom") -> np.ndarray:
    """Heights at points (x, y) in mm, interpolated from the grid.

    The default, Catmull-Rom (C1, interpolating, clamped at the border), is the surface the
    optimiser's fast renderer sees, so an exported mesh sampled with it is that surface.
    ``order`` 1 or 3 gives scipy's bilinear or cubic-spline interpolation instead.
    """
    h = np.asarray(h, float)
    ny, nx = h.shape
    x, y = np.broadcast_arrays(np.asarray(x, float), np.asarray(y, float))
    if order != "catmull-rom":
        hx, hy = shape.half_extents
        col = (x + hx) / (2 * hx) * (nx - 1)
        row = (hy - y) / (2 * hy) * (ny - 1)
        return ndimage.map_coordinates(h, [row, col], order=int(order), mode="nearest",
                                       prefilter=int(order) > 1)
    flat, xf, yf = h.ravel(), x.ravel(), y.ravel()
    out = np.empty(xf.size)
    for i in range(0, xf.size, 1 << 20):  # in blocks: the stencil is 16 x the points
        index, weight = catmull_rom_stencil(shape, (ny, nx), xf[i:i + (1 << 20)],
                                            yf[i:i + (1 << 20)])
        out[i:i + (1 << 20)] = np.einsum("kn,kn->n", weight, flat[index])
    return out.reshape(x.shape)


def catmull_rom_stencil(shape: Shape, grid_hw: tuple[int, int], x: np.ndarray, y: np.ndarray
                        ) -> tuple[np.ndarray, np.ndarray]:
    """The Catmull-Rom interpolation at (x, y) as a stencil on a (ny, nx) heightmap:
    ``(index, weight)``, each (16, ...), with ``h(x, y) = sum_k weight[k] * h.flat[index[k]]``
    (clamped at the border; the surface of ``sample_heightmap`` and the fast renderers)."""
    ny, nx = grid_hw
    hx, hy = shape.half_extents
    col = (np.asarray(x, float) + hx) / (2 * hx) * (nx - 1)
    row = (hy - np.asarray(y, float)) / (2 * hy) * (ny - 1)
    c0 = np.clip(np.floor(col), 0, nx - 2)
    r0 = np.clip(np.floor(row), 0, ny - 2)
    wx = catmull_rom_weights(np.clip(col - c0, 0.0, 1.0))
    wy = catmull_rom_weights(np.clip(row - r0, 0.0, 1.0))
    c0, r0 = c0.astype(np.int64), r0.astype(np.int64)
    index = np.stack([np.clip(r0 + a - 1, 0, ny - 1) * nx + np.clip(c0 + b - 1, 0, nx - 1)
                      for a in range(4) for b in range(4)])
    weight = np.stack([wy[a] * wx[b] for a in range(4) for b in range(4)])
    return index, weight


def resample_heightmap(h: np.ndarray, ny: int, nx: int) -> np.ndarray:
    """The vertex-aligned heightmap on a (ny, nx) grid (cubic), for coarse-to-fine steps."""
    h = np.asarray(h, float)
    row = np.linspace(0, h.shape[0] - 1, ny)
    col = np.linspace(0, h.shape[1] - 1, nx)
    rr, cc = np.meshgrid(row, col, indexing="ij")
    return ndimage.map_coordinates(h, [rr, cc], order=3, mode="nearest")


def extent_pixel_centres(extent_mm: tuple[float, float], height_px: int, width_px: int
                         ) -> tuple[np.ndarray, np.ndarray]:
    """Pixel-centre coordinates (x, y), each (H, W), of an image over the extent."""
    ex, ey = extent_mm
    xs = -ex / 2 + (np.arange(width_px) + 0.5) * ex / width_px
    ys = ey / 2 - (np.arange(height_px) + 0.5) * ey / height_px
    return np.meshgrid(xs, ys)
