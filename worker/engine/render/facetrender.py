"""The fast renderer over the exported mesh's own flat facets.

``FastRenderer`` lights the smooth Catmull-Rom surface of the heightmap. What is printed is
``jelly.stl``: the same surface sampled at ``mesh_res`` and cut into flat triangles, and a flat
facet bends all of its light one way. Where the heightmap holds detail near its own grid
scale, the facets' light lands in a speckle that the smooth surface does not have (measured
on the photograph, standard preset: correlation 0.88 for the smooth surface, 0.68 for its
512 mesh, 0.77 at 1024 and 0.80 at 1536).

``FacetRenderer`` renders the top triangles of ``build_jelly_mesh(shape, h, mesh_res)``
exactly: its vertices are ``S + fade * CR(h) * e_z`` at the mesh's own vertex positions
(``CR`` the Catmull-Rom interpolation of ``shapes.sample_heightmap``, linear in ``h``), and
each facet is sampled at stratified barycentric points, carrying the flux of its own flat
normal. The transport (Snell, Fresnel, side walls, the tent splat) is ``FastRenderer``'s.
The optimiser's last level uses it, so the picture it fits is the printed mesh's picture.
"""

from __future__ import annotations

import functools

import numpy as np

from ..geometry.mesh import mesh_top
from ..geometry.shapes import Shape, catmull_rom_stencil
from .fastrender import INTENSITY_W_PER_SR, FastRenderer, apply_taps, grid_taps, top_geometry
from .printed import printed_grid


class FacetRenderer(FastRenderer):
    """Differentiable caustic of the flat-faceted top of the exported mesh at ``mesh_res``.

    Takes the same heightmaps as ``FastRenderer`` (any grid size) and about ``spp * H * W``
    samples spread over the facets in proportion to their area seen from above, with fresh
    barycentric jitter on the device at every call (as ``FastRenderer``'s samples).
    """

    def __init__(self, shape: Shape, light_height_mm: float, ior: float,
                 extent_mm: tuple[float, float], image_hw: tuple[int, int], spp: int,
                 mesh_res: int, seed: int = 0, jitter: bool = True, n_sets: int = 4,
                 print_block: dict | None = None):
        mesh_xy, mesh_tris = mesh_top(shape, mesh_res)
        gm = top_geometry(shape, mesh_xy[:, 0], mesh_xy[:, 1])
        self._mesh_xy, self._mesh_S0, self._mesh_fade = mesh_xy, gm["S"], gm["fade"]
        xy, tris = self._facets(mesh_xy, mesh_tris)
        self._xy, self._tris = xy, tris
        self._S0 = gm["S"] if xy is mesh_xy else top_geometry(shape, xy[:, 0], xy[:, 1])["S"]
        self._stencils: dict[tuple[int, int], tuple] = {}
        super().__init__(shape, light_height_mm, ior, extent_mm, image_hw, spp,
                         seed=seed, jitter=jitter, n_sets=n_sets, print_block=print_block)
        V = self.mi.Vector3f
        S = self._mesh_S0
        self._S = V(S[:, 0], S[:, 1], S[:, 2])  # the mesh's undisplaced top vertices
        self.dr.eval(self._S)

    def _facets(self, mesh_xy: np.ndarray, mesh_tris: np.ndarray
                ) -> tuple[np.ndarray, np.ndarray]:
        """(xy, triangles) of the flat facets that are lit: the mesh's own top."""
        return mesh_xy, mesh_tris

    @functools.cached_property
    def _strata(self):
        """Per sample (built once): its triangle, its stratum j of the triangle's k samples;
        on the host (numpy) and on the device (corners, j, k, the triangle's index)."""
        mi, dr = self.mi, self.dr
        H, W = self.rays_hw
        hx, hy = self.shape.half_extents
        # as many samples per unit of projected area as the smooth renderer's sub-grid
        density = max(4, self.spp * H * W) / (4.0 * hx * hy)
        a, b, c = (self._xy[self._tris[:, k]] for k in range(3))
        area = 0.5 * np.abs((b[:, 0] - a[:, 0]) * (c[:, 1] - a[:, 1])
                            - (b[:, 1] - a[:, 1]) * (c[:, 0] - a[:, 0]))
        per_tri = np.maximum(1, np.round(area * density)).astype(np.int64)
        tri = np.repeat(np.arange(len(per_tri)), per_tri)
        j = np.arange(tri.size) - (np.cumsum(per_tri) - per_tri)[tri]
        kk = per_tri[tri]
        dev = (tuple(mi.UInt32(self._tris[tri, c]) for c in range(3)),
               mi.Float(j.astype(np.float32)), mi.Float(kk.astype(np.float32)),
               mi.UInt32(tri.astype(np.uint32)))
        dr.eval(*dev[0], *dev[1:])
        return tri, j, kk, dev

    @staticmethod
    def _barycentric(j, kk, r_sample, r_tri, floor=np.floor):
        """Sample j of k in its triangle: at (j + r) / k along one coordinate and a
        low-discrepancy (golden ratio) second one from the triangle's r, folded into the
        triangle (uniform over it). numpy or Dr.Jit."""
        u1 = (j + r_sample) / kk
        u2 = r_tri + j * 0.6180339887498949
        u2 = u2 - floor(u2)
        s = u1 ** 0.5
        return s * (1.0 - u2), s * u2

    def _incident_estimate(self) -> tuple[int, float]:
        """(samples, flux in W) striking the undisplaced facets, from the samples of seed's
        first jitter, in float64 numpy."""
        tri, j, kk, _ = self._strata
        rng = np.random.default_rng(self._seed)
        if self._jitter:
            b1, b2 = self._barycentric(j, kk, rng.random(tri.size),
                                       rng.random(len(self._tris))[tri])
        else:
            b1, b2 = self._barycentric(j, kk, 0.5, np.full(tri.size, 0.5))
        v, t = self._S0, self._tris
        p0, p1, p2 = v[t[tri, 0]], v[t[tri, 1]], v[t[tri, 2]]
        P = p0 + b1[:, None] * (p1 - p0) + b2[:, None] * (p2 - p0)
        N = 0.5 * np.cross(p1 - p0, p2 - p0)
        D = P - np.array([0.0, 0.0, self.light_height_mm])
        cosN = np.maximum(-np.einsum("ij,ij->i", D, N), 0.0)
        return int(tri.size), float(np.sum(INTENSITY_W_PER_SR * cosN / kk
                                           / np.linalg.norm(D, axis=1) ** 3))

    def _stencil(self, ny: int, nx: int):
        """Per mesh top vertex: the 16 heightmap indices and Catmull-Rom weights (times
        fade)."""
        key = (ny, nx)
        if key not in self._stencils:
            mi, dr = self.mi, self.dr
            index, weight = catmull_rom_stencil(self.shape, (ny, nx), self._mesh_xy[:, 0],
                                                self._mesh_xy[:, 1])
            idx = [mi.UInt32(i.astype(np.uint32)) for i in index]
            wgt = [mi.Float(w * self._mesh_fade) for w in weight]
            dr.eval(*idx, *wgt)
            self._stencils[key] = (idx, wgt)
        return self._stencils[key]

    def _mesh_vertices(self, h):
        """The exported mesh's top vertices for heights ``h`` (a tensor): its undisplaced
        vertices raised by fade times the Catmull-Rom surface (differentiable)."""
        mi, dr = self.mi, self.dr
        ny, nx = h.shape
        idx, wgt = self._stencil(ny, nx)
        disp = 0.0
        for i, w in zip(idx, wgt):
            disp = disp + w * dr.gather(mi.Float, h.array, i)
        return mi.Vector3f(self._S.x, self._S.y, self._S.z + disp)  # displaced vertically

    def _vertices(self, h):
        """The lit facets' vertices for heights ``h``: the mesh's own."""
        return self._mesh_vertices(h)

    def render(self, h, sample_set: int | None = None, key=None):
        """(H, W) flux (W) landing in each extent pixel for heights ``h`` ((ny, nx) mm)
        (``sample_set`` and ``key``: ``FastRenderer.render``'s)."""
        mi, dr = self.mi, self.dr
        h, key = self._inputs(h, sample_set, key)
        _, _, _, (corners, j, kk, tri) = self._strata
        if self._jitter:
            r_sample = mi.sample_tea_float32(dr.arange(mi.UInt32, dr.width(j)), key, 4)
            r_tri = mi.sample_tea_float32(tri, key + 1, 4)
        else:
            r_sample = r_tri = mi.Float(0.5)
        b1, b2 = self._barycentric(j, kk, r_sample, r_tri, floor=dr.floor)
        V = self._vertices(h)
        t0, t1, t2 = corners
        p0 = dr.gather(mi.Vector3f, V, t0)
        e1 = dr.gather(mi.Vector3f, V, t1) - p0
        e2 = dr.gather(mi.Vector3f, V, t2) - p0
        P = p0 + b1 * e1 + b2 * e2
        return self._transport(P, 0.5 * dr.cross(e1, e2), 1.0 / kk, key)


@functools.cache
def _finish_op(dr):
    """The finish's blur as a custom differentiable op whose derivative is the same blur
    (the Gaussian is symmetric), gathered rather than scattered: the plain gathers' adjoint,
    atomic scatter-adds, cost 0.1 s of a 0.24 s iteration on the hemisphere's 1041^2 grid.
    It is the exact adjoint away from the grid's outer four rows and columns, where the
    clamped border folds the taps back (off the footprint, or where fade holds the top)."""

    class FinishBlur(dr.CustomOp):
        def eval(self, z, taps):
            self.taps = taps
            return apply_taps(dr, z, taps)

        def forward(self):
            self.set_grad_out(apply_taps(dr, self.grad_in("z"), self.taps))

        def backward(self):
            self.set_grad_in("z", apply_taps(dr, self.grad_out(), self.taps))

        def name(self):
            return "FinishBlur"

    return FinishBlur


class PrintedGridRenderer(FacetRenderer):
    """Differentiable caustic of the exported mesh's top as printed in standing layers and
    levelled by the finish, exactly as the verification measures it (``printed.printed_top``):
    the mesh's facets met on the fixed 0.1 mm grid at each point's layer mid-plane, the
    finish's Gaussian over the grid, the rim held, and that grid's own flat facets lit.

    The whole chain is linear in the heights (``printed.PrintedGrid``), so it runs on the
    device as gathers. The smooth surface with the finish put on the heightmap (or the
    mesh's facets with their creases sharp) is not what the verification sees: on a
    photograph on the hemisphere the optimiser's own picture correlated 0.88 with the
    printed and finished render of its design (this renderer: see the commit).

    The grid's cells are sampled alike, ``per_cell`` samples each (the preset's rays over the
    cells), jittered anew every call: a sample uniform in the cell's parameter square falls
    in one of its two triangles and carries that triangle's area vector, times two (each
    triangle is drawn half the time), so distorted cells on the hemisphere's rim stay
    unbiased. With under half a ray a cell (``per_cell`` under 1) each sample draws one cell
    of its own run of 1 / ``per_cell`` cells and carries their share, so the view traces the
    rays it asks for and no more.
    """

    def __init__(self, shape: Shape, light_height_mm: float, ior: float,
                 extent_mm: tuple[float, float], image_hw: tuple[int, int], spp: int,
                 mesh_res: int, print_block: dict, seed: int = 0, jitter: bool = True,
                 n_sets: int = 4):
        self.grid = printed_grid(shape, mesh_res, print_block)
        super().__init__(shape, light_height_mm, ior, extent_mm, image_hw, spp, mesh_res,
                         seed=seed, jitter=jitter, n_sets=n_sets, print_block=print_block)
        mi, dr = self.mi, self.dr
        g = self.grid
        ny, nx = g.x.shape

        def dev(c: np.ndarray, w: np.ndarray):
            return ([mi.UInt32(c[:, k].astype(np.uint32)) for k in range(3)],
                    [mi.Float(w[:, k].astype(np.float32)) for k in range(3)])

        self._at = dev(g.corners, g.weights)
        self._taps = grid_taps(mi, (ny, nx), [
            (axis, np.arange(len(t)) - len(t) // 2, t) for axis, t in enumerate(g.taps)])
        rim = np.flatnonzero(g.rim)
        self._rim = (mi.UInt32(rim.astype(np.uint32)), *dev(g.rim_corners[rim],
                                                          g.rim_weights[rim])) if rim.size \
            else None
        self._gx = mi.Float(g.x.ravel().astype(np.float32))
        self._gy = mi.Float(g.y.ravel().astype(np.float32))
        q = self._quads
        self._dev_quads = ([mi.UInt32(q[:, k].astype(np.uint32)) for k in range(4)],
                           mi.Float(self._valid[:, 0].astype(np.float32)),
                           mi.Float(self._valid[:, 1].astype(np.float32)))
        dr.eval(self._gx, self._gy, *self._dev_quads[0], *self._dev_quads[1:])

    # the layers and the finish are in the grid's geometry: not put on the heights or the
    # samples again
    def _finish_blur(self, h):
        return h

    def _printed(self, P, N):
        return P, N

    def _facets(self, mesh_xy: np.ndarray, mesh_tris: np.ndarray
                ) -> tuple[np.ndarray, np.ndarray]:
        """The fixed grid's facets (``printed.PrintedGrid``)."""
        g = self.grid
        return np.column_stack([g.x.ravel(), g.y.ravel()]), g.tris.astype(np.uint32)

    @functools.cached_property
    def _cells_and_validity(self) -> tuple[np.ndarray, np.ndarray]:
        """The grid cells (a, b, c, d: rows i, i + 1, columns j, j + 1; triangles a b c and
        a c d, as ``mitsuba_render._top_grid`` cuts them) with a triangle that is lit, and
        whether each of the two is (a triangle wholly on the rim is not)."""
        g = self.grid
        ny, nx = g.x.shape
        vid = np.arange(ny * nx).reshape(ny, nx)
        a, b = vid[:-1, :-1].ravel(), vid[1:, :-1].ravel()
        c, d = vid[1:, 1:].ravel(), vid[:-1, 1:].ravel()
        rim = g.rim
        valid = np.stack([~(rim[a] & rim[b] & rim[c]), ~(rim[a] & rim[c] & rim[d])], 1)
        keep = valid.any(1)
        return np.stack([a, b, c, d], 1)[keep], valid[keep]

    @property
    def _quads(self) -> np.ndarray:
        return self._cells_and_validity[0]

    @property
    def _valid(self) -> np.ndarray:
        return self._cells_and_validity[1]

    @property
    def per_cell(self) -> float:
        """Samples a cell: the rays over the cells rounded to a whole number, at least 1,
        from half a ray a cell; under that their fraction of the cells (see the class)."""
        H, W = self.rays_hw
        per = self.spp * H * W / len(self._quads)
        return float(max(1, round(per))) if per >= 0.5 else per

    @property
    def _samples(self) -> int:
        return max(1, round(len(self._quads) * self.per_cell))

    def _incident_estimate(self) -> tuple[int, float]:
        """(samples, flux in W) striking the undisplaced grid's lit triangles (at their
        centroids), in float64 numpy."""
        v, q = self._S0, self._quads
        flux = 0.0
        for k, (i, j, m) in enumerate(((0, 1, 2), (0, 2, 3))):
            p0, p1, p2 = v[q[:, i]], v[q[:, j]], v[q[:, m]]
            N = 0.5 * np.cross(p1 - p0, p2 - p0)
            D = (p0 + p1 + p2) / 3.0 - np.array([0.0, 0.0, self.light_height_mm])
            cosN = np.maximum(-np.einsum("ij,ij->i", D, N), 0.0)
            flux += float(np.sum(self._valid[:, k] * INTENSITY_W_PER_SR * cosN
                                 / np.linalg.norm(D, axis=1) ** 3))
        return self._samples, flux

    def _vertices(self, h):
        """The grid's vertices: the mesh met at the layer points, finished, the rim held."""
        mi, dr = self.mi, self.dr
        zv = self._mesh_vertices(h).z

        def meet(at):
            corners, weights = at
            return sum(w * dr.gather(mi.Float, zv, c) for c, w in zip(corners, weights))

        z = meet(self._at)
        if self._taps:
            z = dr.custom(_finish_op(dr), z, self._taps)
        if self._rim is not None:
            rim, corners, weights = self._rim
            dr.scatter(z, meet((corners, weights)), rim)
        return mi.Vector3f(self._gx, self._gy, z)

    def render(self, h, sample_set: int | None = None, key=None):
        """(H, W) flux (W) landing in each extent pixel for heights ``h`` ((ny, nx) mm)
        (``sample_set`` and ``key``: ``FastRenderer.render``'s)."""
        mi, dr = self.mi, self.dr
        h, key = self._inputs(h, sample_set, key)
        (qa, qb, qc, qd), valid_abc, valid_acd = self._dev_quads
        n_cells, n = len(self._quads), self._samples
        idx = dr.arange(mi.UInt32, n)
        if self._jitter:
            u = mi.sample_tea_float32(idx, key, 4)
            t = mi.sample_tea_float32(idx, key + 1, 4)
        else:
            u = t = mi.Float(0.5)
        if n >= n_cells:
            whole = n // n_cells
            cell = idx // whole
            s = (mi.Float(idx - cell * whole) + u) * (1.0 / whole)  # stratified along columns
        else:  # one cell of the sample's own run of n_cells / n
            pick = mi.sample_tea_float32(idx, key + 2, 4) if self._jitter else mi.Float(0.5)
            at = (mi.Float64(idx) + mi.Float64(pick)) * (n_cells / n)  # exact past 2^24
            cell = dr.minimum(mi.UInt32(at), n_cells - 1)
            s = u
        per = n / n_cells
        V = self._vertices(h)
        a = dr.gather(mi.Vector3f, V, dr.gather(mi.UInt32, qa, cell))
        b = dr.gather(mi.Vector3f, V, dr.gather(mi.UInt32, qb, cell))
        c = dr.gather(mi.Vector3f, V, dr.gather(mi.UInt32, qc, cell))
        d = dr.gather(mi.Vector3f, V, dr.gather(mi.UInt32, qd, cell))
        in_abc = t >= s  # a + t (b - a) + s (c - b), else a + s (d - a) + t (c - d)
        P = dr.select(in_abc, a + t * (b - a) + s * (c - b), a + s * (d - a) + t * (c - d))
        N = dr.select(in_abc, 0.5 * dr.cross(b - a, c - a), 0.5 * dr.cross(c - a, d - a))
        weight = 2.0 * dr.select(in_abc, dr.gather(mi.Float, valid_abc, cell),
                                 dr.gather(mi.Float, valid_acd, cell)) / per
        return self._transport(P, N, weight, key)
