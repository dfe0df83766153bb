"""A printable mold for the jelly: a solid block with the jelly upside down as an open cavity.

The jelly is turned over by a rotation of 180 degrees about the x axis (a rotation, not a
mirror, so the cast jelly is the designed one and its caustic is not mirrored): its caustic
top surface becomes the cavity floor and its flat base lies in the mold's open top face, so
the free surface of the poured liquid forms the flat base. The block is the turned jelly's
bounding box grown by ``wall_mm`` on the four sides and below, centred at x = y = 0 with its
bottom on z = 0 (millimetres, z up), ready to slice for FDM printing.
"""

from __future__ import annotations

import manifold3d
import numpy as np
import trimesh

# The poster's printer: Creality Ender-3 S1 Pro build volume (x, y, z) in mm.
BED_MM: tuple[float, float, float] = (220.0, 220.0, 250.0)
MIN_WALL_MM = 3.0
_OVERSHOOT_MM = 1.0  # the cutter rises this far above the top face: nothing is coplanar


def _to_manifold(vertices: np.ndarray, faces: np.ndarray, what: str) -> manifold3d.Manifold:
    mesh = manifold3d.Mesh(
        vert_properties=np.ascontiguousarray(vertices, dtype=np.float32),
        tri_verts=np.ascontiguousarray(faces, dtype=np.uint32),
    )
    m = manifold3d.Manifold(mesh)
    status = m.status()
    if status != manifold3d.Error.NoError:
        raise ValueError(f"the {what} is not a closed manifold solid ({status.name})")
    return m


def _with_collar(jelly: trimesh.Trimesh, depth: float) -> tuple[np.ndarray, np.ndarray]:
    """The jelly with its flat base pushed ``depth`` below z = 0 by vertical collar walls.

    The base faces (all three vertices on the base plane) move onto copies of their vertices
    at z = -depth, and each edge of the base's outline gets a vertical wall quad, so the
    solid is the jelly plus its footprint extruded downwards.
    """
    v = np.asarray(jelly.vertices, dtype=float)
    f = np.asarray(jelly.faces, dtype=np.int64)
    z0 = float(v[:, 2].min())
    on_base = np.abs(v[:, 2] - z0) <= 1e-9 * max(1.0, float(np.ptp(v[:, 2])))
    base = on_base[f].all(axis=1)
    if not base.any():
        raise ValueError("the jelly has no flat base on its lowest plane")
    base_verts = np.unique(f[base])
    copy = np.full(len(v), -1, dtype=np.int64)
    copy[base_verts] = len(v) + np.arange(len(base_verts))
    lowered = v[base_verts].copy()
    lowered[:, 2] = z0 - depth
    # the outline: directed base edges whose reverse is not a base edge
    fb = f[base]
    edges = np.concatenate([fb[:, [0, 1]], fb[:, [1, 2]], fb[:, [2, 0]]])
    key = edges[:, 0] * len(v) + edges[:, 1]
    rkey = edges[:, 1] * len(v) + edges[:, 0]
    outline = edges[~np.isin(key, rkey)]
    a, b = outline[:, 0], outline[:, 1]
    walls = np.concatenate([np.stack([a, b, copy[b]], 1), np.stack([a, copy[b], copy[a]], 1)])
    faces = np.concatenate([f[~base], copy[fb], walls])
    return np.concatenate([v, lowered]), faces


def mold_size_mm(jelly: trimesh.Trimesh, wall_mm: float = 4.0) -> tuple[float, float, float]:
    """(x, y, z) outer size in mm of the mold for ``jelly``, without building it."""
    lo, hi = np.asarray(jelly.bounds, dtype=float)
    half_x = max(abs(lo[0]), abs(hi[0])) + wall_mm
    half_y = max(abs(lo[1]), abs(hi[1])) + wall_mm
    return 2.0 * half_x, 2.0 * half_y, float(hi[2] - lo[2]) + wall_mm


def check_fits_bed(size_mm: tuple[float, float, float],
                   bed_mm: tuple[float, float, float] = BED_MM) -> None:
    """Raise ValueError when a mold of ``size_mm`` fits the printer bed in neither orientation."""
    sx, sy, sz = size_mm
    bx, by, bz = (float(v) for v in bed_mm)
    if sz <= bz and ((sx <= bx and sy <= by) or (sx <= by and sy <= bx)):
        return
    raise ValueError(
        f"the mold would be {sx:.0f} x {sy:.0f} x {sz:.0f} mm, which does not fit the "
        f"printer bed of {bx:.0f} x {by:.0f} x {bz:.0f} mm; choose a smaller jelly (or thinner "
        "mold walls)"
    )


def build_mold(jelly: trimesh.Trimesh, wall_mm: float = 4.0,
               bed_mm: tuple[float, float, float] = BED_MM) -> trimesh.Trimesh:
    """One watertight block with the jelly, upside down, as its open-top cavity (mm, z up).

    The block is centred at x = y = 0, its bottom on z = 0; the cavity opens in the top face
    exactly along the jelly's footprint. Raises ValueError for walls under 3 mm, a mold
    larger than the printer bed, or a jelly that is not a closed solid.
    """
    if not (np.isfinite(wall_mm) and wall_mm >= MIN_WALL_MM):
        raise ValueError(f"mold wall must be at least {MIN_WALL_MM:g} mm, got {wall_mm!r}")
    size = mold_size_mm(jelly, wall_mm)
    check_fits_bed(size, bed_mm)
    lo, hi = np.asarray(jelly.bounds, dtype=float)
    height = float(hi[2] - lo[2])
    verts, faces = _with_collar(jelly, _OVERSHOOT_MM)
    # turn over (x, y, z) -> (x, -y, -z) so the base (z = lo) lands on the top face
    turned = np.column_stack([verts[:, 0], -verts[:, 1], height + wall_mm - (verts[:, 2] - lo[2])])
    cutter = _to_manifold(turned, faces, "jelly")
    sx, sy, sz = size
    block = manifold3d.Manifold.cube((sx, sy, sz)).translate((-sx / 2.0, -sy / 2.0, 0.0))
    solid = block - cutter
    result = solid.to_mesh()
    mold = trimesh.Trimesh(
        vertices=np.asarray(result.vert_properties[:, :3], dtype=np.float64),
        faces=np.asarray(result.tri_verts, dtype=np.int64),
        process=False,
    )
    ok = (solid.status() == manifold3d.Error.NoError and solid.volume() > 0.0
          and mold.is_watertight and mold.is_winding_consistent and mold.body_count == 1)
    if not ok:
        raise ValueError(
            "the mold boolean did not give one closed solid "
            f"(status={solid.status().name}, watertight={mold.is_watertight}, "
            f"bodies={mold.body_count})"
        )
    return mold


def cavity_volume_mm3(mold: trimesh.Trimesh) -> float:
    """Volume of the mold's cavity: its bounding block less its material."""
    return float(np.prod(mold.extents)) - float(mold.volume)
