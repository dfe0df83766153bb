"""How thick a printed part is, and the jelly's top made printable before its mesh is built.

``wall_thickness`` is the standard wall-thickness analysis of a closed mesh: from points
sampled evenly over the surface, a ray cast inward along the inverted face normal (trimesh's
ray engine: Embree through embreex when installed, else its own triangle tree) measures the
solid to the first surface it meets. A fin or a thin rib shows as rays that cross it; a part
a nozzle can print has (nearly) none under its minimum feature width.

``printable_top`` repairs the heightmap: the jelly's top ``P = S + fade h`` (``shapes``) is
closed and opened by a ball of the printer's minimum feature width (grey-scale morphology
with a non-flat, ball-shaped structuring element, ``scipy.ndimage``). The closing fills every
valley of the top that the ball cannot enter from above: the mold's material is then a union
of such balls, so a ray along any of its inward normals crosses at least the ball's diameter,
and the mold has no fin thinner than that. The opening does the same for the jelly's (and the
printed master's) ridges. A top whose curvature nowhere exceeds the ball's is unchanged.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import trimesh
from scipy import ndimage

from .shapes import Shape

WALL_SAMPLES = 20000  # surface points of the wall-thickness analysis


@dataclass(frozen=True)
class Walls:
    """The wall-thickness analysis of one mesh (mm)."""

    p1_mm: float  # the 1st percentile of the wall thickness over the surface
    min_mm: float
    median_mm: float
    thin_fraction: float  # share of the samples under ``limit_mm``
    thin_count: int
    samples: int  # rays that met the far side (a closed mesh: all of them)
    limit_mm: float

    def block(self) -> dict[str, float | int]:
        """result.json's figures: ``wall_mm_p1``, ``wall_mm_min``, ``thin_fraction`` ..."""
        return {"wall_mm_p1": round(self.p1_mm, 3), "wall_mm_min": round(self.min_mm, 3),
                "wall_mm_median": round(self.median_mm, 3),
                "thin_fraction": round(self.thin_fraction, 5), "thin_samples": self.thin_count,
                "wall_samples": self.samples, "min_feature_mm": self.limit_mm}


def wall_thickness(vertices: np.ndarray, faces: np.ndarray, limit_mm: float,
                   samples: int = WALL_SAMPLES, seed: int = 0) -> Walls:
    """Wall thickness of the closed, outward-oriented mesh ``vertices`` (n, 3) float mm,
    ``faces`` (m, 3) int: ``samples`` points drawn uniformly by area (fixed ``seed``), each
    cast along its face's inverted normal from 1 micrometre inside; the distance to the first
    hit is the wall there. Rays that meet nothing (a hole in the mesh) are left out.
    Raises ValueError for a mesh with no area."""
    mesh = trimesh.Trimesh(np.asarray(vertices, np.float64), np.asarray(faces, np.int64),
                           process=False)
    if not mesh.area > 0:
        raise ValueError("the mesh has no surface to measure")
    points, face_idx = trimesh.sample.sample_surface(mesh, samples, seed=seed)
    inward = -mesh.face_normals[face_idx]
    eps = 1e-3
    origins = points + eps * inward
    hit_at, ray_idx, _ = mesh.ray.intersects_location(origins, inward, multiple_hits=False)
    dist = np.full(len(points), np.inf)
    d = np.einsum("ij,ij->i", hit_at - origins[ray_idx], inward[ray_idx]) + eps
    np.minimum.at(dist, ray_idx, d)
    dist = dist[np.isfinite(dist)]
    if dist.size == 0:
        raise ValueError("no inward ray met the far side: the mesh is not closed")
    thin = int(np.count_nonzero(dist < limit_mm))
    return Walls(float(np.percentile(dist, 1)), float(dist.min()), float(np.median(dist)),
                 thin / dist.size, thin, int(dist.size), float(limit_mm))


def _ball(radius_px: tuple[float, float], radius_mm: float) -> tuple[np.ndarray, np.ndarray]:
    """The footprint (bool) and heights (mm, 0 at the centre, falling to -r at the rim) of
    a ball of ``radius_mm`` on a grid of ``radius_px`` (rows, columns) per radius."""
    ry, rx = int(np.ceil(radius_px[0])), int(np.ceil(radius_px[1]))
    yy, xx = np.mgrid[-ry:ry + 1, -rx:rx + 1]
    rho2 = (yy / radius_px[0]) ** 2 + (xx / radius_px[1]) ** 2
    inside = rho2 <= 1.0
    cap = radius_mm * (np.sqrt(np.clip(1.0 - rho2, 0.0, 1.0)) - 1.0)
    return inside, np.where(inside, cap, 0.0)


def ball_close_open(z: np.ndarray, spacing_mm: tuple[float, float], width_mm: float
                    ) -> np.ndarray:
    """A heightfield ``z`` (ny, nx) mm on a grid of ``spacing_mm`` (dy, dx), closed then
    opened by a ball of diameter ``width_mm`` (rolled over it from above, then from below).
    ``width_mm`` 0 returns ``z``."""
    z = np.asarray(z, np.float64)
    if width_mm <= 0:
        return z
    r = width_mm / 2.0
    fp, cap = _ball((r / spacing_mm[0], r / spacing_mm[1]), r)
    closed = ndimage.grey_closing(z, footprint=fp, structure=cap, mode="nearest")
    return ndimage.grey_opening(closed, footprint=fp, structure=cap, mode="nearest")


@dataclass(frozen=True)
class Repair:
    heightmap: np.ndarray  # (ny, nx) mm, the repaired heightmap
    changed_mm: float  # the largest height change of the top
    changed_fraction: float  # share of the top's grid points moved more than 1 micrometre


def printable_top(shape: Shape, heightmap: np.ndarray, width_mm: float) -> Repair:
    """The heightmap whose top (``S + fade h``, footprint nodes only; the plate z = 0 around
    it, where the mold's top face and the plate lie) has no valley or ridge narrower than a
    ball of ``width_mm`` (``ball_close_open``). Where the fade is under 5 % (the rim, where
    the top is the shape's own) the heightmap is kept."""
    h = np.asarray(heightmap, np.float64)
    ny, nx = h.shape
    x, y = shape.grid_xy(ny, nx)
    inside = shape.contains(x, y)
    z0 = np.where(inside, shape.top(x, y)[0], 0.0)
    fade = np.where(inside, shape.fade(x, y), 0.0)
    top = np.where(inside, z0 + fade * h, 0.0)
    dy = 2.0 * shape.half_extents[1] / max(1, ny - 1)
    dx = 2.0 * shape.half_extents[0] / max(1, nx - 1)
    fixed = ball_close_open(top, (dy, dx), width_mm)
    ok = fade >= 0.05
    out = h.copy()
    out[ok] = h[ok] + (fixed[ok] - top[ok]) / fade[ok]
    moved = np.abs(fade * (out - h))
    return Repair(out, float(moved.max()), float(np.count_nonzero(moved > 1e-3) / moved.size))
