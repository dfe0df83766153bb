"""The jelly as one closed, printable solid: the displaced top surface over the shape's sides.

Coordinates follow :mod:`worker.engine.geometry.shapes`: millimetres, z up, the flat base on z = 0,
footprint centred at x = y = 0. The top surface is ``P = S + fade * h * n`` sampled at the
vertices of a top mesh whose long side has ``mesh_res`` vertices; the displacement fades to 0
at the footprint's boundary, so the rim lies exactly on the undisplaced shape's boundary and
the sides and base are the shape's own (flat, exact) faces.

Every vertex is created once and shared by index, so the mesh is closed by construction;
all faces are wound counter-clockwise seen from outside (outward normals).
"""

from __future__ import annotations

import functools
import math
import os
from pathlib import Path

import numpy as np
import trimesh

from ..files import atomic_write
from .shapes import Shape, sample_heightmap

MIN_THICKNESS_MM = 2.0


# --- small triangulation helpers -------------------------------------------------------------
def _grid_faces(index: np.ndarray) -> np.ndarray:
    """Triangles of a vertex grid ``index`` (rows towards -y, columns towards +x), normals up.

    Seen from above, row ``i`` lies above row ``i + 1``; each quad (a b / c d) becomes the
    counter-clockwise triangles (a, c, d) and (a, d, b).
    """
    a = index[:-1, :-1].ravel()
    b = index[:-1, 1:].ravel()
    c = index[1:, :-1].ravel()
    d = index[1:, 1:].ravel()
    return np.concatenate([np.stack([a, c, d], 1), np.stack([a, d, b], 1)])


def _zip_rings(inner: np.ndarray, outer: np.ndarray) -> np.ndarray:
    """Triangles of the annulus between two concentric closed rings, counter-clockwise.

    Both rings are vertex indices ordered by increasing angle, vertex 0 of each at angle 0
    and vertex ``k`` of a ring of ``n`` at angle ``2 pi k / n``. The rings are merged by
    angle, so every triangle spans one step of one ring.
    """
    na, nb = len(inner), len(outer)
    if na == 1:
        return np.stack([outer, np.roll(outer, -1), np.full(nb, inner[0])], 1)
    keys = np.concatenate([(np.arange(nb) + 1.0) / nb, (np.arange(na) + 1.0) / na])
    is_outer = np.concatenate([np.ones(nb, bool), np.zeros(na, bool)])
    order = np.lexsort((~is_outer, keys))  # by angle, an outer step first on ties
    step_outer = is_outer[order]
    i = np.cumsum(step_outer) - step_outer  # outer steps taken before this event
    j = np.cumsum(~step_outer) - ~step_outer
    o0, o1 = outer[i % nb], outer[(i + 1) % nb]
    a0, a1 = inner[j % na], inner[(j + 1) % na]
    return np.where(
        step_outer[:, None], np.stack([o0, o1, a0], 1), np.stack([a0, o0, a1], 1)
    )


def _disk_rings(radius: float, n_rim: int, growth: float = 1.5) -> list[tuple[float, int]]:
    """(radius, vertex count) of graded rings from a rim of ``n_rim`` vertices inwards.

    The spacing grows by ``growth`` per ring, so a flat disk with a fine rim needs only a few
    times ``n_rim`` well-shaped triangles instead of a full fine grid.
    """
    rings = [(radius, n_rim)]
    r, s = radius, 2.0 * math.pi * radius / n_rim
    while True:
        s *= growth
        r_next = r - s
        if r_next < s:
            return rings
        n = max(6, round(2.0 * math.pi * r_next / s))
        rings.append((r_next, n))
        r, s = r_next, 2.0 * math.pi * r_next / n


def _ring_xy(r: float, n: int) -> np.ndarray:
    t = 2.0 * math.pi * np.arange(n) / n
    return np.stack([r * np.cos(t), r * np.sin(t)], 1)


def _fan(corner: int, chain: np.ndarray) -> np.ndarray:
    """Fan from ``corner`` over a chain: (corner, c0, c1), (corner, c1, c2), ..."""
    return np.stack([np.full(len(chain) - 1, corner), chain[:-1], chain[1:]], 1)


# --- the top surfaces ------------------------------------------------------------------------
def _check_heights(shape: Shape, heightmap: np.ndarray) -> np.ndarray:
    h = np.asarray(heightmap, dtype=float)
    if h.ndim != 2 or min(h.shape) < 2:
        raise ValueError(f"heightmap must be a 2-D (ny, nx) array of at least 2 x 2, got {h.shape}")
    if not np.all(np.isfinite(h)):
        bad = int(np.count_nonzero(~np.isfinite(h)))
        raise ValueError(f"heightmap has {bad} NaN or infinite value(s); it must be finite mm")
    return h


def _displace(shape: Shape, h: np.ndarray, x: np.ndarray, y: np.ndarray,
              rim: np.ndarray) -> np.ndarray:
    """Displaced top points (n, 3) at (x, y); ``rim`` marks points on the footprint boundary.

    Raises ValueError where the top would come closer than MIN_THICKNESS_MM to the base.
    """
    heights = sample_heightmap(h, shape, x, y)  # Catmull-Rom: the optimiser's surface
    p = shape.displaced_top(x, y, heights)
    z0 = shape.top(x, y)[0]
    # exactly the undisplaced rim (fade is 0 there, up to rounding of the boundary distance)
    p[rim] = np.stack([x[rim], y[rim], z0[rim]], 1)
    inner = ~rim
    # Where the undisplaced shape is at least MIN_THICKNESS_MM thick the displaced top must be
    # too; nearer the rim of a curved top (thinner by nature) it must stay above the base.
    thin = inner & (((z0 >= MIN_THICKNESS_MM) & (p[:, 2] < MIN_THICKNESS_MM)) | (p[:, 2] <= 0.0))
    if np.any(thin):
        k = int(np.flatnonzero(thin)[np.argmin(p[thin, 2])])
        raise ValueError(
            f"the displaced top comes within {max(p[k, 2], 0.0):.2f} mm of the base at "
            f"x = {x[k]:.1f}, y = {y[k]:.1f} mm (at least {MIN_THICKNESS_MM:g} mm is needed); "
            "use a smaller max displacement or a taller jelly"
        )
    return p


def _box_solid(shape: Shape, h: np.ndarray, mesh_res: int) -> tuple[np.ndarray, np.ndarray]:
    """Cube / rectangular prism: grid top, four vertical walls, a two-triangle base."""
    ny, nx = shape.grid_shape(mesh_res)
    gx, gy = shape.grid_xy(ny, nx)
    x, y = gx.ravel(), gy.ravel()
    idx = np.arange(ny * nx).reshape(ny, nx)
    rim = np.zeros((ny, nx), bool)
    rim[0, :] = rim[-1, :] = rim[:, 0] = rim[:, -1] = True
    top = _displace(shape, h, x, y, rim.ravel())
    hx, hy = shape.half_extents
    # base corners, counter-clockwise from above: (-x,-y), (+x,-y), (+x,+y), (-x,+y)
    nb = ny * nx
    corners = np.array([[-hx, -hy, 0.0], [hx, -hy, 0.0], [hx, hy, 0.0], [-hx, hy, 0.0]])
    verts = np.concatenate([top, corners])
    b = nb + np.arange(4)
    # top rim edges, each walked counter-clockwise from above (outside on the right)
    edges = [idx[-1, :], idx[::-1, -1], idx[0, ::-1], idx[:, 0]]  # -y, +x, +y, -x sides
    faces = [_grid_faces(idx)]
    for k, chain in enumerate(edges):
        b0, b1 = b[k], b[(k + 1) % 4]
        mid = len(chain) // 2
        # triangles (b0, t_{i+1}, t_i) over the first half, (b1, ...) over the second, and
        # (b0, b1, t_mid) between them: a wall with no vertex other than its four corners' rim.
        faces.append(np.stack([np.full(mid, b0), chain[1:mid + 1], chain[:mid]], 1))
        faces.append(np.stack([np.full(len(chain) - 1 - mid, b1), chain[mid + 1:],
                               chain[mid:-1]], 1))
        faces.append(np.array([[b0, b1, chain[mid]]]))
    faces.append(np.array([[b[0], b[2], b[1]], [b[0], b[3], b[2]]]))  # base, normal -z
    return verts, np.concatenate(faces)


def _hemisphere_solid(shape: Shape, h: np.ndarray, mesh_res: int
                      ) -> tuple[np.ndarray, np.ndarray]:
    """Hemisphere: concentric rings evenly spaced in polar angle, a graded flat base disk."""
    r = shape.radius_mm
    # ~16 K^2 / pi triangles on top; K rings for about 2 mesh_res^2 of them
    k_rings = max(3, round(mesh_res * math.sqrt(math.pi / 8.0)))
    dphi = 0.5 * math.pi / k_rings
    counts = [1] + [max(6, round(4 * k_rings * math.sin(k * dphi))) for k in range(1, k_rings + 1)]
    radii = [0.0] + [r * math.sin(k * dphi) for k in range(1, k_rings)] + [r]
    xy = np.concatenate([_ring_xy(rk, n) if n > 1 else np.zeros((1, 2))
                         for rk, n in zip(radii, counts)])
    starts = np.concatenate([[0], np.cumsum(counts)])
    rim = np.zeros(len(xy), bool)
    rim[starts[-2]:] = True
    top = _displace(shape, h, xy[:, 0], xy[:, 1], rim)
    top[rim, 2] = 0.0  # the rim circle lies on the base plane
    rings = [np.arange(starts[k], starts[k + 1]) for k in range(len(counts))]
    faces = [_zip_rings(rings[k - 1], rings[k]) for k in range(1, len(rings))]
    # base: the rim ring again (shared), then graded rings inward, then a centre vertex
    verts = [top]
    n_verts = len(top)
    base_rings = [rings[-1]]
    for rk, n in _disk_rings(r, counts[-1])[1:]:
        verts.append(np.column_stack([_ring_xy(rk, n), np.zeros(n)]))
        base_rings.append(np.arange(n_verts, n_verts + n))
        n_verts += n
    verts.append(np.zeros((1, 3)))
    base_rings.append(np.array([n_verts]))
    for k in range(1, len(base_rings)):
        faces.append(_zip_rings(base_rings[k], base_rings[k - 1])[:, ::-1])  # normal -z
    return np.concatenate(verts), np.concatenate(faces)


def _half_cylinder_solid(shape: Shape, h: np.ndarray, mesh_res: int
                         ) -> tuple[np.ndarray, np.ndarray]:
    """Half cylinder along x: grid top evenly spaced in arc, semicircular end caps, flat base."""
    r = shape.radius_mm
    length = shape.width_mm
    arc = math.pi * r
    if length >= arc:
        nx, nt = mesh_res, max(5, round(mesh_res * arc / length))
    else:
        nx, nt = max(4, round(mesh_res * length / arc)), mesh_res
    nt += 1 - nt % 2  # odd, so that a row of vertices runs along the crest
    theta = np.linspace(0.5 * math.pi, -0.5 * math.pi, nt)  # row 0 at +y like the contract
    ys = r * np.sin(theta)
    ys[0], ys[-1] = r, -r
    xs = np.linspace(-0.5 * length, 0.5 * length, nx)
    gx, gy = np.meshgrid(xs, ys)
    idx = np.arange(nt * nx).reshape(nt, nx)
    rim = np.zeros((nt, nx), bool)
    rim[0, :] = rim[-1, :] = rim[:, 0] = rim[:, -1] = True
    verts = _displace(shape, h, gx.ravel(), gy.ravel(), rim.ravel())
    faces = [_grid_faces(idx)]
    # base: strips across y between the two rim rows (z = 0), normal -z; the end columns
    # also take the midpoints (x = -+L/2, 0, 0) of the short edges, the end caps' fan centres
    mids = len(verts) + np.arange(2)
    verts = np.concatenate([verts, [[xs[0], 0.0, 0.0], [xs[-1], 0.0, 0.0]]])
    a, b = idx[-1, :-1], idx[-1, 1:]  # y = -R
    c, d = idx[0, :-1], idx[0, 1:]  # y = +R
    faces.append(np.stack([a[:-1], d[:-1], b[:-1]], 1))
    faces.append(np.stack([a[1:], c[1:], d[1:]], 1))
    faces.append(np.array([
        [a[0], mids[0], d[0]], [mids[0], c[0], d[0]],  # first column, short edge split
        [a[-1], d[-1], mids[1]], [a[-1], mids[1], b[-1]],  # last column, short edge split
    ]))
    # end caps: fans from the short edges' midpoints over the arcs
    for col, mid, flip in ((0, mids[0], True), (nx - 1, mids[1], False)):
        cap = _fan(mid, idx[:, col])  # arc from y = +R over the top to y = -R
        faces.append(cap[:, ::-1] if flip else cap)
    return verts, np.concatenate(faces)


_BUILDERS = {
    "cube": _box_solid,
    "rectangular_prism": _box_solid,
    "hemisphere": _hemisphere_solid,
    "half_cylinder": _half_cylinder_solid,
}


def build_jelly_mesh(shape: Shape, heightmap: np.ndarray, mesh_res: int) -> trimesh.Trimesh:
    """The jelly as one closed solid (mm, z up, base on z = 0) with the displaced top.

    ``heightmap`` is (ny, nx) mm on the contract's vertex-aligned grid; ``mesh_res`` is the
    number of vertices along the top mesh's long side (about 2 mesh_res^2 top triangles).
    Raises ValueError for non-finite heights or a top closer than 2 mm to the base.
    """
    if shape.kind not in _BUILDERS:
        raise ValueError(f"unknown shape {shape.kind!r}")
    if int(mesh_res) != mesh_res or mesh_res < 8:
        raise ValueError(f"mesh_res must be an integer of at least 8, got {mesh_res!r}")
    h = _check_heights(shape, heightmap)
    verts, faces = _BUILDERS[shape.kind](shape, h, int(mesh_res))
    return trimesh.Trimesh(vertices=verts, faces=faces.astype(np.int64), process=False,
                           validate=False)


# --- output ----------------------------------------------------------------------------------
def _stored_arrays(vertices: np.ndarray, faces: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(vertices, faces) as a binary STL reader rebuilds them: float32 corners merged by
    exact position, faces with a repeated corner dropped, unreferenced vertices removed.

    Vertices that are already distinct in float32 (every mesh built here) keep their order
    and index; the check for that is one sort of a 64-bit hash of the float32 bits.
    """
    v32 = np.ascontiguousarray(vertices, dtype=np.float32) + np.float32(0.0)  # -0 -> +0
    f = np.asarray(faces, dtype=np.int64)
    bits = v32.view(np.uint32).astype(np.uint64)
    key = bits[:, 0] * np.uint64(0x9E3779B97F4A7C15) ^ (bits[:, 1] << np.uint64(21)) \
        ^ bits[:, 1] * np.uint64(0xC2B2AE3D27D4EB4F) ^ bits[:, 2] * np.uint64(0x165667B19E3779F9)
    key.sort()
    if len(key) > 1 and bool(np.any(key[1:] == key[:-1])):  # maybe equal corners: merge
        v32, inverse = np.unique(v32, axis=0, return_inverse=True)
        f = inverse.reshape(-1)[f]
    keep = (f[:, 0] != f[:, 1]) & (f[:, 1] != f[:, 2]) & (f[:, 0] != f[:, 2])
    if not keep.all():
        f = f[keep]
        used = np.zeros(len(v32), bool)
        used[f] = True
        if not used.all():
            remap = np.cumsum(used) - 1
            v32, f = v32[used], remap[f]
    return v32.astype(np.float64), f


def closed_oriented(faces: np.ndarray, n_vertices: int) -> bool:
    """True when every edge of ``faces`` (m, 3) is shared by exactly two faces that traverse
    it in opposite directions: watertight and consistently wound (trimesh's
    ``is_watertight and is_winding_consistent`` for a mesh without repeated corners).

    One sort: each directed edge a -> b is keyed by its undirected edge and, in the lowest
    bit, its direction; sorted, the keys must come in pairs (one each way) of distinct edges.
    """
    f = np.asarray(faces, dtype=np.int64)
    if len(f) == 0:
        return False
    a = f.ravel()
    b = f[:, [1, 2, 0]].ravel()
    key = (np.minimum(a, b) * np.int64(n_vertices) + np.maximum(a, b)) * 2 + (a > b)
    key.sort()
    first, second = key[0::2], key[1::2]
    return bool(np.all(second - first == 1) & (first[0] % 2 == 0) & np.all(first % 2 == 0)
                & np.all(first[1:] > second[:-1]))


def _corners_and_normals(vertices: np.ndarray, faces: np.ndarray
                         ) -> tuple[np.ndarray, np.ndarray]:
    """Triangle corners (m, 3, 3) and unnormalised normals e1 x e2 (m, 3), both float32 (the
    corners exactly as STL stores them)."""
    t = np.take(np.asarray(vertices, np.float32), np.asarray(faces), axis=0)
    e1 = t[:, 1] - t[:, 0]
    e2 = t[:, 2] - t[:, 0]
    n = np.empty((len(t), 3), np.float32)
    n[:, 0] = e1[:, 1] * e2[:, 2] - e1[:, 2] * e2[:, 1]
    n[:, 1] = e1[:, 2] * e2[:, 0] - e1[:, 0] * e2[:, 2]
    n[:, 2] = e1[:, 0] * e2[:, 1] - e1[:, 1] * e2[:, 0]
    return t, n


def _volume_mm3(t: np.ndarray, n: np.ndarray) -> float:
    return float(np.einsum("ij,ij->", t[:, 0], n, dtype=np.float64) / 6.0)


def signed_volume_mm3(vertices: np.ndarray, faces: np.ndarray) -> float:
    """Enclosed volume of a closed, outward-wound triangle mesh (divergence theorem), with
    the corners rounded to float32 as in STL."""
    return _volume_mm3(*_corners_and_normals(vertices, faces))


def as_stored_in_stl(mesh: trimesh.Trimesh) -> trimesh.Trimesh:
    """The mesh as a slicer will read it back from binary STL.

    STL keeps float32 corner positions and no shared vertices, so a reader merges corners by
    position. Two vertices of a boolean's output that coincide in float32 then become one, and
    the sliver faces between them collapse to faces with a repeated corner. Those are removed
    here (they carry no area), so what we check is what gets printed.
    """
    v, f = _stored_arrays(mesh.vertices, mesh.faces)
    return trimesh.Trimesh(v, f, process=False, validate=False)


def _stl_records(t: np.ndarray, n: np.ndarray) -> np.ndarray:
    """The triangle records of binary STL, (m, 25) uint16 = 50 bytes a triangle: float32
    unit normal, the three float32 corners, a zero attribute."""
    m = len(t)
    length = np.sqrt(np.einsum("ij,ij->i", n, n))
    rec = np.zeros((m, 25), np.uint16)
    f32 = rec[:, :24].view(np.float32)  # (m, 12): normal, corner 0, 1, 2
    np.divide(n, np.where(length > 0, length, np.float32(1.0))[:, None], out=f32[:, :3])
    f32[:, 3:] = t.reshape(m, 9)
    return rec


_STL_HEADER = b"edible-caustics binary STL, millimetres".ljust(80, b" ")


def stl_bytes(vertices: np.ndarray, faces: np.ndarray) -> bytes:
    """Binary STL of a triangle mesh: an 80-byte header, the count, 50 bytes a triangle."""
    rec = _stl_records(*_corners_and_normals(vertices, faces))
    return _STL_HEADER + np.uint32(len(rec)).tobytes() + rec.tobytes()


@functools.lru_cache(maxsize=4)
def mesh_top(shape: Shape, mesh_res: int) -> tuple[np.ndarray, np.ndarray]:
    """(xy of the top vertices (n, 2), top triangles (m, 3) into them) of the exported mesh
    (read-only arrays, built once per shape and resolution).

    The top is what ``build_jelly_mesh`` displaces: the faces of the undisplaced solid that
    face up (the base faces down, the walls sideways).
    """
    solid = build_jelly_mesh(shape, np.zeros((2, 2)), mesh_res)
    v = np.asarray(solid.vertices, float)
    f = np.asarray(solid.faces, np.int64)
    nz = np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]])[:, 2]
    top = f[nz > 1e-12]
    used, inverse = np.unique(top, return_inverse=True)
    xy, tris = v[used, :2], inverse.reshape(top.shape).astype(np.uint32)
    xy.flags.writeable = tris.flags.writeable = False
    return xy, tris


def write_stl(mesh: trimesh.Trimesh, path: str | os.PathLike[str]) -> Path:
    """Write ``mesh`` as binary STL to ``path`` atomically (temporary file, then rename).

    The mesh as a reader rebuilds it from the file (float32 corners merged by position) must
    be one watertight, consistently wound solid of positive volume; else ValueError.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    v, f = _stored_arrays(mesh.vertices, mesh.faces)
    t, n = _corners_and_normals(v, f)
    if not (closed_oriented(f, len(v)) and _volume_mm3(t, n) > 0.0):
        raise ValueError(f"{path.name} would not be a closed watertight solid; "
                         "try a smoother design (a larger lambda) or another mesh resolution")
    rec = _stl_records(t, n)
    return atomic_write(path, _STL_HEADER + np.uint32(len(rec)).tobytes()
                        + memoryview(rec).cast("B").tobytes())


def read_stl(path: str | os.PathLike[str]) -> tuple[np.ndarray, np.ndarray]:
    """(vertices (n, 3) float64 mm, faces (m, 3) int64) of a binary STL as a slicer reads
    it: the float32 corners merged by exact position, faces with a repeated corner dropped
    (what ``write_stl`` checked it would be). Raises ValueError for a file that is not a
    binary STL."""
    raw = Path(path).read_bytes()
    if len(raw) < 84:
        raise ValueError(f"{Path(path).name} is not a binary STL")
    n = int.from_bytes(raw[80:84], "little")
    if len(raw) != 84 + 50 * n:
        raise ValueError(f"{Path(path).name} is not a binary STL of {n} triangles")
    rec = np.frombuffer(raw, np.dtype([("n", "<f4", 3), ("v", "<f4", (3, 3)), ("a", "<u2")]),
                        count=n, offset=84)
    corners = np.ascontiguousarray(rec["v"].reshape(-1, 3)) + np.float32(0.0)  # -0 -> +0
    bits = corners.view(np.uint32)  # exact positions, bit for bit
    order = np.lexsort((bits[:, 2], bits[:, 1], bits[:, 0]))
    sorted_bits = bits[order]
    new = np.r_[True, np.any(sorted_bits[1:] != sorted_bits[:-1], axis=1)]
    inverse = np.empty(len(bits), np.int64)
    inverse[order] = np.cumsum(new) - 1
    v = corners[order[new]].astype(np.float64)
    f = inverse.reshape(-1, 3)
    keep = (f[:, 0] != f[:, 1]) & (f[:, 1] != f[:, 2]) & (f[:, 0] != f[:, 2])
    return v, f[keep]


def mesh_report_arrays(vertices: np.ndarray, faces: np.ndarray) -> dict:
    """``mesh_report`` of (vertices, faces) as ``read_stl`` gives them: watertight (every
    edge in exactly two faces), is_volume (watertight, consistently wound, positive volume),
    bodies (connected parts), volume_ml, bbox_mm, triangles."""
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components

    v, f = np.asarray(vertices, np.float64), np.asarray(faces, np.int64)
    a, b = f.ravel(), f[:, [1, 2, 0]].ravel()
    edges = np.sort(np.minimum(a, b) * np.int64(len(v)) + np.maximum(a, b))
    # each edge in exactly two faces: the sorted keys come in equal pairs, distinct pairs
    watertight = bool(len(f) > 0 and len(edges) % 2 == 0 and np.all(edges[0::2] == edges[1::2])
                      and np.all(edges[2::2] != edges[1:-1:2]))
    volume = signed_volume_mm3(v, f)
    graph = coo_matrix((np.ones(len(a), np.int8), (a, b)), shape=(len(v), len(v)))
    bodies = connected_components(graph, directed=False)[0]
    return {
        "watertight": watertight,
        "is_volume": bool(watertight and closed_oriented(f, len(v)) and volume > 0),
        "bodies": int(bodies),
        "volume_ml": float(volume) / 1000.0,
        "bbox_mm": [float(x) for x in (v.max(axis=0) - v.min(axis=0))],
        "triangles": int(len(f)),
    }


def mesh_report(mesh: trimesh.Trimesh) -> dict:
    """Printability facts: watertight, is_volume, bodies, volume_ml, bbox_mm, triangles."""
    return {
        "watertight": bool(mesh.is_watertight),
        "is_volume": bool(mesh.is_volume),
        "bodies": int(mesh.body_count),
        "volume_ml": float(mesh.volume) / 1000.0,
        "bbox_mm": [float(v) for v in mesh.extents],
        "triangles": int(len(mesh.faces)),
    }
