"""The jelly's top as the printer makes it and the finish levels it, for verification.

The silicone copies the printed and finished master, so the jelly a user gets has this top,
not the exported one. Here the exported ``jelly.stl`` is measured on a fixed grid of
``GRID_MM`` (its heights found by casting vertical rays onto the mesh, whatever the mesh's
own resolution), laid in layers as ``printers.layered_heights`` says (each layer the model's
cross-section at its mid-plane, on the planes of the ``print`` block), levelled by the
finish (``printers.finished_heights``), and turned back into a triangle surface on that grid
for the full-transport render of ``mitsuba_render.render_mesh_caustic``.
"""

from __future__ import annotations

import json
from dataclasses import dataclass

import numpy as np

from ..fabrication.printers import finish_taps, finished_heights, layered_heights
from ..geometry.cache import cached_arrays
from ..geometry.mesh import mesh_top
from ..geometry.shapes import Shape
from .backend import init_mitsuba

GRID_MM = 0.1
_GRID_MODULES = ("render.printed", "geometry.mesh", "geometry.shapes", "fabrication.printers",
                 "geometry.sizes")


@dataclass
class PrintedTop:
    """The top on the grid: coordinates and heights, each (ny, nx), mm."""

    x: np.ndarray
    y: np.ndarray
    designed: np.ndarray | None  # None when measured through the grid model
    raw: np.ndarray
    finished: np.ndarray
    tris: np.ndarray  # (m, 3) triangles of the grid (flattened index), normals up
    spacing_mm: tuple[float, float]  # (dy, dx)


class MeshHeights:
    """Heights of a mesh's top seen from above: the first hit of a ray cast straight down.
    ``scene``: a Mitsuba scene of that very mesh, if one is built already (its BVH is then
    not built again)."""

    def __init__(self, vertices: np.ndarray, faces: np.ndarray, scene: object = None):
        from .mitsuba_render import _make_mesh

        self.mi = mi = init_mitsuba()
        v = np.asarray(vertices, np.float64)
        if scene is None:
            bsdf = mi.load_dict({"type": "diffuse"})
            scene = mi.load_dict({"type": "scene",
                                  "m": _make_mesh(mi, "m", v, np.asarray(faces), bsdf)})
        self.scene = scene
        self.z_top = float(v[:, 2].max()) + 1.0

    def _cast(self, xf: np.ndarray, yf: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        mi = self.mi
        out, hit = np.zeros(xf.size), np.zeros(xf.size, bool)
        for i in range(0, xf.size, 1 << 22):
            n = min(1 << 22, xf.size - i)
            o = mi.Point3f(mi.Float(xf[i:i + n].astype(np.float32)),
                           mi.Float(yf[i:i + n].astype(np.float32)),
                           mi.Float(np.full(n, self.z_top, np.float32)))
            si = self.scene.ray_intersect(mi.Ray3f(o, mi.Vector3f(0.0, 0.0, -1.0)))
            # the top faces up: a first hit on a face looking down (the base) slipped through
            hit[i:i + n] = np.asarray(si.is_valid(), bool) & (np.asarray(si.n.z) > 0)
            out[i:i + n] = np.where(hit[i:i + n], self.z_top - np.asarray(si.t, np.float64), 0)
        return out, hit

    def __call__(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        """z of the top over (x, y) (any shape); 0 where a ray misses (off the footprint).

        A ray exactly through a mesh vertex or edge can slip between the triangles (and meet
        the base): those few are cast again a micrometre aside (a missed point inside the
        footprint would be a needle-deep hole in the printed surface)."""
        xf, yf = np.ravel(x).astype(np.float64), np.ravel(y).astype(np.float64)
        out, hit = self._cast(xf, yf)
        for dx, dy in ((1e-3, 7e-4), (-8e-4, 1.1e-3), (6e-4, -1.3e-3)):
            miss = np.flatnonzero(~hit)
            if miss.size == 0:
                break
            z, h = self._cast(xf[miss] + dx, yf[miss] + dy)
            out[miss[h]], hit[miss[h]] = z[h], True
        return out.reshape(np.shape(x))


def top_grid(shape: Shape, grid_mm: float = GRID_MM):
    """The fixed grid the printed top is measured on: (x, y) each (ny, nx), its triangles
    (flattened index, normals up) and spacing (dy, dx), mm (``mitsuba_render._top_grid`` at
    about ``grid_mm``; the hemisphere's points beyond the disk moved onto its rim)."""
    from .mitsuba_render import _top_grid

    x, y, tris, ny, nx = _top_grid(shape, _grid_res(shape, grid_mm))
    hx, hy = shape.half_extents
    return x.reshape(ny, nx), y.reshape(ny, nx), tris, (2 * hy / (ny - 1), 2 * hx / (nx - 1))


def _grid_res(shape: Shape, grid_mm: float) -> int:
    """Vertices along the long side of the grid of about ``grid_mm``."""
    if not grid_mm > 0:
        raise ValueError("the grid spacing must be positive")
    return int(round(max(shape.width_mm, shape.depth_mm) / grid_mm)) + 1


def grid_cells(shape: Shape, grid_mm: float = GRID_MM) -> int:
    """The number of cells of ``top_grid``."""
    ny, nx = shape.grid_shape(_grid_res(shape, grid_mm))
    return (ny - 1) * (nx - 1)


def onto_top(shape: Shape, px: np.ndarray, py: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Points moved a hair inside the footprint (clamped to it), where a vertical ray still
    meets the top (not a wall or the rim)."""
    hx, hy = shape.half_extents
    shrink = 1.0 - 1e-6
    px = np.clip(px, -hx * shrink, hx * shrink)
    py = np.clip(py, -hy * shrink, hy * shrink)
    if shape.kind == "hemisphere":
        rho = np.hypot(px, py)
        s = np.minimum(1.0, hx * shrink / np.maximum(rho, 1e-300))
        px, py = px * s, py * s
    return px, py


def on_rim(shape: Shape, x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """Grid points on a curved top's rim, where the solid meets the plate: their height stays
    as designed (no layer or finish moves the rim). None for flat tops."""
    if shape.flat_top:
        return np.zeros(np.shape(x), bool)
    hx, hy = shape.half_extents
    return shape.boundary_distance(x, y) <= 1e-9 * max(hx, hy)


def printed_top(vertices: np.ndarray, faces: np.ndarray, shape: Shape, print_block: dict,
                grid_mm: float = GRID_MM) -> PrintedTop:
    """The exported top on a ``grid_mm`` grid, as designed, printed raw and finished.

    ``print_block`` is ``PrinterProfile.print_block(shape)``: layer_mm, layer_axis,
    layer_origin_mm and finish.sigma_mm.
    """
    x, y, tris, spacing = top_grid(shape, grid_mm)
    heights = MeshHeights(vertices, faces)

    def sample_z(px: np.ndarray, py: np.ndarray) -> np.ndarray:
        return heights(*onto_top(shape, px, py))

    z = sample_z(x, y)
    raw = layered_heights(z, x, y, sample_z, print_block["layer_axis"],
                          float(print_block["layer_mm"]), float(print_block["layer_origin_mm"]))
    fin = finished_heights(raw, spacing, float(print_block["finish"]["sigma_mm"]))
    rim = on_rim(shape, x, y)
    raw, fin = np.where(rim, z, raw), np.where(rim, z, fin)
    return PrintedTop(x, y, z, raw, fin, tris, spacing)


def top_surface(top: PrintedTop, z: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(vertices, faces) of the grid surface at heights ``z`` with its vertical walls down to
    the plate (box sides, the half-cylinder's end caps): what the light meets, for
    ``render_mesh_caustic`` (light leaving it downwards lands on the plate)."""
    from .mitsuba_render import _walls

    ny, nx = z.shape
    v = np.stack([top.x.ravel(), top.y.ravel(), np.asarray(z, float).ravel()], 1)
    eps = 1e-6 * float(np.abs(v).max())
    wall_v, wall_f = _walls(v, ny, nx, eps)
    return (np.concatenate([v, wall_v]),
            np.concatenate([top.tris, np.asarray(wall_f, np.int64) + len(v)]))


def locate(xy: np.ndarray, tris: np.ndarray, px: np.ndarray, py: np.ndarray
           ) -> tuple[np.ndarray, np.ndarray]:
    """The triangle of a planar triangulation (vertices ``xy`` (n, 2), ``tris`` (m, 3)) under
    each point (px, py) (flattened), as its corners (k, 3) and barycentric weights (k, 3),
    found by casting a vertical ray onto the triangulation laid flat (Mitsuba's BVH). A ray
    exactly through a vertex or an edge that slips between triangles is cast again a
    micrometre aside (and takes the weights there, as ``MeshHeights`` takes the height
    there). A point outside the triangulation (between a curved rim's chords and
    the rim itself) gets weights 0: height 0, as the first hit ``MeshHeights`` misses there.
    """
    mi = init_mitsuba()
    from .mitsuba_render import _make_mesh

    flat = np.column_stack([xy, np.zeros(len(xy))])
    scene = mi.load_dict({"type": "scene", "m": _make_mesh(
        mi, "m", flat, tris, mi.load_dict({"type": "diffuse"}))})
    px, py = np.ravel(px).astype(np.float64), np.ravel(py).astype(np.float64)
    prim = np.full(px.size, -1, np.int64)
    at_x, at_y = px.copy(), py.copy()  # where each point's ray met the triangulation
    for dx, dy in ((0.0, 0.0), (1e-3, 7e-4), (-8e-4, 1.1e-3), (6e-4, -1.3e-3)):
        todo = np.flatnonzero(prim < 0)
        if todo.size == 0:
            break
        o = mi.Point3f(mi.Float((px[todo] + dx).astype(np.float32)),
                       mi.Float((py[todo] + dy).astype(np.float32)), 1.0)
        pi = scene.ray_intersect_preliminary(mi.Ray3f(o, mi.Vector3f(0.0, 0.0, -1.0)))
        ok = np.asarray(pi.is_valid(), bool)
        prim[todo[ok]] = np.asarray(pi.prim_index, np.int64)[ok]
        at_x[todo[ok]] += dx
        at_y[todo[ok]] += dy
    px, py = at_x, at_y
    out = prim < 0
    corners = tris[np.maximum(prim, 0)].astype(np.int64)
    # the weights in float64 from the triangle itself (the cast only picks the triangle)
    a, b, c = (xy[corners[:, k]] for k in range(3))
    det = (b[:, 0] - a[:, 0]) * (c[:, 1] - a[:, 1]) - (b[:, 1] - a[:, 1]) * (c[:, 0] - a[:, 0])
    w1 = ((px - a[:, 0]) * (c[:, 1] - a[:, 1]) - (py - a[:, 1]) * (c[:, 0] - a[:, 0])) / det
    w2 = ((b[:, 0] - a[:, 0]) * (py - a[:, 1]) - (b[:, 1] - a[:, 1]) * (px - a[:, 0])) / det
    w = np.clip(np.column_stack([1.0 - w1 - w2, w1, w2]), 0.0, 1.0)
    w = w / w.sum(1, keepdims=True)
    w[out] = 0.0
    return corners, w


@dataclass
class PrintedGrid:
    """The top as printed and finished on the fixed grid (``printed_top``'s), as a linear
    map of the heights of the exported mesh's top vertices (``mesh.mesh_top``):

    ``raw[i] = sum_k weights[i, k] * z_vertex[corners[i, k]]`` (the mesh's flat facets met
    at grid point i's layer point), the finish (``printers.finished_heights``), then rim
    points held at the mesh's height at the point itself (``rim_corners``, ``rim_weights``).
    ``heights`` applies it in numpy; ``facetrender.PrintedGridRenderer`` on the device."""

    x: np.ndarray  # (ny, nx)
    y: np.ndarray
    tris: np.ndarray  # (m, 3) the grid's triangles, normals up
    spacing_mm: tuple[float, float]
    corners: np.ndarray  # (ny * nx, 3)
    weights: np.ndarray
    sigma_mm: float  # the finish's levelling width
    rim: np.ndarray  # (ny * nx,) bool
    rim_corners: np.ndarray
    rim_weights: np.ndarray

    @property
    def taps(self) -> list[np.ndarray]:
        """The finish's taps along y, then x (none without a finish)."""
        if self.sigma_mm <= 0:
            return []
        return [finish_taps(self.sigma_mm / d) for d in self.spacing_mm]

    def heights(self, z_vertex: np.ndarray, finish: bool = True) -> np.ndarray:
        """The printed and finished heights (ny, nx) for top-vertex heights ``z_vertex``
        (printed raw with ``finish=False``)."""
        zv = np.asarray(z_vertex, np.float64)
        z = (self.weights * zv[self.corners]).sum(1).reshape(self.x.shape)
        if finish:
            z = finished_heights(z, self.spacing_mm, self.sigma_mm)
        at = (self.rim_weights * zv[self.rim_corners]).sum(1).reshape(self.x.shape)
        return np.where(self.rim.reshape(self.x.shape), at, z)


_GRIDS: dict[tuple, PrintedGrid] = {}


def printed_grid(shape: Shape, mesh_res: int, print_block: dict,
                 grid_mm: float = GRID_MM) -> PrintedGrid:
    """``PrintedGrid`` of the exported mesh at ``mesh_res`` for a profile whose layers stand
    (axis x or y; upright layers are not linear in the heights). The last one built is kept
    (its arrays read-only): the design's optimiser and its verification share it."""
    key = (shape, int(mesh_res), json.dumps(print_block, sort_keys=True), float(grid_mm))
    if key not in _GRIDS:
        grid = _build_printed_grid(shape, mesh_res, print_block, grid_mm)
        for a in vars(grid).values():
            if isinstance(a, np.ndarray):
                a.flags.writeable = False
        _GRIDS.clear()
        _GRIDS[key] = grid
    return _GRIDS[key]


def _build_printed_grid(shape: Shape, mesh_res: int, print_block: dict,
                        grid_mm: float) -> PrintedGrid:
    from ..fabrication.printers import layer_points

    axis, L = print_block["layer_axis"], float(print_block["layer_mm"])
    if L > 0 and axis == "z":
        raise ValueError("upright layers are not a linear map of the heights")
    x, y, tris, spacing = top_grid(shape, grid_mm)
    qx, qy = (layer_points(x, y, axis, L, float(print_block["layer_origin_mm"])) if L > 0
              else (x, y))
    rim = on_rim(shape, x, y).ravel()

    def cast() -> dict[str, np.ndarray]:  # one for the layer points and the rim points
        px, py = onto_top(shape, np.concatenate([np.ravel(qx), x.ravel()[rim]]),
                          np.concatenate([np.ravel(qy), y.ravel()[rim]]))
        c, w = locate(*mesh_top(shape, mesh_res), px, py)
        return {"corners": c.astype(np.int32), "weights": w}

    # the cast is most of the build and the same for every design of this shape, mesh and
    # profile: kept on disk (``cache``), as a work horse is a new process for every job
    found = cached_arrays("printed-grid", (shape, int(mesh_res), json.dumps(
        print_block, sort_keys=True), float(grid_mm)), _GRID_MODULES, cast)
    corners, weights = found["corners"].astype(np.int64), found["weights"]
    n = x.size
    rc, rw = corners[:n].copy(), weights[:n].copy()
    rc[rim], rw[rim] = corners[n:], weights[n:]
    return PrintedGrid(x, y, tris, spacing, corners[:n], weights[:n],
                       float(print_block["finish"]["sigma_mm"]), rim, rc, rw)


def top_vertex_heights(vertices: np.ndarray, shape: Shape, mesh_res: int) -> np.ndarray | None:
    """The heights of ``mesh.mesh_top``'s vertices read off an exported jelly's vertices
    (n, 3) mm (``jelly.stl`` as read back, float32): at each top vertex's (x, y) the highest
    vertex there (a box's base corners lie under its top's rim). None when some top vertex
    has no vertex at its (x, y): not a jelly exported at ``mesh_res``."""
    xy, _ = mesh_top(shape, mesh_res)

    def keys(x: np.ndarray, y: np.ndarray) -> np.ndarray:
        # float32 bit patterns, as the STL stores the coordinates (+ 0.0 folds -0.0 into 0.0)
        bx = (x.astype(np.float32) + np.float32(0.0)).view(np.uint32).astype(np.uint64)
        by = (y.astype(np.float32) + np.float32(0.0)).view(np.uint32).astype(np.uint64)
        return (bx << np.uint64(32)) | by

    v = np.asarray(vertices, np.float64)
    k = keys(v[:, 0], v[:, 1])
    order = np.lexsort((v[:, 2], k))  # by key, then z: the last of each key is the highest
    k, z = k[order], v[order, 2]
    last = np.r_[k[1:] != k[:-1], True]
    k, z = k[last], z[last]
    want = keys(xy[:, 0], xy[:, 1])
    at = np.searchsorted(k, want)
    at = np.minimum(at, len(k) - 1)
    if not np.array_equal(k[at], want):
        return None
    return z[at]
