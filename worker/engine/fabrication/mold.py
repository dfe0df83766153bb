"""A printable mold for the jelly: a solid block with the jelly upside down as an open cavity.

The jelly is turned over by a rotation of 180 degrees about the x axis (a rotation, not a
mirror, so the cast jelly is the designed one and its caustic is not mirrored): its caustic
top surface becomes the cavity floor and its flat base lies in the mold's open top face, so
the free surface of the poured liquid forms the flat base. The block is the turned jelly's
bounding box grown by ``wall_mm`` on the four sides and by at least ``wall_mm`` below, centred
at x = y = 0 with its bottom on z = 0 (millimetres, z up), ready to slice for FDM printing.

The block is a whole number of ``layer_mm`` high (0.2 mm by default, so also of 0.1, 0.05 and
0.025 mm layers): printed upright from z = 0, its layer planes then fall on the jelly's
z = k * layer_mm, where the print model puts them (``printers.layered_heights``, axis z,
origin 0). The floor takes up the rounding.

The solid is built directly, without a boolean: the block's outer faces, its top face with
the jelly's footprint as a hole (triangulated by manifold3d), and the turned jelly's faces
other than its base, reversed, as the cavity. That is exactly the boolean ``block - jelly``
(the same surfaces), in tens of milliseconds instead of seconds; a jelly of another form
(no flat base with one outline) falls back to the manifold3d boolean.
"""

from __future__ import annotations

import math

import manifold3d
import numpy as np
import trimesh

# The poster's printer: Creality Ender-3 S1 Pro build volume (x, y, z) in mm.
BED_MM: tuple[float, float, float] = (220.0, 220.0, 250.0)
MIN_WALL_MM = 3.0
MOLD_LAYER_MM = 0.2  # the block height is a whole number of these (and of 0.1, 0.05, 0.025)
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


def whole_layers_mm(length_mm: float, layer_mm: float | None) -> float:
    """``length_mm`` rounded up to a whole number of ``layer_mm`` (unchanged for None or 0)."""
    if not layer_mm:
        return float(length_mm)
    n = math.ceil(length_mm / layer_mm - 1e-6)
    return n * float(layer_mm)


def mold_size_mm(jelly: trimesh.Trimesh, wall_mm: float = 4.0,
                 layer_mm: float | None = MOLD_LAYER_MM) -> tuple[float, float, float]:
    """(x, y, z) outer size in mm of the mold for ``jelly``, without building it."""
    lo, hi = np.asarray(jelly.bounds, dtype=float)
    half_x = max(abs(lo[0]), abs(hi[0])) + wall_mm
    half_y = max(abs(lo[1]), abs(hi[1])) + wall_mm
    return (2.0 * half_x, 2.0 * half_y,
            whole_layers_mm(float(hi[2] - lo[2]) + wall_mm, layer_mm))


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
               bed_mm: tuple[float, float, float] = BED_MM,
               layer_mm: float | None = MOLD_LAYER_MM) -> trimesh.Trimesh:
    """One watertight block with the jelly, upside down, as its open-top cavity (mm, z up).

    The block is centred at x = y = 0, its bottom on z = 0, a whole number of ``layer_mm``
    high (None: exactly the jelly's height + ``wall_mm``); the cavity opens in the top face
    exactly along the jelly's footprint. Raises ValueError for walls under 3 mm, a mold
    larger than the printer bed, or a jelly that is not a closed solid.
    """
    if not (np.isfinite(wall_mm) and wall_mm >= MIN_WALL_MM):
        raise ValueError(f"mold wall must be at least {MIN_WALL_MM:g} mm, got {wall_mm!r}")
    if layer_mm is not None and not (np.isfinite(layer_mm) and 0.0 <= layer_mm <= 1.0):
        raise ValueError(f"layer_mm must be between 0 and 1 mm (or None), got {layer_mm!r}")
    size = mold_size_mm(jelly, wall_mm, layer_mm)
    check_fits_bed(size, bed_mm)
    v = np.asarray(jelly.vertices, dtype=float)
    f = np.asarray(jelly.faces, dtype=np.int64)
    lo = float(v[:, 2].min())
    sx, sy, sz = size
    # turn over (x, y, z) -> (x, -y, -z) so the base (z = lo) lands on the top face z = sz
    turned = np.column_stack([v[:, 0], -v[:, 1], sz - (v[:, 2] - lo)])
    direct = _mold_direct(turned, f, v[:, 2] - lo, size)
    if direct is not None:
        return trimesh.Trimesh(vertices=direct[0], faces=direct[1], process=False,
                               validate=False)
    return _mold_boolean(v, f, lo, size)


def _base_outline(f: np.ndarray, height: np.ndarray) -> tuple[np.ndarray, np.ndarray] | None:
    """(base-face mask, outline loop) of a solid whose base is its lowest plane
    (``height`` 0 there); the loop's vertex indices in the base faces' edge order. None when
    there is no base or its outline is not one loop."""
    on_base = np.abs(height) <= 1e-9 * max(1.0, float(np.ptp(height)))
    base = on_base[f].all(axis=1)
    if not base.any():
        return None
    fb = f[base]
    edges = np.concatenate([fb[:, [0, 1]], fb[:, [1, 2]], fb[:, [2, 0]]])
    n = np.int64(len(height))
    key = edges[:, 0] * n + edges[:, 1]
    outline = edges[~np.isin(key, edges[:, 1] * n + edges[:, 0])]
    if len(outline) < 3 or len(np.unique(outline[:, 0])) != len(outline):
        return None
    nxt = dict(zip(outline[:, 0].tolist(), outline[:, 1].tolist()))
    loop = [int(outline[0, 0])]
    for _ in range(len(outline) - 1):
        loop.append(nxt.get(loop[-1], -1))
        if loop[-1] < 0:
            return None
    if nxt.get(loop[-1]) != loop[0] or len(set(loop)) != len(loop):
        return None
    return base, np.asarray(loop, dtype=np.int64)


def _mold_direct(turned: np.ndarray, f: np.ndarray, height: np.ndarray,
                 size: tuple[float, float, float]) -> tuple[np.ndarray, np.ndarray] | None:
    """The mold's (vertices, faces) without a boolean, or None if the jelly is not of the
    form this needs (a flat base bounded by one outline loop; genus 0, one body)."""
    from ..geometry.mesh import closed_oriented

    found = _base_outline(f, height)
    if found is None:
        return None
    base, loop = found
    sx, sy, sz = size
    hx, hy = sx / 2.0, sy / 2.0
    nv = len(turned)
    # block corners: bottom 0-3 then top 4-7, counter-clockwise from above from (-x, -y)
    ring = np.array([[-hx, -hy], [hx, -hy], [hx, hy], [-hx, hy]])
    corners = np.concatenate([np.column_stack([ring, np.zeros(4)]),
                              np.column_stack([ring, np.full(4, sz)])])
    c = nv + np.arange(8)
    box = [[c[0], c[2], c[1]], [c[0], c[3], c[2]]]  # bottom, normal -z
    for k in range(4):
        a, b = k, (k + 1) % 4
        box += [[c[a], c[b], c[4 + b]], [c[a], c[4 + b], c[4 + a]]]  # side, outward
    # the top face: the outer square (counter-clockwise) with the footprint as a hole; the
    # turned base faces are wound counter-clockwise from above, so the hole is the loop
    # reversed (clockwise), and its edges run against the cavity's (reversed) faces
    hole = loop[::-1]
    tri = np.asarray(manifold3d.triangulate([ring, turned[hole, :2]]), dtype=np.int64)
    ids = np.concatenate([c[4:8], hole])
    top = ids[tri]
    faces = np.concatenate([f[~base][:, ::-1], np.asarray(box, np.int64), top])
    verts = np.concatenate([turned, corners])
    used = np.zeros(len(verts), bool)
    used[faces] = True
    remap = np.cumsum(used) - 1
    verts, faces = verts[used], remap[faces]
    # one closed oriented surface of genus 0 (V - E + F = 2, E = 3F / 2): one body
    if not (closed_oriented(faces, len(verts)) and 2 * len(verts) - len(faces) == 4):
        return None
    return verts, faces


def _mold_boolean(v: np.ndarray, f: np.ndarray, lo: float,
                  size: tuple[float, float, float]) -> trimesh.Trimesh:
    """The mold by manifold3d's boolean ``block - jelly`` (any closed jelly)."""
    sx, sy, sz = size
    jelly = trimesh.Trimesh(v, f, process=False, validate=False)
    verts, faces = _with_collar(jelly, _OVERSHOOT_MM)
    turned = np.column_stack([verts[:, 0], -verts[:, 1], sz - (verts[:, 2] - lo)])
    cutter = _to_manifold(turned, faces, "jelly")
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
