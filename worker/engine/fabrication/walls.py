"""How thick a printed part is, and the jelly's top made printable before its mesh is built.

``wall_thickness`` is the standard wall-thickness analysis of a closed mesh: from points
sampled evenly over the surface, a ray cast inward along the inverted face normal (trimesh's
ray engine on Intel's Embree through embreex, a runtime dependency: trimesh's own engine
needs rtree, which the project does not install) measures the solid to the first surface it
meets. A fin or a thin rib shows as rays that cross it; a part
a nozzle can print has (nearly) none under its minimum feature width.

``printable_top`` repairs the heightmap: the jelly's top ``P = S + fade h`` (``shapes``) is
closed and opened by a flat disk of the printer's minimum feature width (grey-scale
morphology, ``scipy.ndimage``). The closing fills every valley of the top that the disk
cannot enter from above with a level floor: the mold's material over the top is then a union
of upright cylinders of that diameter, so a ray along any of its inward normals crosses at
least the diameter, and the mold has no fin thinner than that. The opening does the same for
the jelly's (and the printed master's) ridges. A slope, a dome and a bowl wider than the
disk are unchanged, and so is every dip or bump the disk would change by less than
``SHALLOW_MM`` (so a fin's last ``SHALLOW_MM`` may stay: a layer or two, a stub, not a
blade): the fine relief of a photograph's caustic is of that kind, and a full repair costs
it its picture (benchmarks/results-figures).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import trimesh
from scipy import ndimage

from ..geometry.shapes import Shape

WALL_SAMPLES = 20000  # surface points of the wall-thickness analysis
SHALLOW_MM = 0.2  # a valley or ridge the disk fills or cuts by less is kept (no fin)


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


def _disk(radius_px: tuple[float, float]) -> np.ndarray:
    """The footprint (bool) of a disk of ``radius_px`` (rows, columns) grid steps."""
    ry, rx = int(np.ceil(radius_px[0])), int(np.ceil(radius_px[1]))
    yy, xx = np.mgrid[-ry:ry + 1, -rx:rx + 1]
    return (yy / radius_px[0]) ** 2 + (xx / radius_px[1]) ** 2 <= 1.0


def _past_shallow(change: np.ndarray, shallow_mm: float) -> np.ndarray:
    """The part of a morphological change (>= 0, mm) kept: none where it is under
    ``shallow_mm``, all of it from twice that, a smoothstep between."""
    if shallow_mm <= 0:
        return change
    t = np.clip(change / shallow_mm - 1.0, 0.0, 1.0)
    return change * t * t * (3.0 - 2.0 * t)


def close_open(z: np.ndarray, spacing_mm: tuple[float, float], width_mm: float,
                    shallow_mm: float = SHALLOW_MM) -> np.ndarray:
    """A heightfield ``z`` (ny, nx) mm on a grid of ``spacing_mm`` (dy, dx), closed then
    opened by a flat disk of diameter ``width_mm``, where the disk's fill or cut is deeper
    than ``shallow_mm`` (``_past_shallow``): a dip or bump of a few tenths of a millimetre
    is no fin (a layer or two of the print), and it is a photograph's fine detail, so it
    stays. ``width_mm`` 0 returns ``z``. (A ball instead of the flat disk rounds the filled
    floors, which spread their light over the picture as haze: the ring's SSIM 0.87 -> 0.80
    against 0.82 with the disk.)"""
    z = np.asarray(z, np.float64)
    if width_mm <= 0:
        return z
    r = width_mm / 2.0
    fp = _disk((r / spacing_mm[0], r / spacing_mm[1]))
    closed = ndimage.grey_closing(z, footprint=fp, mode="nearest")
    z = z + _past_shallow(closed - z, shallow_mm)
    opened = ndimage.grey_opening(z, footprint=fp, mode="nearest")
    return z - _past_shallow(z - opened, shallow_mm)


@dataclass(frozen=True)
class Repair:
    heightmap: np.ndarray  # (ny, nx) mm, the repaired heightmap
    changed_mm: float  # the largest height change of the top
    changed_fraction: float  # share of the top's grid points moved more than 1 micrometre


def printable_top(shape: Shape, heightmap: np.ndarray, width_mm: float) -> Repair:
    """The heightmap whose top (``S + fade h``, footprint nodes only; the plate z = 0 around
    it, where the mold's top face and the plate lie) has no valley or ridge narrower than a
    disk of ``width_mm`` (``close_open``). Where the fade is under 5 % (the rim, where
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
    fixed = close_open(top, (dy, dx), width_mm)
    ok = fade >= 0.05
    out = h.copy()
    out[ok] = h[ok] + (fixed[ok] - top[ok]) / fade[ok]
    moved = np.abs(fade * (out - h))
    return Repair(out, float(moved.max()), float(np.count_nonzero(moved > 1e-3) / moved.size))
