"""Mitsuba light tracing of the jelly's caustic on the plate z = 0.

Two renderers share one light-tracing loop (``_trace``):

* ``render_mesh_caustic`` -- the verification render of a closed triangle mesh exactly as it
  is exported (flat facets, no smoothing). Light paths start at an isotropic point light of
  1 W/sr at (0, 0, light_height_mm) (or at points spread uniformly over a horizontal disk
  lamp centred there, ``lamp_diameter_mm``), are intersected with ``scene.ray_intersect`` and
  scattered by Mitsuba's ``dielectric`` BSDF (Fresnel reflection / refraction, total
  internal reflection) in importance (light) transport mode, and end on the plate: a hit on
  the mesh's base (facets at z = 0 facing down, in optical contact with the plate: no
  refraction) or on the plane z = 0 outside the jelly. Landing points are box-splatted.

* ``MitsubaRenderer`` -- the differentiable renderer of the ``paper`` preset. It displaces a
  grid mesh of the top surface from a heightmap ``h`` (bilinear ``dr.gather``,
  ``P = S + fade * h * n``), writes the vertices through ``mi.traverse`` and runs the same
  loop with Dr.Jit's AD enabled: intersection points and facet normals are differentiable
  in the vertex positions, the dielectric's refracted directions in those, and the landing
  points are splatted bilinearly so that the image's gradient flows through them.

  It does *not* use Mitsuba's ``ptracer`` integrator. The ptracer only records light at the
  plate through a sensor looking at a receiver surface, and that receiver must be a diffuse
  reflector whose scattered light re-enters the jelly from below; inside the jelly about
  half of that light comes back to the plate by (total) internal reflection at the top, so
  the recorded image would carry a large spurious background that the verification render
  (and the printed jelly on a dark plate) does not have, and its depth limit cannot tell the
  two kinds of path apart. The ptracer also cannot use an ``orthographic`` sensor
  ("Endpoint::sample_direction(): not implemented"); with a ``perspective`` sensor inside
  the jelly looking down at a diffuse receiver, a probe on the flat 60x60x30 mm slab gave
  10 % less flux in the extent than the analytic value, which we did not resolve. Tracing
  the light paths directly gives the irradiance at the base in physical units (W per pixel
  for 1 W/sr) with the same transport as the verification (they agree to < 1 % on a slab
  and on a displaced hemisphere).

Units: mm, z up; images follow the contract of ``shapes.py`` (row 0 = +y edge, column 0 =
-x edge, pixel-centred over the extent).
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass
from typing import Any

import numpy as np

from ..geometry.shapes import Shape
from .backend import init_mitsuba

MAX_BATCH = 1 << 22  # rays per batch (4 M)


@dataclass
class CausticRender:
    """A verification render. Fluxes in W for an isotropic point light of 1 W/sr."""

    image: np.ndarray  # (H, W) float64, flux per extent pixel
    incident_flux: float  # emitted toward and striking the jelly
    flux_in_extent: float  # landing inside the extent
    flux_on_plate: float  # landing anywhere on z = 0 after passing through the jelly
    rays: int
    seconds: float
    also: np.ndarray | None = None  # the same landings over ``render(also=)``'s square
    ray_flux: float = 0.0  # the flux each ray carries (W): a figure over it counts rays


# --- helpers -------------------------------------------------------------------------------

def _cone_cos(bbox_min: np.ndarray, bbox_max: np.ndarray, light_z: float) -> float:
    """cos of the half angle of the cone about -z from the light that covers the box."""
    if bbox_max[2] >= light_z:
        return -1.0  # light inside or below the top of the box: the whole sphere
    cmin = 1.0
    for x in (bbox_min[0], bbox_max[0]):
        for y in (bbox_min[1], bbox_max[1]):
            for z in (bbox_min[2], bbox_max[2]):
                v = np.array([x, y, z - light_z])
                cmin = min(cmin, -v[2] / np.linalg.norm(v))
    # a hair wider so that rays grazing the silhouette are not lost to rounding
    theta = min(math.pi, math.acos(max(-1.0, min(1.0, cmin))) * 1.001 + 1e-6)
    return math.cos(theta)


def _make_mesh(mi: Any, name: str, vertices: np.ndarray, faces: np.ndarray, bsdf: Any,
               uv: np.ndarray | None = None, emitter: Any = None) -> Any:
    """A Mitsuba mesh from numpy arrays (mm), with optional texture coordinates and emitter."""
    props = mi.Properties()
    props["bsdf"] = bsdf
    if emitter is not None:
        props["emitter"] = emitter
    mesh = mi.Mesh(name, int(len(vertices)), int(len(faces)), has_vertex_normals=False,
                   has_vertex_texcoords=uv is not None, props=props)
    params = mi.traverse(mesh)
    params["vertex_positions"] = mi.Float(np.ascontiguousarray(vertices, np.float32).ravel())
    params["faces"] = mi.UInt32(np.ascontiguousarray(faces, np.uint32).ravel())
    if uv is not None:
        params["vertex_texcoords"] = mi.Float(np.ascontiguousarray(uv, np.float32).ravel())
    params.update()
    return mesh


def _signed_volume(v: np.ndarray, f: np.ndarray) -> float:
    a, b, c = v[f[:, 0]], v[f[:, 1]], v[f[:, 2]]
    return float(np.einsum("ij,ij->i", a, np.cross(b, c)).sum() / 6.0)


class _Tracer:
    """The light-tracing loop over a scene of dielectric meshes."""

    def __init__(self, mi: Any, scene: Any, bsdf: Any, light_z: float,
                 extent_mm: tuple[float, float], image_hw: tuple[int, int],
                 base_eps: float, max_depth: int, light_xy: tuple[float, float] = (0.0, 0.0),
                 lamp_radius: float = 0.0):
        import drjit as dr

        self.mi, self.scene, self.bsdf = mi, scene, bsdf
        # Every number that changes from render to render (the lamp, the extent, the mesh's
        # size, the seed) enters the kernels as an opaque value, not a literal: each distinct
        # literal would compile the light-tracing kernel anew (0.2-0.4 s each).
        self._opaque = lambda v: dr.opaque(mi.Float, float(v))
        self.light_z = self._opaque(light_z)
        self.ex, self.ey = self._opaque(extent_mm[0]), self._opaque(extent_mm[1])
        # the lamp's centre (x, y); it shines from (lx, ly, light_z)
        self.lx, self.ly = self._opaque(light_xy[0]), self._opaque(light_xy[1])
        self.is_disk = float(lamp_radius) > 0.0  # a horizontal disk about it, or a point
        self.lamp_radius = self._opaque(lamp_radius)
        self.H, self.W = int(image_hw[0]), int(image_hw[1])
        self.base_eps = self._opaque(base_eps)
        self.max_depth = int(max_depth)

    def _key(self, seed: int, dim: int) -> Any:
        """The TEA key of a seed's random dimension, opaque (see ``__init__``)."""
        import drjit as dr

        return dr.opaque(self.mi.UInt32, (seed * 1_000_003 + dim * 7919 + 12345) & 0xFFFFFFFF)

    def _rand(self, idx: Any, seed: int, dim: int) -> Any:
        return self.mi.sample_tea_float32(idx, self._key(seed, dim), 6)

    def _splat_box(self, img: Any, x: Any, y: Any, w: Any, active: Any,
                   grid: tuple[Any, Any, int, int] | None = None) -> None:
        """Box splat into ``img`` over the extent, or over ``grid`` (width mm, height mm,
        columns, rows), centred at the origin too."""
        import drjit as dr

        mi = self.mi
        ex, ey, W, H = (self.ex, self.ey, self.W, self.H) if grid is None else grid
        fx = (x + 0.5 * ex) * (W / ex)  # the extent is centred at the origin
        fy = (0.5 * ey - y) * (H / ey)
        c, r = mi.Int32(dr.floor(fx)), mi.Int32(dr.floor(fy))
        inside = active & (fx >= 0) & (fy >= 0) & (c >= 0) & (c < W) & (r >= 0) & (r < H)
        idx = mi.UInt32(dr.select(inside, r * W + c, 0))
        dr.scatter_reduce(dr.ReduceOp.Add, img, w, idx, inside)

    def _splat_bilinear(self, img: Any, x: Any, y: Any, w: Any, active: Any) -> None:
        import drjit as dr

        mi = self.mi
        fx = (x + 0.5 * self.ex) * (self.W / self.ex) - 0.5
        fy = (0.5 * self.ey - y) * (self.H / self.ey) - 0.5
        x0, y0 = dr.floor(dr.detach(fx)), dr.floor(dr.detach(fy))
        tx, ty = fx - x0, fy - y0
        c0, r0 = mi.Int32(x0), mi.Int32(y0)
        for dc, dr_, wt in ((0, 0, (1 - tx) * (1 - ty)), (1, 0, tx * (1 - ty)),
                            (0, 1, (1 - tx) * ty), (1, 1, tx * ty)):
            c, r = c0 + dc, r0 + dr_
            ok = active & (c >= 0) & (c < self.W) & (r >= 0) & (r < self.H)
            idx = mi.UInt32(dr.select(ok, r * self.W + c, 0))
            dr.scatter_reduce(dr.ReduceOp.Add, img, w * wt, idx, ok)

    def trace_ad(self, n_rays: int, seed: int, cos_max: float, img: Any) -> tuple[float, float]:
        """Trace n_rays light paths with bilinear splats, differentiably (AD through the
        intersection points, facet normals and refracted directions).

        A Python loop over bounces that compacts the live rays each bounce (Dr.Jit's
        reverse mode does not go through symbolic loops). Returns (incident, on-plate) W.
        """
        import drjit as dr

        mi = self.mi
        k = _side(n_rays)
        w_ray = _ray_flux(n_rays, cos_max)
        w = self._opaque(w_ray)
        ctx = mi.BSDFContext(mi.TransportMode.Importance)
        incident = plate = 0.0
        for start in range(0, k * k, MAX_BATCH):
            n = min(MAX_BATCH, k * k - start)
            idx = dr.arange(mi.UInt32, n) + start
            ray = self._camera_rays(idx, k, seed, cos_max)
            for depth in range(self.max_depth + 1):
                si = self.scene.ray_intersect(ray)
                hit = si.is_valid()
                if depth == 0:
                    incident += _count(hit) * w_ray
                else:  # missed the jelly going down: lands on the plate outside or below it
                    down = ~hit & (ray.d.z < 0)
                    t = -ray.o.z / dr.select(down, ray.d.z, -1.0)
                    self._splat_bilinear(img, ray.o.x + t * ray.d.x, ray.o.y + t * ray.d.y,
                                         w, down)
                    plate += _count(down) * w_ray
                if depth == self.max_depth:
                    break
                bs, bw = self.bsdf.sample(ctx, si, self._rand(idx, seed, 2 + depth),
                                          mi.Point2f(0.5, 0.5), hit)
                go = hit & (dr.detach(bw.x) > 0)
                ray = si.spawn_ray(si.to_world(bs.wo))
                sel = dr.compress(go)
                if dr.width(sel) == 0:
                    break
                ray = dr.gather(mi.Ray3f, ray, sel)
                idx = dr.gather(mi.UInt32, idx, sel)
        return incident, plate

    def trace_fast(self, n_rays: int, seed: int, cos_max: float, img: Any,
                   also: tuple[Any, tuple[float, float, int, int]] | None = None
                   ) -> tuple[float, float]:
        """``trace`` with box splats in one symbolic loop (no AD): each lane runs its path to
        the end inside one kernel, which avoids compacting the path state every bounce.
        ``also`` = (image, (width mm, height mm, columns, rows)): every landing is splatted
        there too (``_splat_box``)."""
        import drjit as dr

        mi = self.mi
        k = _side(n_rays)
        w_ray = _ray_flux(n_rays, cos_max)
        incident = plate = 0.0
        if also is not None:
            second, (aw, ah, ac, ar) = also
            also = (second, (self._opaque(aw), self._opaque(ah), int(ac), int(ar)))
        for start in range(0, k * k, MAX_BATCH):
            n = min(MAX_BATCH, k * k - start)
            idx = dr.arange(mi.UInt32, n) + start
            ray = self._camera_rays(idx, k, seed, cos_max)
            si = self.scene.ray_intersect(ray)
            active = si.is_valid()
            landed = self._loop(img, si, idx, active, seed, self._opaque(w_ray), also)
            hits = mi.UInt32(active)
            dr.eval(hits, landed)  # in one kernel, which traces the paths once
            incident += float(dr.sum(hits)[0]) * w_ray
            plate += float(dr.sum(landed)[0])
        return incident, plate

    def _camera_rays(self, idx: Any, k: int, seed: int, cos_max: float) -> Any:
        """Light rays of the stratified (u, v) samples idx of a k x k grid over the cone,
        each from its own point of the lamp's disk (uniform over its area) when it has one:
        every point of the disk emits equally in every direction of the cone."""
        import drjit as dr

        mi = self.mi
        kk = dr.opaque(mi.UInt32, k)
        u = (mi.Float(idx // kk) + self._rand(idx, seed, 0)) / mi.Float(kk)
        v = (mi.Float(idx % kk) + self._rand(idx, seed, 1)) / mi.Float(kk)
        cos_t = 1.0 - u * (1.0 - self._opaque(cos_max))
        sin_t = dr.safe_sqrt(1.0 - cos_t * cos_t)
        s, c = dr.sincos(2.0 * math.pi * v)
        d = mi.Vector3f(sin_t * c, sin_t * s, -cos_t)
        if not self.is_disk:
            return mi.Ray3f(mi.Point3f(self.lx, self.ly, self.light_z), d)
        # the disk's points: the R2 sequence in the rays' index, randomly shifted per seed
        # (a Kronecker lattice: neighbouring directions, the rays of one pixel, take points
        # spread over the whole disk, not independent ones)
        # in 32-bit fixed point (the product wraps modulo 2^32: the fraction, exactly)
        one = 2.0 ** -32
        r1 = mi.Float(idx * mi.UInt32(_R2[0])) * one + self._rand(idx * 0, seed, 100)
        r2 = mi.Float(idx * mi.UInt32(_R2[1])) * one + self._rand(idx * 0, seed, 101)
        r1, r2 = r1 - dr.floor(r1), r2 - dr.floor(r2)
        rho = self.lamp_radius * dr.sqrt(r1)
        sa, ca = dr.sincos(2.0 * math.pi * r2)
        return mi.Ray3f(mi.Point3f(self.lx + rho * ca, self.ly + rho * sa, self.light_z), d)

    def _loop(self, img: Any, si: Any, idx: Any, active: Any, seed: int, w: Any,
              also: tuple[Any, tuple[Any, Any, int, int]] | None = None) -> Any:
        """The paths' bounces to the plate, splatted on ``img`` (and on ``also``'s picture,
        its sizes opaque); the weight that landed, per lane."""
        import drjit as dr

        def splat(x: Any, y: Any, on: Any) -> None:
            self._splat_box(img, x, y, w, on)
            if also is not None:
                self._splat_box(also[0], x, y, w, on, also[1])

        mi = self.mi
        ctx = mi.BSDFContext(mi.TransportMode.Importance)
        landed = dr.zeros(mi.Float, dr.width(idx))
        depth = mi.UInt32(0)
        key0 = self._key(seed, 2)
        ray = dr.zeros(mi.Ray3f, dr.width(idx))
        bsdf, scene, eps, max_depth = self.bsdf, self.scene, self.base_eps, self.max_depth

        def cond(si, active, landed, depth, ray):
            return active

        def body(si, active, landed, depth, ray):
            base = (dr.abs(si.p.z) <= eps) & (si.n.z < -0.5)
            landed = dr.select(base, w, landed)
            splat(si.p.x, si.p.y, base)
            go = active & ~base & (depth < max_depth)
            u = mi.sample_tea_float32(idx, key0 + depth * 7919, 6)
            bs, bw = bsdf.sample(ctx, si, u, mi.Point2f(0.5, 0.5), go)
            ray = si.spawn_ray(si.to_world(bs.wo))
            si = scene.ray_intersect(ray, go)
            down = go & ~si.is_valid() & (ray.d.z < 0)
            t = -ray.o.z / dr.select(down, ray.d.z, -1.0)
            splat(ray.o.x + t * ray.d.x, ray.o.y + t * ray.d.y, down)
            landed = dr.select(down, w, landed)
            return si, go & si.is_valid(), landed, depth + 1, ray

        out = dr.while_loop((si, active, landed, depth, ray), cond, body,
                            labels=("si", "active", "landed", "depth", "ray"))
        return out[2]


# the R2 sequence's steps 1/g and 1/g^2 (g^3 = g + 1), times 2^32
_R2 = (round(0.7548776662466927 * 2**32), round(0.5698402909980532 * 2**32))


def _side(n_rays: int) -> int:
    """Side of the smallest square stratification with at least n_rays samples."""
    k = max(1, math.isqrt(n_rays))
    return k if k * k >= n_rays else k + 1


def _ray_flux(n_rays: int, cos_max: float) -> float:
    """The flux (W) each of a render's stratified rays carries: the cone's solid angle (a
    1 W/sr lamp) over its ``_side(n_rays)`` squared rays."""
    k = _side(n_rays)
    return 2.0 * math.pi * (1.0 - cos_max) / (k * k)


def _count(mask: Any) -> float:
    import drjit as dr

    n = dr.count(mask)
    return float(n[0] if hasattr(n, "__len__") else n)


# --- 1. verification render ------------------------------------------------------------------

class MeshScene:
    """A closed triangle mesh (mm) as a Mitsuba scene, built once and rendered under any lamp
    and refractive index. Building the scene (its BVH) is most of a verification render's
    fixed cost (0.35 s of 0.7 s for a 530 k-triangle jelly at 16 rays per pixel), so the
    design's own verification and its tolerance cases share one."""

    def __init__(self, vertices: np.ndarray, faces: np.ndarray, ior: float,
                 outward: bool = False):
        """``outward``: the faces are known to be wound outward (a surface whose normals
        point up and out); else the winding is read from the signed volume (0.2-0.4 s for a
        printed top's 1.7 M triangles) and flipped where the mesh is wound inward."""
        mi = init_mitsuba()
        v = np.asarray(vertices, np.float64).reshape(-1, 3)
        f = np.asarray(faces, np.int64).reshape(-1, 3)
        if not outward and _signed_volume(v, f) < 0:  # the dielectric needs outward normals
            f = f[:, ::-1]
        self.mi = mi
        self.ior = float(ior)
        self.faces = f  # as wound in the scene: outward
        self.bsdf = mi.load_dict({"type": "dielectric", "int_ior": self.ior, "ext_ior": 1.0})
        self._bsdf_params = mi.traverse(self.bsdf)
        self.scene = mi.load_dict({"type": "scene",
                                   "jelly": _make_mesh(mi, "jelly", v, f, self.bsdf)})
        self.lo, self.hi = v.min(axis=0), v.max(axis=0)

    def move_vertices(self, vertices: np.ndarray) -> None:
        """The same triangles at new vertex positions (n, 3) mm (the BVH is rebuilt; the
        scene, its mesh and the winding are kept: the new positions must keep it outward).
        The printed verification renders its raw and its finished top so, in one scene."""
        v = np.asarray(vertices, np.float64).reshape(-1, 3)
        params = self.mi.traverse(self.scene)
        params["jelly.vertex_positions"] = self.mi.Float(np.ascontiguousarray(v, np.float32)
                                                         .ravel())
        params.update()
        self.lo, self.hi = v.min(axis=0), v.max(axis=0)

    def render(self, light_height_mm: float, extent_mm: tuple[float, float],
               image_hw: tuple[int, int], rays_per_pixel: int, seed: int = 0,
               max_depth: int = 10, light_offset_mm: tuple[float, float] = (0.0, 0.0),
               ior: float | None = None, lamp_diameter_mm: float = 0.0,
               also: tuple[tuple[float, float], tuple[int, int]] | None = None
               ) -> CausticRender:
        """The caustic on the plate z = 0 under a lamp of 1 W/sr centred at (offset x,
        offset y, light_height_mm), the image centred under the jelly: a point, or a
        horizontal disk of ``lamp_diameter_mm`` whose every point emits equally in every
        direction (the lamp's intensity spread uniformly over its area). ``ior`` (default
        the scene's) is the jelly's refractive index for this render. ``also`` = ((width,
        height) mm, (rows, columns)): the same light paths' landings on a second picture
        centred under the jelly too (``CausticRender.also``), e.g. the dessert's plate
        texture (``dessert.plate_texture``), which then costs no rays of its own. See
        ``render_mesh_caustic``."""
        import drjit as dr

        t0 = time.perf_counter()
        mi = self.mi
        ior = self.ior if ior is None else float(ior)
        if float(self._bsdf_params["eta"]) != ior:
            self._bsdf_params["eta"] = ior  # int_ior / ext_ior, the air's being 1
            self._bsdf_params.update()
        off = np.array([float(light_offset_mm[0]), float(light_offset_mm[1]), 0.0])
        H, W = int(image_hw[0]), int(image_hw[1])
        base_eps = 1e-4 * float(np.max(self.hi - self.lo)) + 1e-5
        radius = 0.5 * float(lamp_diameter_mm)
        if not (math.isfinite(radius) and radius >= 0.0):
            raise ValueError(f"lamp diameter must be >= 0 mm, got {lamp_diameter_mm!r}")
        tracer = _Tracer(mi, self.scene, self.bsdf, light_height_mm, extent_mm, (H, W),
                         base_eps, max_depth, light_xy=(float(off[0]), float(off[1])),
                         lamp_radius=radius)
        # the cone from the lamp's centre that covers the box seen from any point of its disk
        grow = np.array([radius, radius, 0.0])
        cos_max = _cone_cos(self.lo - off - grow, self.hi - off + grow, float(light_height_mm))
        n_rays = max(1, round(float(rays_per_pixel) * H * W))  # a fraction: a larger image
        img = dr.zeros(mi.Float, H * W)
        second = None
        if also is not None:
            (aw, ah), (ar, ac) = also
            ar, ac = int(ar), int(ac)
            second = dr.zeros(mi.Float, ar * ac)
        incident, plate = tracer.trace_fast(
            n_rays, int(seed), cos_max, img,
            None if second is None else (second, (float(aw), float(ah), ac, ar)))
        image = np.asarray(img, np.float64).reshape(H, W)
        k = _side(n_rays)
        return CausticRender(image=image, incident_flux=incident,
                             flux_in_extent=float(image.sum()), flux_on_plate=plate,
                             rays=k * k, seconds=time.perf_counter() - t0,
                             also=None if second is None
                             else np.asarray(second, np.float64).reshape(ar, ac),
                             ray_flux=_ray_flux(n_rays, cos_max))


def render_mesh_caustic(vertices: np.ndarray, faces: np.ndarray, light_height_mm: float,
                        ior: float, extent_mm: tuple[float, float], image_hw: tuple[int, int],
                        rays_per_pixel: int, seed: int = 0, max_depth: int = 10,
                        light_offset_mm: tuple[float, float] = (0.0, 0.0),
                        lamp_diameter_mm: float = 0.0) -> CausticRender:
    """Caustic of a closed triangle mesh (mm) on the plate z = 0 under a 1 W/sr point light
    (or a horizontal disk lamp of ``lamp_diameter_mm``, see ``MeshScene.render``).

    ``rays_per_pixel * H * W`` light paths (rounded up to a square number, stratified) are
    sampled uniformly over the cone from the light that covers the mesh's bounding box,
    each carrying that cone's solid angle / N watts. Deterministic for a given seed.
    The light is at (offset x, offset y, light_height_mm); the image stays centred under
    the jelly. A mesh that is only the top surface (and walls) renders the same as the
    closed solid: light leaving it downwards lands on the plate. (One render of a fresh
    ``MeshScene``; build the scene yourself to render one mesh several times.)
    """
    return MeshScene(vertices, faces, ior).render(
        light_height_mm, extent_mm, image_hw, rays_per_pixel, seed=seed, max_depth=max_depth,
        light_offset_mm=light_offset_mm, lamp_diameter_mm=lamp_diameter_mm)


# --- 2. differentiable renderer --------------------------------------------------------------

def _top_grid(shape: Shape, mesh_res: int) -> tuple[np.ndarray, np.ndarray, np.ndarray, int, int]:
    """(x, y) of the top's grid vertices (flattened), its triangles and (ny, nx).

    For the hemisphere the vertices outside the disk are moved radially onto its rim, and
    triangles lying wholly on the rim are dropped, so the cells cover the disk exactly.
    """
    ny, nx = shape.grid_shape(mesh_res)
    x, y = shape.grid_xy(ny, nx)
    on_rim = np.zeros(x.shape, bool)
    if shape.kind == "hemisphere":
        r = shape.radius_mm
        rho = np.hypot(x, y)
        scale = np.minimum(1.0, r / np.maximum(rho, 1e-300))
        x, y = x * scale, y * scale
        on_rim = rho >= r * (1.0 - 1e-9)
    vid = np.arange(ny * nx).reshape(ny, nx)
    a, b = vid[:-1, :-1].ravel(), vid[1:, :-1].ravel()  # (i, j), (i + 1, j)
    c, d = vid[1:, 1:].ravel(), vid[:-1, 1:].ravel()  # (i + 1, j + 1), (i, j + 1)
    tris = np.concatenate([np.stack([a, b, c], 1), np.stack([a, c, d], 1)])  # normals up
    rim = on_rim.ravel()
    tris = tris[~(rim[tris[:, 0]] & rim[tris[:, 1]] & rim[tris[:, 2]])]
    return x.ravel(), y.ravel(), tris, ny, nx


def _walls(top: np.ndarray, ny: int, nx: int, eps: float) -> tuple[np.ndarray, np.ndarray]:
    """Vertical walls from the top grid's rectangular boundary down to z = 0 (outward): a
    quad (two triangles) per boundary segment that stands above ``eps``."""
    vid = np.arange(ny * nx).reshape(ny, nx)
    loop = np.concatenate([vid[0, :], vid[1:, -1], vid[-1, -2::-1], vid[-2:0:-1, 0]])
    pa, pb = top[loop], top[np.roll(loop, -1)]
    up = np.maximum(pa[:, 2], pb[:, 2]) > eps
    pa, pb = pa[up], pb[up]
    pa0, pb0 = pa.copy(), pb.copy()
    pa0[:, 2] = pb0[:, 2] = 0.0
    verts = np.stack([pa, pb, pb0, pa0], axis=1).reshape(-1, 3)
    n = np.cross(pb - pa, pa0 - pa)
    mid = 0.5 * (pa + pb)
    flip = n[:, 0] * mid[:, 0] + n[:, 1] * mid[:, 1] < 0
    base = 4 * np.arange(len(pa))
    f1 = np.stack([base, base + 1, base + 2], 1)
    f2 = np.stack([base, base + 2, base + 3], 1)
    f1[flip] = f1[flip][:, [0, 2, 1]]
    f2[flip] = f2[flip][:, [0, 2, 1]]
    faces = np.stack([f1, f2], axis=1).reshape(-1, 3).astype(np.int64)
    return verts.astype(float).reshape(-1, 3), faces


class MitsubaRenderer:
    """Differentiable caustic of a displaced top surface (the ``paper`` preset's renderer).

    A grid mesh of the top (``mesh_res`` samples on the long side, the contract's grid) is
    displaced from the heightmap each ``render``; static vertical walls close flat tops and
    the half-cylinder's ends. The open base is the plate: light going down inside the jelly
    lands on z = 0 with no refraction (optical contact), as in ``render_mesh_caustic``.

    Light transport is traced by ``_Tracer.trace_ad`` (our own light-tracing loop over
    Mitsuba's ``ray_intersect`` and ``dielectric`` BSDF, differentiable) rather than by the
    ``ptracer`` integrator; see the module docstring for why. Each ``render`` uses a fresh
    random seed (``seed`` + render count) unless ``seed`` is given.
    """

    def __init__(self, shape: Shape, light_height_mm: float, ior: float,
                 extent_mm: tuple[float, float], image_hw: tuple[int, int], spp: int,
                 mesh_res: int, seed: int = 0, max_depth: int = 10):
        self.mi = mi = init_mitsuba()
        self.shape = shape
        self.H, self.W = int(image_hw[0]), int(image_hw[1])
        self.spp = int(spp)
        self.seed = int(seed)
        self.light_z = float(light_height_mm)
        self._count = 0
        x, y, tris, ny, nx = _top_grid(shape, mesh_res)
        self._x, self._y = x, y
        z0, _ = shape.top(x, y)
        self._s = np.stack([x, y, z0], 1)
        self._n = np.tile([0.0, 0.0, 1.0], (len(x), 1))  # the displacement is vertical
        self._fade = shape.fade(x, y)
        eps = 1e-6 * max(shape.width_mm, shape.depth_mm, shape.height_mm)
        wall_v, wall_f = _walls(self._s, ny, nx, eps)
        bsdf = mi.load_dict({"type": "dielectric", "int_ior": float(ior), "ext_ior": 1.0})
        self._bsdf = bsdf
        shapes = {"type": "scene", "top": _make_mesh(mi, "top", self._s, tris, bsdf)}
        if len(wall_f):
            shapes["walls"] = _make_mesh(mi, "walls", wall_v, wall_f, bsdf)
        self.scene = mi.load_dict(shapes)
        self.params = mi.traverse(self.scene)
        self._key = next(k for k in self.params.keys() if k.endswith("vertex_positions")
                         and "wall" not in k)
        self._sf = mi.Point3f(*(mi.Float(self._s[:, i].astype(np.float32)) for i in range(3)))
        self._nf = mi.Vector3f(*(mi.Float((self._n[:, i] * self._fade).astype(np.float32))
                                 for i in range(3)))
        self._lo = np.minimum(self._s.min(0), wall_v.min(0) if len(wall_v) else self._s.min(0))
        self._hi = np.maximum(self._s.max(0), wall_v.max(0) if len(wall_v) else self._s.max(0))
        self._tracer = _Tracer(mi, self.scene, bsdf, self.light_z, extent_mm,
                               (self.H, self.W), 0.0, max_depth)
        self._gather_cache: dict[tuple[int, int], tuple[Any, ...]] = {}
        self._incident: float | None = None

    def _sample_h(self, h: Any) -> Any:
        """Bilinear dr.gather of h (ny, nx) at the top's vertices (differentiable)."""
        import drjit as dr

        mi = self.mi
        ny, nx = int(h.shape[0]), int(h.shape[1])
        if (ny, nx) not in self._gather_cache:
            hx, hy = self.shape.half_extents
            col = np.clip((self._x + hx) / (2 * hx) * (nx - 1), 0, nx - 1)
            row = np.clip((hy - self._y) / (2 * hy) * (ny - 1), 0, ny - 1)
            c0 = np.minimum(np.floor(col), nx - 2).astype(np.int64)
            r0 = np.minimum(np.floor(row), ny - 2).astype(np.int64)
            tc, tr = col - c0, row - r0
            self._gather_cache[(ny, nx)] = tuple(
                (mi.UInt32((r0 + dr_) * nx + c0 + dc), mi.Float(wt.astype(np.float32)))
                for dr_, dc, wt in ((0, 0, (1 - tr) * (1 - tc)), (0, 1, (1 - tr) * tc),
                                    (1, 0, tr * (1 - tc)), (1, 1, tr * tc)))
        arr = h.array
        out = None
        for idx, wt in self._gather_cache[(ny, nx)]:
            term = dr.gather(mi.Float, arr, idx) * wt
            out = term if out is None else out + term
        return out

    def _set_heights(self, h: Any) -> None:
        import drjit as dr

        hv = self._sample_h(h)
        p = self._sf + self._nf * hv
        self.params[self._key] = dr.ravel(p)
        self.params.update()

    def _cone(self, h: Any) -> float:
        import drjit as dr

        hmax = float(dr.max(dr.abs(dr.detach(h.array)))[0]) if dr.width(h.array) else 0.0
        return _cone_cos(self._lo - hmax, self._hi + hmax, self.light_z)

    def render(self, h: Any, seed: int | None = None) -> Any:
        """(H, W) flux per pixel (W for 1 W/sr) as mi.TensorXf, differentiable w.r.t. h."""
        import drjit as dr

        mi = self.mi
        if not isinstance(h, mi.TensorXf):
            h = mi.TensorXf(np.asarray(h, np.float32))
        if seed is None:
            seed = self.seed + self._count
        self._count += 1
        self._set_heights(h)
        img = dr.zeros(mi.Float, self.H * self.W)
        incident, _ = self._tracer.trace_ad(self.spp * self.H * self.W, int(seed),
                                            self._cone(h), img)
        self._incident = incident
        return mi.TensorXf(img, shape=(self.H, self.W))

    def incident_flux(self) -> float:
        """Flux (W) striking the jelly in the last render (of the flat top before any)."""
        if self._incident is None:
            import drjit as dr

            mi = self.mi
            h0 = mi.TensorXf(np.zeros((4, 4), np.float32))
            self._set_heights(h0)
            cos_max = self._cone(h0)
            k2 = math.isqrt(min(_side(self.spp * self.H * self.W) ** 2, MAX_BATCH))
            ray = self._tracer._camera_rays(dr.arange(mi.UInt32, k2 * k2), k2, self.seed,
                                            cos_max)
            hit = self.scene.ray_intersect(ray).is_valid()
            self._incident = _count(hit) * 2.0 * math.pi * (1.0 - cos_max) / (k2 * k2)
        return self._incident
