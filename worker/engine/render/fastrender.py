"""A fast differentiable caustic renderer (one refraction, no BVH) written as a Dr.Jit kernel.

Transport: an isotropic point light of 1 W/sr at L = (0, 0, light_height_mm) (or, with
``lamp_diameter_mm``, each sample's own point of a horizontal disk lamp there) lights the
jelly's displaced top ``P = S + fade * h * e_z`` (see ``shapes``). Each sample of the footprint
carries the flux ``I * max(0, -(P - L) . N) / |P - L|^3 * dx dy`` with ``N = P_x x P_y``
(the incident irradiance times the surface's area element), times the unpolarized Fresnel
transmittance; it refracts once (exact vector Snell; total internal reflection cannot happen
entering a denser medium and would be dropped) and travels straight to the plate z = 0, where
a bilinear (tent) splat deposits it into the extent image. A ray that would land beyond a
vertical side wall (box shapes, the half-cylinder's end caps) meets the wall at grazing
incidence and is totally reflected: its landing point is folded back about the wall. On the
hemisphere a ray that leaves the dome's sphere above the plate meets its flank from inside,
as steeply, and is reflected there too (``_flank_fold``). The relief can still send a ray
into a bump of the top from inside, or its reflected part into the top again from outside;
those paths are not followed.

The heightmap is interpolated with Catmull-Rom splines (C1, and interpolating, so the surface
goes through the grid values that the exported mesh uses). The samples are jittered anew on
the device at every call, one in each cell of a sub-grid of the footprint, with the top's
geometry computed there (``_top_terms``); only the spline's neighbour indices are
precomputed, once per heightmap size.
"""

from __future__ import annotations

import functools
import math
import sys

import numpy as np

from ..fabrication.printers import TAU_MIN, harmonics_needed
from ..geometry.shapes import Shape
from .backend import init_mitsuba

INTENSITY_W_PER_SR = 1.0


def _catmull_rom(t):
    """Catmull-Rom weights and their derivatives for fractional position t (Dr.Jit or numpy)."""
    t2 = t * t
    t3 = t2 * t
    w = (0.5 * (-t3 + 2.0 * t2 - t), 0.5 * (3.0 * t3 - 5.0 * t2 + 2.0),
         0.5 * (-3.0 * t3 + 4.0 * t2 + t), 0.5 * (t3 - t2))
    d = (0.5 * (-3.0 * t2 + 4.0 * t - 1.0), 0.5 * (9.0 * t2 - 10.0 * t),
         0.5 * (-9.0 * t2 + 8.0 * t + 1.0), 0.5 * (3.0 * t2 - 2.0 * t))
    return w, d


class _NumpyOps:
    sqrt, minimum, maximum, clip, abs, sign = (np.sqrt, np.minimum, np.maximum, np.clip,
                                               np.abs, np.sign)
    select = staticmethod(np.where)


def _dr_ops(dr):
    class _DrOps:
        sqrt, minimum, maximum, clip, abs, sign, select = (
            dr.sqrt, dr.minimum, dr.maximum, dr.clip, dr.abs, dr.sign, dr.select)
    return _DrOps


def _top_terms(shape: Shape, x, y, ops=_NumpyOps):
    """z0, its slopes z0_x, z0_y, fade, its derivatives and the distance to the footprint's
    boundary (negative outside) at (x, y): the undisplaced top (``Shape.top``), its
    displacement weight (``Shape.fade``) and ``Shape.boundary_distance``, written once for numpy
    (``ops`` = _NumpyOps) and for Dr.Jit arrays (``_dr_ops``), so that the renderer can place
    fresh samples on the device every call. The slope of a curved top is clamped near the rim
    (where it is infinite); the light grazes or misses those points, so their flux is zero
    either way."""
    zeros = x * 0.0
    r = shape.radius_mm
    hx, hy = shape.half_extents
    if shape.flat_top:
        z0, zx, zy = zeros + shape.height_mm, zeros, zeros
    elif shape.kind == "hemisphere":
        z0 = ops.sqrt(r * r - ops.minimum(x * x + y * y, r * r))
        zc = ops.maximum(z0, 1e-4 * r)
        zx, zy = -x / zc, -y / zc
    else:  # half_cylinder, axis along x
        yc = ops.clip(y, -r, r)
        z0 = ops.sqrt(r * r - yc * yc)
        zx, zy = zeros, -yc / ops.maximum(z0, 1e-4 * r)
    # fade = smoothstep(bd / m) of the distance bd to the boundary, and its gradient
    m = shape.fade_margin_mm
    if shape.kind == "hemisphere":
        rho = ops.sqrt(x * x + y * y)
        bd = hx - rho
        rho = ops.maximum(rho, 1e-12)
        bdx, bdy = -x / rho, -y / rho
    else:
        dx_, dy_ = hx - ops.abs(x), hy - ops.abs(y)
        bd = ops.minimum(dx_, dy_)
        use_x = dx_ <= dy_
        bdx = ops.select(use_x, -ops.sign(x), 0.0)
        bdy = ops.select(use_x, 0.0, -ops.sign(y))
    t = bd / m
    tc = ops.clip(t, 0.0, 1.0)
    fade = tc * tc * (3.0 - 2.0 * tc)
    dfade = ops.select((t > 0) & (t < 1), 6.0 * t * (1.0 - t) / m, 0.0)
    return z0, zx, zy, fade, dfade * bdx, dfade * bdy, bd


def top_geometry(shape: Shape, x: np.ndarray, y: np.ndarray) -> dict[str, np.ndarray]:
    """S, the displacement direction n, their x/y derivatives, fade and its derivatives at
    (x, y) (float64 numpy).

    Keys: S, Sx, Sy, n, nx, ny (each (..., 3)), fade, fade_x, fade_y (each (...)). The
    displacement is vertical (``shapes``), so n = e_z and nx = ny = 0 for every shape.
    See ``_top_terms``.
    """
    x, y = np.asarray(x, float), np.asarray(y, float)
    z0, zx, zy, fade, fade_x, fade_y, _ = _top_terms(shape, x, y)
    zeros = np.zeros_like(x)
    ones = np.ones_like(x)
    S = np.stack([x, y, z0], -1)
    Sx = np.stack([ones, zeros, zx], -1)
    Sy = np.stack([zeros, ones, zy], -1)
    n = np.zeros_like(S)
    n[..., 2] = 1.0
    return dict(S=S, Sx=Sx, Sy=Sy, n=n, nx=np.zeros_like(S), ny=np.zeros_like(S),
                fade=fade, fade_x=fade_x, fade_y=fade_y)


def finish_kernel(s: float) -> tuple[np.ndarray, np.ndarray]:
    """Offsets and weights of the Gaussian of width ``s`` cells on a heightmap grid, as it
    acts on the surface the grid's samples stand for: the band-limited kernel whose response
    at each grid frequency nu (cycles per cell, |nu| <= 1/2) is the Gaussian's own,
    exp(-2 pi^2 s^2 nu^2). Sampling the Gaussian instead is wrong where it is narrower than a
    cell: at s = 0.38 (the 0.1 mm finish on a 0.26 mm heightmap cell) its taps pass 88 % of
    the finest relief, which the finish levels to 49 %."""
    reach = max(2, math.ceil(3.0 * s) + 1)
    n = np.arange(-reach, reach + 1)
    nu = np.linspace(-0.5, 0.5, 2001)
    response = np.exp(-2.0 * math.pi**2 * s * s * nu * nu)
    w = np.trapezoid(response[None, :] * np.cos(2.0 * math.pi * nu[None, :] * n[:, None]),
                     nu, axis=1)
    return n, w / w.sum()


def grid_taps(mi, grid_hw: tuple[int, int], per_axis) -> list:
    """Device taps of a separable filter on a (ny, nx) grid, clamped at its border: for each
    ``(axis, offsets, weights)`` of ``per_axis`` (axis 0 along rows, 1 along columns) the
    list of (flattened neighbour index, weight), applied in that order by ``apply_taps``."""
    ny, nx = grid_hw
    r, c = np.meshgrid(np.arange(ny), np.arange(nx), indexing="ij")
    out = []
    for axis, offsets, weights in per_axis:
        axis_taps = []
        for k, w in zip(offsets, weights):
            idx = (np.clip(r + k, 0, ny - 1) * nx + c if axis == 0
                   else r * nx + np.clip(c + k, 0, nx - 1))
            axis_taps.append((mi.UInt32(idx.astype(np.uint32).ravel()), float(w)))
        out.append(axis_taps)
    return out


def apply_taps(dr, arr, taps):
    """``arr`` (a flattened grid) filtered by ``grid_taps``' taps: weighted gathers."""
    for axis_taps in taps:
        arr = sum(w * dr.gather(type(arr), arr, idx) for idx, w in axis_taps)
    return arr


def _device_tree(v, depth: int = 0):
    """The Dr.Jit arrays of ``v`` (dicts, lists and tuples walked; tuples become lists, other
    leaves None), or None when it holds none."""
    import drjit as dr

    if dr.is_array_v(v):
        return v
    if depth >= 5:
        return None
    if isinstance(v, dict):
        tree = {k: _device_tree(x, depth + 1) for k, x in v.items()}
        found = tree.values()
    elif isinstance(v, (list, tuple)):
        tree = found = [_device_tree(x, depth + 1) for x in v]
    else:
        return None
    return tree if any(x is not None for x in found) else None


class FastRenderer:
    """Differentiable caustic of the displaced top on the plate z = 0.

    ``spp`` samples per image pixel are spread over the footprint on a regular sub-grid
    (about ``spp * H * W`` samples in the footprint's bounding box; those outside the
    footprint are dropped once), jittered inside their cells from ``seed`` when ``jitter``.
    """

    def __init__(self, shape: Shape, light_height_mm: float, ior: float,
                 extent_mm: tuple[float, float], image_hw: tuple[int, int], spp: int,
                 seed: int = 0, jitter: bool = True, n_sets: int = 4,
                 print_block: dict | None = None):
        mi = init_mitsuba()
        import drjit as dr

        self.mi, self.dr = mi, dr
        self._ArrayXf = sys.modules[type(mi.Float(0)).__module__].ArrayXf
        self.shape = shape
        self.light_height_mm = float(light_height_mm)
        self.ior = float(ior)
        self.extent_mm = (float(extent_mm[0]), float(extent_mm[1]))
        self.image_hw = (int(image_hw[0]), int(image_hw[1]))
        self.spp = int(spp)
        if not self.light_height_mm > shape.height_mm:
            raise ValueError(f"the light ({self.light_height_mm:g} mm) must be above the "
                             f"jelly's top ({shape.height_mm:g} mm)")
        if not self.ior >= 1.0:
            raise ValueError("ior must be >= 1")
        self.print_block = print_block
        self._cache: dict = {}  # per heightmap size: spline neighbours, finish taps
        self._jitter = bool(jitter)
        self.n_sets = max(1, int(n_sets)) if jitter else 1  # sets a held-out loss averages
        self._seed = int(seed)
        self._calls = 0
        self.lamp_diameter_mm = 0.0  # > 0: each sample sees its own point of a disk lamp
        # the image size that sets the number of samples (``spp`` per pixel of it): the
        # picture's, when the image is the plate window around it (``plate.Window``)
        self.rays_hw = self.image_hw
        # True: light landing beyond the image is laid on its border pixels (a plate window,
        # where it costs as light beside the picture does) instead of dropped
        self.hold_in_image = False
        # True: the hemisphere's refracted rays that meet its flank from inside are
        # reflected there (``_flank_fold``), as the exported mesh's light is
        self.flank_fold = True

    def _incident_estimate(self) -> tuple[int, float]:
        """(samples, flux in W) striking the undisplaced top: the first jittered set of the
        sub-grid (``_cells``), in float64 numpy."""
        hx, hy = self.shape.half_extents
        nsx, nsy, dx, dy = self._subgrid()
        jj, ii = np.meshgrid(np.arange(nsx), np.arange(nsy))
        rng = np.random.default_rng(self._seed)
        u, v = (rng.random(jj.shape), rng.random(jj.shape)) if self._jitter else (0.5, 0.5)
        x = (-hx + (jj + u) * dx).ravel()
        y = (hy - (ii + v) * dy).ravel()
        keep = self.shape.contains(x, y)
        g = top_geometry(self.shape, x[keep], y[keep])
        D = g["S"] - np.array([0.0, 0.0, self.light_height_mm])
        cosN = np.maximum(-np.einsum("...k,...k", D, np.cross(g["Sx"], g["Sy"])), 0.0)
        dist = np.linalg.norm(D, axis=-1)
        return int(keep.sum()), float(np.sum(INTENSITY_W_PER_SR * cosN / dist**3) * dx * dy)

    # ------------------------------------------------------------------------------------
    @functools.cached_property
    def _incident(self) -> tuple[int, float]:
        # on first use only: a design never asks, and on the last level's 1.6 M facets the
        # estimate is 0.4 s of numpy
        return self._incident_estimate()

    @property
    def n_samples(self) -> int:
        """The samples of a render that fall on the top (``_incident_estimate``)."""
        return self._incident[0]

    def incident_flux(self) -> float:
        """Flux (W) from the light striking the jelly's top (the undisplaced one; the
        displacement fades to zero at the rim, so the subtended solid angle is unchanged)."""
        return self._incident[1]

    def _subgrid(self) -> tuple[int, int, float, float]:
        """(columns, rows, dx, dy) of the sub-grid of about ``spp * H * W`` sample cells over
        the footprint's bounding box (``rays_hw``)."""
        H, W = self.rays_hw
        hx, hy = self.shape.half_extents
        n_total = max(4, self.spp * H * W)
        nsx = max(2, round(math.sqrt(n_total * hx / hy)))
        nsy = max(2, round(n_total / nsx))
        return nsx, nsy, 2 * hx / nsx, 2 * hy / nsy

    @functools.cached_property
    def _cells(self):
        """The sub-grid's cells that meet the footprint (row, column as Float), built once:
        each call jitters one sample in every cell on the device."""
        mi, dr = self.mi, self.dr
        hx, hy = self.shape.half_extents
        nsx, nsy, dx, dy = self._subgrid()
        jj, ii = np.meshgrid(np.arange(nsx), np.arange(nsy))
        xc, yc = -hx + (jj + 0.5) * dx, hy - (ii + 0.5) * dy
        if self.shape.kind == "hemisphere":  # the cells that the disk reaches
            keep = np.hypot(xc, yc) <= hx + 0.5 * math.hypot(dx, dy)
        else:
            keep = np.ones(xc.shape, bool)
        cells = (mi.Float(ii[keep].astype(np.float32)), mi.Float(jj[keep].astype(np.float32)))
        dr.eval(*cells)
        return cells, int(keep.sum()), dx, dy

    def _device_samples(self, key):
        """The sample set of TEA ``key`` made on the device: one sample jittered in each cell
        (at the cell's centre without jitter), its undisplaced geometry (``_top_terms``) and
        its weight (the cell's area; 0 outside the footprint)."""
        mi, dr = self.mi, self.dr
        (ii, jj), n, dx, dy = self._cells
        hx, hy = self.shape.half_extents
        if self._jitter:
            idx = dr.arange(mi.UInt32, n)
            u = mi.sample_tea_float32(idx, key, 4)
            v = mi.sample_tea_float32(idx, key + 1, 4)
        else:
            u = v = 0.5
        x = -hx + (jj + u) * dx
        y = hy - (ii + v) * dy
        z0, zx, zy, fade, fade_x, fade_y, bd = _top_terms(self.shape, x, y, _dr_ops(dr))
        weight = dr.select(bd >= 0.0, dx * dy, 0.0)  # inside the footprint
        return x, y, z0, zx, zy, fade, fade_x, fade_y, weight

    def _inputs(self, h, sample_set: int | None, key=None) -> tuple:
        """``h`` as a tensor levelled by the finish, and this call's sample set's TEA key:
        ``key`` when given (``next_key``'s), else that of ``sample_set``, else of the next
        set."""
        if not isinstance(h, self.mi.TensorXf):
            h = self.mi.TensorXf(np.asarray(h, dtype=np.float32))
        if key is None:
            key = self.next_key() if sample_set is None else self._set_key(int(sample_set))
        return self._finish_blur(h), key

    def next_key(self):
        """The TEA key of the next fresh sample set (each call advances it): what ``render``
        without a sample set uses, for a caller that passes ``key`` itself (a frozen step,
        ``optimize``)."""
        self._calls += 1
        return self._set_key(self._calls - 1)

    def device_state(self) -> dict:
        """The renderer's device arrays (its caches included), as a tree of dicts and lists:
        the inputs a frozen function (``drjit.freeze``) that renders with it must be given,
        since it may not read device arrays it was not passed. Render once first, so that
        the caches for the heightmap's size exist."""
        trees = {k: _device_tree(v) for k, v in vars(self).items()}
        return {k: t for k, t in trees.items() if t is not None}

    def _set_key(self, k: int):
        """The TEA key of sample set ``k``, opaque: a literal would make every call a new
        kernel to compile."""
        return self.dr.opaque(self.mi.UInt32,
                              (self._seed * 1_000_003 + 7919 * int(k) + 12345) & 0xFFFFFFFF)

    def _pack(self, ny: int, nx: int):
        """packed[cell, 4a + b] = h[clamp(r0 + a - 1), clamp(c0 + b - 1)] for each grid cell
        (the 16 Catmull-Rom neighbours), once per heightmap size."""
        key = ("pack", ny, nx)
        if key not in self._cache:
            r0, c0 = np.meshgrid(np.arange(ny - 1), np.arange(nx - 1), indexing="ij")
            a = np.arange(4)
            rr = np.clip(r0[..., None, None] + a[:, None] - 1, 0, ny - 1)
            cc = np.clip(c0[..., None, None] + a[None, :] - 1, 0, nx - 1)
            pack = self.mi.UInt32((rr * nx + cc).astype(np.uint32).ravel())
            self.dr.eval(pack)
            self._cache[key] = pack
        return self._cache[key]

    def _finish_blur(self, h):
        """The finish levels the design's own relief too: heights blurred by the Gaussian of
        ``print_block``'s finish (over x, y; separable, clamped at the border; the taps of
        ``finish_kernel``). The jelly's top is z0 + fade h, and z0 is smooth at this scale,
        so blurring h is blurring z."""
        pb = self.print_block
        sigma = float(pb["finish"]["sigma_mm"]) if pb else 0.0
        if sigma <= 0:
            return h
        mi, dr = self.mi, self.dr
        ny, nx = h.shape
        key = ("blur", ny, nx)
        if key not in self._cache:
            hx, hy = self.shape.half_extents
            self._cache[key] = grid_taps(mi, (ny, nx), [
                (axis, *finish_kernel(sigma / cell))
                for axis, cell in ((1, 2 * hx / (nx - 1)), (0, 2 * hy / (ny - 1)))])
        arr = apply_taps(dr, h.array, self._cache[key])
        return mi.TensorXf(arr, shape=(ny, nx))

    def render(self, h, sample_set: int | None = None, key=None):
        """(H, W) flux (W) landing in each extent pixel for heights ``h`` ((ny, nx) mm).

        Every call jitters a fresh sample set on the device (set k = the call's number), so an
        optimiser cannot fit the heightmap to a fixed set of rays. It did with four sets
        cycled: the surface grew relief that lit those rays' pixels and showed as speckle
        under every other ray (text on the half-cylinder, judge SSIM 0.50 with four sets,
        0.57 with sixteen, fresh sets: see the commit). ``sample_set`` picks a set
        explicitly, for deterministic renders; ``key`` (``next_key``) gives the set's key
        itself.
        """
        mi, dr = self.mi, self.dr
        h, key = self._inputs(h, sample_set, key)
        x, y, z0, zx, zy, fade, fade_x, fade_y, weight = self._device_samples(key)
        ny, nx = h.shape
        hxm, hym = self.shape.half_extents
        # the heightmap's Catmull-Rom cell of each sample and the position in it
        col = (x + hxm) * ((nx - 1) / (2 * hxm))
        row = (hym - y) * ((ny - 1) / (2 * hym))
        cf = dr.clip(dr.floor(col), 0, nx - 2)
        rf = dr.clip(dr.floor(row), 0, ny - 2)
        tx = dr.clip(col - cf, 0.0, 1.0)
        ty = dr.clip(row - rf, 0.0, 1.0)
        cell = mi.UInt32(rf) * (nx - 1) + mi.UInt32(cf)
        packed = dr.gather(mi.Float, h.array, self._pack(ny, nx))
        g = dr.gather(self._ArrayXf, packed, cell, shape=(16, dr.width(x)))
        wx, dwx = _catmull_rom(tx)
        wy, dwy = _catmull_rom(ty)
        hv = hdx = hdy = 0.0
        for a in range(4):
            rv = wx[0] * g[4 * a] + wx[1] * g[4 * a + 1] + wx[2] * g[4 * a + 2] \
                + wx[3] * g[4 * a + 3]
            rd = dwx[0] * g[4 * a] + dwx[1] * g[4 * a + 1] + dwx[2] * g[4 * a + 2] \
                + dwx[3] * g[4 * a + 3]
            hv = hv + wy[a] * rv
            hdx = hdx + wy[a] * rd
            hdy = hdy + dwy[a] * rv
        hdx = hdx * ((nx - 1) / (2 * hxm))
        hdy = hdy * (-(ny - 1) / (2 * hym))

        V = mi.Vector3f
        Fv = fade * hv
        # P = (x, y, z0 + F), P_x = (1, 0, z0_x + F_x), ...: P_x x P_y = (-z_x, -z_y, 1)
        Fx = zx + fade_x * hv + fade * hdx
        Fy = zy + fade_y * hv + fade * hdy
        P = V(x, y, z0 + Fv)
        return self._transport(P, V(-Fx, -Fy, 1.0), weight, key)

    def _printed(self, P, N):
        """The surface samples (P, N) as printed in layers and levelled by the finish of
        ``print_block`` (see ``printers``): a differentiable model, exact for a locally
        planar top.

        A slicer's layers turn the top into a staircase; the finish is a Gaussian of width
        sigma on it. Upright layers (axis z): over a plane of slope g the staircase in z,
        blurred by sigma across the plane, is the staircase ``round(u)`` (u = (z - O) / L)
        blurred in u by tau = sigma g / L, whose Fourier series is
        ``s(u) = u - sum_n (-1)^(n+1) sin(2 pi n u) / (pi n) exp(-2 pi^2 n^2 tau^2)``; the
        printed height is O + L s(u) and its slope s'(u) times the design's. Standing layers
        (axis x or y) repeat every L across the top whatever its slope: the cross-section
        at each layer's mid-plane, blurred, keeps the slope along the axis times
        ``1 + 2 sum_n cos(2 pi n u) exp(-2 pi^2 n^2 tau^2)``, tau = sigma / L (1 for a
        finish as wide as a layer). tau is held above TAU_MIN (where the finish levels
        nothing, the series would need ever more terms): there the model keeps the lowest
        harmonics of the raw staircase.
        """
        pb = self.print_block
        L = float(pb["layer_mm"]) if pb else 0.0
        if L <= 0:
            return P, N
        dr, mi = self.dr, self.mi
        sigma, origin, axis = float(pb["finish"]["sigma_mm"]), float(pb["layer_origin_mm"]), \
            pb["layer_axis"]
        if axis == "z":
            slope = dr.sqrt(N.x * N.x + N.y * N.y) / dr.maximum(N.z, 1e-12)
            tau = dr.maximum(sigma * slope / L, TAU_MIN)
            u = (P.z - origin) / L
        else:
            tau = max(sigma / L, TAU_MIN)
            if math.exp(-2 * math.pi**2 * tau**2) < 1e-4:
                return P, N  # levelled: the ripple is below a ten-thousandth of a layer
            u = ((P.x if axis == "x" else P.y) - origin) / L
        s1, c1 = dr.sincos(2.0 * math.pi * u)
        sn, cn = s1, c1
        ssum = csum = 0.0
        for n in range(1, harmonics_needed(TAU_MIN) + 1):
            damp = dr.exp(-2.0 * math.pi**2 * n * n * tau * tau)
            sign = 1.0 if n % 2 else -1.0
            if axis == "z":
                ssum = ssum + (sign / (math.pi * n)) * sn * damp
                csum = csum + (2.0 * sign) * cn * damp
            else:
                csum = csum + 2.0 * cn * damp
            sn, cn = sn * c1 + cn * s1, cn * c1 - sn * s1  # sin, cos of (n + 1) 2 pi u
        V = mi.Vector3f
        if axis == "z":
            ds = 1.0 - csum
            return V(P.x, P.y, origin + L * (u - ssum)), V(ds * N.x, ds * N.y, N.z)
        a = 1.0 + csum
        return P, (V(a * N.x, N.y, N.z) if axis == "x" else V(N.x, a * N.y, N.z))

    def _lamp_points(self, n: int, key):
        """Where each of ``n`` samples' light comes from: the lamp's centre (0, 0, H), or,
        for a disk lamp (``lamp_diameter_mm`` > 0), a point drawn uniformly over the
        horizontal disk, from the sample set's ``key`` (so afresh with every set): the
        expected image is the disk lamp's."""
        mi, dr = self.mi, self.dr
        H = self.light_height_mm
        radius = 0.5 * float(self.lamp_diameter_mm)
        if radius <= 0.0:
            return mi.Vector3f(0.0, 0.0, H)
        lamp_key = key * 2_654_435_761 + 104_729  # another stream than the samples'
        a, b = mi.sample_tea_32(dr.arange(mi.UInt32, n), lamp_key, 4)  # two words, one hash

        def unit(w):  # 23 random mantissa bits: a float in [0, 1)
            return dr.reinterpret_array(mi.Float, (w >> 9) | 0x3F800000) - 1.0

        rho = radius * dr.sqrt(unit(a))
        sa, ca = dr.sincos(2.0 * math.pi * unit(b))
        return mi.Vector3f(rho * ca, rho * sa, H)

    def _flank_fold(self, P, t, lx, ly, ok):
        """The hemisphere's flank: a refracted ray (from P along the unit t) that leaves the
        dome's sphere above the plate meets the flank from inside there, at grazing
        incidence, and is totally reflected (every such ray of the exported mesh is:
        benchmarks/results-plate/stray.md); it then lands from that point along the mirrored
        direction. The flank is the undisplaced sphere (the displacement fades to 0 over
        the rim's ``Shape.fade_margin_mm``). A reflected ray that goes up is dropped."""
        dr = self.dr
        r = self.shape.radius_mm
        b = dr.dot(P, t)
        disc = b * b - (dr.squared_norm(P) - r * r)
        s_out = -b + dr.safe_sqrt(disc)  # where the ray leaves the sphere
        Q = P + s_out * t
        meets = ok & (disc > 0.0) & (s_out > 0.0) & (Q.z > 0.0)
        n = Q * (1.0 / r)
        m = t - 2.0 * dr.dot(t, n) * n
        down = m.z < -1e-6
        s2 = -Q.z / dr.select(meets & down, m.z, -1.0)
        fold = meets & down
        return (dr.select(fold, Q.x + s2 * m.x, lx), dr.select(fold, Q.y + s2 * m.y, ly),
                ok & ~(meets & ~down))

    def _transport(self, P, N, weight, key):
        """The caustic image of surface samples at ``P`` with area vectors ``N`` (pointing up
        and out, area per unit of ``weight``), of the sample set ``key``: refraction,
        Fresnel, the walls, the splat.
        With a ``print_block`` the samples are first printed and finished (``_printed``)."""
        mi, dr = self.mi, self.dr
        P, N = self._printed(P, N)
        D = P - self._lamp_points(dr.width(P.x), key)
        dist2 = dr.squared_norm(D)
        dist = dr.sqrt(dist2)
        cosN = -dr.dot(D, N)
        lenN = dr.norm(N)
        front = cosN > 0.0
        nn = N / dr.maximum(lenN, 1e-20)
        d = D / dist
        cos_i = dr.clip(cosN / dr.maximum(lenN * dist, 1e-20), 0.0, 1.0)
        eta = self.ior
        sin2t = (1.0 - cos_i * cos_i) / (eta * eta)
        cos_t = dr.safe_sqrt(1.0 - sin2t)
        rs = (cos_i - eta * cos_t) / (cos_i + eta * cos_t)
        rp = (eta * cos_i - cos_t) / (eta * cos_i + cos_t)
        T = 1.0 - 0.5 * (rs * rs + rp * rp)
        flux = (INTENSITY_W_PER_SR * weight) * dr.maximum(cosN, 0.0) / (dist2 * dist) * T
        t = d * (1.0 / eta) + (cos_i * (1.0 / eta) - cos_t) * nn
        ok = front & (t.z < -1e-6) & (sin2t < 1.0)
        s = -P.z / dr.select(ok, t.z, -1.0)
        lx = P.x + s * t.x
        ly = P.y + s * t.y
        # Vertical side walls (box shapes; the half-cylinder's end caps): a ray that would
        # land beyond a wall meets it first, at grazing incidence (|t.x| < 0.67 = cos of the
        # critical angle for ior >= 1.35 is always true here), and is totally reflected back
        # in. Folding the landing point about the wall is that mirror path exactly.
        hxw, hyw = self.shape.half_extents
        if self.shape.kind != "hemisphere":
            lx = dr.select(lx > hxw, 2.0 * hxw - lx, dr.select(lx < -hxw, -2.0 * hxw - lx, lx))
        if self.shape.flat_top:
            ly = dr.select(ly > hyw, 2.0 * hyw - ly, dr.select(ly < -hyw, -2.0 * hyw - ly, ly))
        if self.shape.kind == "hemisphere" and self.flank_fold:
            lx, ly, ok = self._flank_fold(P, t, lx, ly, ok)

        H, W = self.image_hw
        ex, ey = self.extent_mm
        u = (lx + 0.5 * ex) * (W / ex) - 0.5
        v = (0.5 * ey - ly) * (H / ey) - 0.5
        if self.hold_in_image:
            u = dr.clip(u, 0.0, W - 1.0)
            v = dr.clip(v, 0.0, H - 1.0)
        uf, vf = dr.floor(u), dr.floor(v)
        fu, fv = u - uf, v - vf
        iu, iv = mi.Int32(uf), mi.Int32(vf)
        ok &= (iu >= -1) & (iu < W) & (iv >= -1) & (iv < H)
        flux = dr.select(ok, flux, 0.0)
        img = dr.zeros(mi.Float, H * W)
        for du, dv, wgt in ((0, 0, (1.0 - fu) * (1.0 - fv)), (1, 0, fu * (1.0 - fv)),
                            (0, 1, (1.0 - fu) * fv), (1, 1, fu * fv)):
            cu, cv = iu + du, iv + dv
            m = ok & (cu >= 0) & (cu < W) & (cv >= 0) & (cv < H)
            idx = mi.UInt32(dr.select(m, cv * W + cu, 0))
            dr.scatter_reduce(dr.ReduceOp.Add, img, flux * wgt, idx, m)
        return mi.TensorXf(img, shape=(H, W))
