"""A picture of the dessert: the exported jelly on a white plate under the lamp, as a diner
sees it, rendered by Mitsuba from the mesh itself.

Scene (millimetres, z up, the README's geometry contract): the jelly (a smooth
``dielectric`` of the design's ior, nearly clear: ``TINT`` per crossing of its surface)
stands on a white diffuse plate whose top is z = 0, a round plate ``PLATE_THICK_MM`` thick
on a darker table; the lamp is an isotropic point light at (0, 0, light_height_mm) in an
otherwise dark room with a dim uniform fill (a ``constant`` environment emitter, ``FILL`` =
8 % of the lamp's direct irradiance on the plate, so the table and the jelly's silhouette
read); a pinhole camera on the -y side (the picture's top row, its +y edge, is far from the
diner) looks at the jelly from 30 degrees above the table, at a distance where the plate
fills about 80 % of the width (about 0.5 m for the default jelly).

The jelly stands in optical contact with the plate, as in the verification render
(``mitsuba_render``): its base facets (z = 0, facing down) are left out of the scene, so
light inside the jelly reaches the plate with no refraction there and light scattered by the
plate enters the jelly directly. The plate under the jelly is thereby wet, and looks it: of
the light it scatters up only the cone inside the critical angle leaves the jelly, so seen
through a flat top it is 1 / n^2 (0.55) as bright as the dry plate, less what the top
returns to it by total internal reflection (measured 0.67 under a flat slab).

Light transport: two passes that count disjoint sets of paths
------------------------------------------------------------------
Write a light path as L x1 ... xk C (lamp, scattering vertices, camera), each x either S
(specular: the jelly's smooth surface) or D (diffuse: plate, table). The paths that make the
picture are L S+ D S+ C: the lamp's light refracted by the jelly onto the plate (the caustic
lies *under* the jelly) and seen by the camera *through* the jelly. Neither of Mitsuba's
unidirectional integrators samples them from a point lamp: ``ptracer`` connects a light
path's vertex to the camera with a straight shadow ray, which the jelly blocks (and cannot
connect a specular vertex at all), and ``path``'s shadow ray to the lamp is blocked by the
jelly just the same. ptracer + path would render the jelly with a black picture under it.
(This is the classic specular-diffuse-specular case that photon mapping exists for.) So:

1. **Light pass (photons).** ``mitsuba_render.render_mesh_caustic``, the project's verified
   Mitsuba light tracer (Mitsuba ``ray_intersect`` and ``dielectric`` in importance mode),
   traces the lamp's rays that strike the jelly through every refraction, Fresnel
   reflection and total internal reflection to their *first diffuse vertex* on the plate and
   stores the irradiance E(x) there in a texture over the plate: the paths L S+ D (at least
   one specular vertex, then the plate). Rays that miss the jelly are not traced here. The
   texture is a photon density estimate (``_density``: each texel takes the narrowest
   Gaussian that holds 24 photons), so the sparse stray light is smooth and the focused
   picture stays sharp. A design under a point lamp takes these photons from its own
   verification render, which splats its landings on the plate's texture too
   (``plate_texture``, ``bake``): the same paths, 4.2 M of them, at no cost of their own.
2. **Camera pass.** Mitsuba's ``path`` integrator renders the scene from the camera, with the
   plate turned into an area emitter of radiance rho E(x) / pi (the diffuse plate's
   reflection of the stored light, exactly what an L S+ D path adds at its first diffuse
   vertex), plus the point lamp and the dim environment as ordinary emitters. Its shadow
   rays to the point lamp are blocked by the jelly, so the lamp's next-event estimation adds
   exactly the paths L D ... (no specular vertex before the first diffuse one: the plate
   outside the jelly's shadow, the table, the plate's edge), and the plate's emission adds
   the paths L S+ D ... with everything the camera side can do after that first diffuse
   vertex: C D (the caustic seen directly), C S+ D (seen through and reflected in the
   jelly), and further diffuse bounces (C ... D ... D, e.g. light the plate scatters back
   into the jelly that returns to it by total internal reflection: the jelly's glow).

Every lamp path has either no specular vertex before its first diffuse one (counted only by
the lamp in pass 2) or at least one (counted only by the plate's emission), so nothing is
counted twice (``test_direct_light_on_the_plate_is_counted_once`` checks the bare plate's
radiance against rho / pi (I cos / r^2 + fill) to 6 %). What is missing: lamp light that
goes through the jelly and lands beyond the plate's texture (on the table or the plate's
edge, reported as ``lost_fraction``: 1.6 % for a standard hemisphere) and paths with no
diffuse vertex at all (L S+ C: a point lamp's glint, an infinitely small spot). The
environment's light is all camera-side and pass 2 samples it through the jelly (its rays hit
an area emitter). The caustic's detail is that of the texture, ``texel_mm`` (0.36 mm for the
default hemisphere, finer than the picture's 0.55 mm pixels on the plate). The tint is
applied to the light pass once (its light crosses the jelly's top once on the way to the
plate, all but a few per cent of it) and by the dielectric at each crossing in the camera
pass.

Checked against ptracer and path on their own (a converging 20 x 20 x 40 mm column seen
from above, 64 spp): under the jelly they give 0.0004 and 0.005 of the bare plate's
radiance, these two passes 2.5 (the focused light).

Cost (640 x 480, the standard hemisphere's 530 k triangles, 16 spp, 512^2 texture at 8 rays
per texel = 2.1 M light rays of its own), five fresh processes on this 2-core machine shared
at a load average of 12-15: 6.4-6.8 CPU-seconds (median 6.7, Dr.Jit's threads included),
17-24 s wall (median 19.5: the process got a third of a core); 10-12 s wall in a warm
process.

Tone mapping: linear radiance is scaled so that the white plate lit straight from the lamp
(its centre, had the jelly not been there) is ``EXPOSURE`` of full white, highlights are
rolled off with an extended Reinhard curve that reaches white at ``WHITE`` times that level
(the focused picture is several times brighter than the direct light), then sRGB-encoded.
"""

from __future__ import annotations

import math
import time
from pathlib import Path
from typing import Any

import numpy as np

ELEVATION_DEG = 30.0  # the diner's eye above the table, seen from the jelly
FOV_Y_DEG = 28.0  # vertical field of view: a "normal" lens (about 45 mm on full frame)
PLATE_THICK_MM = 5.0
FILL = 0.08  # environment irradiance on a horizontal surface / the lamp's direct irradiance
EXPOSURE = 0.85  # tone-mapped level of the directly lit white plate at its centre
WHITE = 8.0  # linear level (in units of that) that maps to full white
MAX_DEPTH = 8
SAMPLER = "stratified"
SPP = 16
BAKE_RES = 512
BAKE_RAYS_PER_PX = 8

PLATE_RGB = (0.82, 0.82, 0.80)  # glazed white porcelain (diffuse albedo)
TABLE_RGB = (0.36, 0.25, 0.16)  # a warm wooden table
LAMP_RGB = (1.0, 0.93, 0.82)  # a warm white lamp
FILL_RGB = (0.80, 0.88, 1.0)  # cool room light
TINT = (0.99, 0.975, 0.95)  # agar's faint warm tint, per crossing of the jelly's surface


def _validate(vertices: Any, faces: Any, light_height_mm: float, ior: float,
              size_px: Any, spp: int) -> tuple[np.ndarray, np.ndarray, tuple[int, int]]:
    v = np.asarray(vertices, dtype=np.float64)
    f = np.asarray(faces)
    if v.ndim != 2 or v.shape[1] != 3 or len(v) < 4:
        raise ValueError(f"vertices must be an (n, 3) array of mm with n >= 4, got shape "
                         f"{v.shape}")
    if not np.all(np.isfinite(v)):
        raise ValueError("vertices contain NaN or infinite coordinates")
    if f.ndim != 2 or f.shape[1] != 3 or len(f) < 4 or not np.issubdtype(f.dtype, np.integer):
        raise ValueError(f"faces must be an (m, 3) integer array with m >= 4, got shape "
                         f"{f.shape} of {f.dtype}")
    if f.min() < 0 or f.max() >= len(v):
        raise ValueError(f"faces index vertices outside 0..{len(v) - 1}")
    span = float(np.max(v.max(0) - v.min(0)))
    if span <= 0:
        raise ValueError("the mesh is degenerate (zero size)")
    if abs(float(v[:, 2].min())) > 1e-3 * span + 1e-6:
        raise ValueError(f"the jelly's base must lie on z = 0 (lowest vertex at z = "
                         f"{v[:, 2].min():.4g} mm); pass the exported jelly.stl unchanged")
    try:
        light_height_mm, ior = float(light_height_mm), float(ior)
    except (TypeError, ValueError):
        raise ValueError(f"light_height_mm and ior must be numbers, got {light_height_mm!r} "
                         f"and {ior!r}") from None
    if not math.isfinite(light_height_mm) or light_height_mm <= float(v[:, 2].max()):
        raise ValueError(f"light_height_mm ({light_height_mm}) must be above the jelly's top "
                         f"({v[:, 2].max():.4g} mm)")
    if not math.isfinite(ior) or not 1.0 < ior <= 3.0:
        raise ValueError(f"ior must be in (1, 3], got {ior}")
    try:
        w, h = (int(s) for s in size_px)
    except (TypeError, ValueError):
        raise ValueError(f"size_px must be (width, height) in pixels, got {size_px!r}") from None
    if not (16 <= w <= 4096 and 16 <= h <= 4096):
        raise ValueError(f"size_px must be between 16 and 4096 pixels a side, got {w} x {h}")
    if not 1 <= int(spp) <= 4096:
        raise ValueError(f"spp must be in 1..4096, got {spp}")
    return v, f.astype(np.int64), (w, h)


def _plate_mesh(radius_mm: float, segments: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A flat disc at z = 0 facing up: vertices, faces, texcoords (u from -x to +x, v from the
    +y edge down, matching the caustic image's rows and columns over [-r, r]^2)."""
    rings = 6
    verts = [(0.0, 0.0)]
    for i in range(1, rings + 1):
        r = radius_mm * i / rings
        for k in range(segments):
            a = 2 * math.pi * k / segments
            verts.append((r * math.cos(a), r * math.sin(a)))
    faces = []
    for k in range(segments):
        faces.append((0, 1 + k, 1 + (k + 1) % segments))
    for i in range(1, rings):
        a0, b0 = 1 + (i - 1) * segments, 1 + i * segments
        for k in range(segments):
            k1 = (k + 1) % segments
            faces += [(a0 + k, b0 + k, b0 + k1), (a0 + k, b0 + k1, a0 + k1)]
    xy = np.asarray(verts, np.float64)
    v = np.concatenate([xy, np.zeros((len(xy), 1))], 1)
    uv = np.stack([(xy[:, 0] + radius_mm) / (2 * radius_mm),
                   (radius_mm - xy[:, 1]) / (2 * radius_mm)], 1)
    return v, np.asarray(faces, np.int64), uv


def _without_base(v: np.ndarray, f: np.ndarray) -> np.ndarray:
    """The faces that are not the jelly's base (on z = 0, facing down)."""
    a, b, c = v[f[:, 0]], v[f[:, 1]], v[f[:, 2]]
    n = np.cross(b - a, c - a)
    nz = n[:, 2] / np.maximum(np.linalg.norm(n, axis=1), 1e-300)
    eps = 1e-4 * float(np.max(v.max(0) - v.min(0))) + 1e-5
    flat = (np.abs(a[:, 2]) <= eps) & (np.abs(b[:, 2]) <= eps) & (np.abs(c[:, 2]) <= eps)
    return f[~(flat & (nz < -0.5))]


def _density(flux: np.ndarray, min_photons: float = 24.0) -> np.ndarray:
    """Photon density estimation of a light-pass image with an adaptive Gaussian kernel.

    Each texel takes the narrowest kernel (sigma from 0.6 to 12 texels) that holds at least
    ``min_photons`` photons, so the focused picture stays sharp and the sparse stray light
    under and around the jelly is smooth rather than salt noise that the jelly's lens would
    magnify. Every ray carries the same flux, so the smallest non-zero texel is one photon.
    """
    from scipy import ndimage

    positive = flux[flux > 0]
    if positive.size == 0:
        return flux
    photons = flux / float(positive.min())
    out = ndimage.gaussian_filter(flux, 12.0, mode="constant")
    for sigma in (6.0, 3.0, 1.5, 0.6):
        held = ndimage.gaussian_filter(photons, sigma, mode="constant") * (4 * math.pi * sigma**2)
        ok = held >= min_photons
        out[ok] = ndimage.gaussian_filter(flux, sigma, mode="constant")[ok]
    return out


def tonemap(rgb: np.ndarray, level: float) -> np.ndarray:
    """Linear radiance (h, w, 3) to sRGB bytes: ``level`` (the directly lit white plate's
    radiance) maps to EXPOSURE, highlights roll off to white at WHITE times it."""
    x = np.maximum(rgb, 0.0) * (EXPOSURE / level)
    # extended Reinhard on luminance (keeps hues), white point WHITE * EXPOSURE
    lum = 0.2126 * x[..., 0] + 0.7152 * x[..., 1] + 0.0722 * x[..., 2]
    w2 = (WHITE * EXPOSURE) ** 2
    scale = (1.0 + lum / w2) / (1.0 + lum)
    y = np.clip(x * scale[..., None], 0.0, 1.0)
    srgb = np.where(y <= 0.0031308, 12.92 * y, 1.055 * np.power(y, 1 / 2.4) - 0.055)
    return np.round(srgb * 255.0).astype(np.uint8)


def plate_radius_mm(vertices: np.ndarray) -> float:
    """The plate's radius for a jelly (n, 3) mm centred on the z axis: 1.75 times the
    jelly's, and at least 30 mm of rim around it."""
    r_jelly = float(np.max(np.hypot(vertices[:, 0], vertices[:, 1])))
    return max(1.75 * r_jelly, r_jelly + 30.0)


def plate_texture(vertices: np.ndarray, bake_res: int = BAKE_RES
                  ) -> tuple[tuple[float, float], tuple[int, int]]:
    """The light pass's texture over the plate: ((width, height) mm, (rows, columns)),
    centred under the jelly, as ``mitsuba_render.MeshScene.render``'s ``also`` takes it: a
    render of the design's point lamp that splats there too is the dessert's light pass
    (``bake``)."""
    side = 2.0 * plate_radius_mm(np.asarray(vertices, np.float64).reshape(-1, 3))
    return (side, side), (int(bake_res), int(bake_res))


def render_dessert(vertices: np.ndarray, faces: np.ndarray, light_height_mm: float,
                   ior: float, path: Path | str, size_px: tuple[int, int] = (640, 480),
                   seed: int = 0, spp: int = SPP, bake_res: int = BAKE_RES,
                   bake_rays_per_px: int = BAKE_RAYS_PER_PX,
                   elevation_deg: float = ELEVATION_DEG, scene: Any = None,
                   bake: Any = None) -> dict[str, Any]:
    """Render the jelly on a white plate under its lamp, seen by a diner, to ``path`` (PNG).

    vertices : (n, 3) float, millimetres -- the exported jelly (``jelly.stl`` as read back),
        base on z = 0, centred on the z axis.
    faces : (m, 3) int -- its triangles (either winding).
    light_height_mm, ior : the design's lamp height and refractive index.
    size_px : (width, height) of the picture.
    spp : camera samples per pixel; bake_res, bake_rays_per_px : the plate texture of the
        light pass (its side in texels, lamp rays per texel).
    elevation_deg : the camera's height above the table as seen from the jelly (5..90).
    scene : the jelly's ``mitsuba_render.MeshScene`` for the light pass, if one is built
        already (the verification's): its BVH is not built again.
    bake : the light pass itself, if traced already: a ``CausticRender`` of this jelly
        under a point lamp at ``light_height_mm`` whose ``also`` is the ``plate_texture``
        (the verification's render, whose light paths then serve both; ``bake_rays_per_px``
        is not used).

    Writes ``path`` atomically (a temporary file renamed). Deterministic for a given seed.
    Returns a small JSON-able dict for result.json (seconds, samples, camera).
    Raises ValueError for inputs it cannot render, saying what is wrong.
    """
    out = Path(path)
    if not out.parent.is_dir():
        raise ValueError(f"the folder for {out} does not exist; create it first")
    t0 = time.perf_counter()
    rgb, info = render_dessert_hdr(vertices, faces, light_height_mm, ior, size_px, seed=seed,
                                   spp=spp, bake_res=bake_res,
                                   bake_rays_per_px=bake_rays_per_px,
                                   elevation_deg=elevation_deg, scene=scene, bake=bake)
    from PIL import Image

    from ..images import _atomic_save

    _atomic_save(Image.fromarray(tonemap(rgb, info["plate_radiance"]), "RGB"), out)
    info.pop("plate_radiance")
    info["seconds"]["total"] = round(time.perf_counter() - t0, 3)
    return {"file": out.name, **info}


def render_dessert_hdr(vertices: np.ndarray, faces: np.ndarray, light_height_mm: float,
                       ior: float, size_px: tuple[int, int] = (640, 480), seed: int = 0,
                       spp: int = SPP, bake_res: int = BAKE_RES,
                       bake_rays_per_px: int = BAKE_RAYS_PER_PX,
                       elevation_deg: float = ELEVATION_DEG, with_jelly: bool = True,
                       scene: Any = None, bake: Any = None
                       ) -> tuple[np.ndarray, dict[str, Any]]:
    """``render_dessert``'s picture before tone mapping: (height, width, 3) float64 linear
    radiance for a lamp whose direct irradiance at the plate's centre is 1 (W/mm^2), and the
    info dict (with ``plate_radiance``, the white plate's radiance there under the lamp alone,
    the tone mapper's reference). ``with_jelly=False`` renders the same plate, table, lamp and
    camera with no jelly: the empty plate it stands on.
    """
    v, f, (width, height) = _validate(vertices, faces, light_height_mm, ior, size_px, spp)
    if not 16 <= int(bake_res) <= 4096 or not 1 <= int(bake_rays_per_px) <= 4096:
        raise ValueError("bake_res must be in 16..4096 and bake_rays_per_px in 1..4096")
    if not 5.0 <= float(elevation_deg) <= 90.0:
        raise ValueError(f"elevation_deg must be in 5..90 degrees, got {elevation_deg}")
    t0 = time.perf_counter()
    from .backend import init_mitsuba
    from .mitsuba_render import MeshScene, _make_mesh, _signed_volume

    mi = init_mitsuba()
    if scene is not None and len(scene.faces) == len(f):
        f = scene.faces  # the scene's winding: outward
    elif _signed_volume(v, f) < 0:  # the dielectric needs outward normals
        f = f[:, ::-1]
    light_z = float(light_height_mm)
    h_jelly = float(v[:, 2].max())
    r_plate = plate_radius_mm(v)
    intensity = light_z**2  # W/sr: the lamp's direct irradiance at the plate's centre is 1

    # --- 1. light pass: irradiance of the paths L S+ D on the plate ----------------------
    n_tex = int(bake_res)
    texel_mm = 2 * r_plate / n_tex
    lost = 0.0
    rays = 0
    if with_jelly:
        if bake is None:
            own = (scene if scene is not None else MeshScene(v, f, float(ior))).render(
                light_z, (2 * r_plate, 2 * r_plate), (n_tex, n_tex), int(bake_rays_per_px),
                seed=int(seed), ior=float(ior))
            texture, rays, on_plate = own.image, int(own.rays), float(own.flux_on_plate)
        else:
            shape = None if bake.also is None else bake.also.shape
            if shape != (n_tex, n_tex):
                raise ValueError(f"the light pass's texture is {shape}, not the plate's "
                                 f"{(n_tex, n_tex)}: render it over plate_texture()")
            texture = np.asarray(bake.also, np.float64)
            rays, on_plate = int(bake.rays), float(bake.flux_on_plate)
        irradiance = _density(texture) * (intensity / texel_mm**2)  # W/mm^2
        if on_plate:  # light through the jelly landing off the plate's disc
            c = (np.arange(n_tex) + 0.5) * texel_mm - r_plate
            on_disc = np.hypot(c[None, :], c[:, None]) <= r_plate
            lost = 1.0 - float(texture[on_disc].sum()) / on_plate
    else:
        irradiance = np.zeros((n_tex, n_tex))
    t_bake = time.perf_counter() - t0

    # --- 2. camera pass -------------------------------------------------------------------
    t = time.perf_counter()
    lamp = np.asarray(LAMP_RGB)
    plate_rgb = np.asarray(PLATE_RGB)
    # the lamp's light crossed the jelly's top once on its way to the plate (nearly all of it)
    tint = np.asarray(TINT)
    radiance = irradiance[..., None] * (plate_rgb * lamp * tint / math.pi)[None, None, :]
    emitter = mi.load_dict({"type": "area", "sampling_weight": 1e-6, "radiance": {
        "type": "bitmap", "bitmap": mi.Bitmap(radiance.astype(np.float32)), "raw": True,
        "filter_type": "bilinear", "wrap_mode": "clamp"}})
    white = mi.load_dict({"type": "diffuse", "reflectance": {"type": "rgb",
                                                             "value": list(PLATE_RGB)}})
    wood = mi.load_dict({"type": "diffuse", "reflectance": {"type": "rgb",
                                                            "value": list(TABLE_RGB)}})
    pv, pf, puv = _plate_mesh(r_plate, 256)
    rim_v, rim_f = _plate_edge(r_plate, 256)
    big = 40.0 * max(r_plate, light_z)
    table_v = np.array([[-big, -big, -PLATE_THICK_MM], [big, -big, -PLATE_THICK_MM],
                        [big, big, -PLATE_THICK_MM], [-big, big, -PLATE_THICK_MM]])
    table_f = np.array([[0, 1, 2], [0, 2, 3]])
    origin, target, up = _camera(r_plate, h_jelly, width / height, float(elevation_deg))
    fill_radiance = FILL * (intensity / light_z**2) / math.pi
    shapes: dict[str, Any] = {
        "plate": _make_mesh(mi, "plate", pv, pf, white, uv=puv, emitter=emitter),
        "plate_edge": _make_mesh(mi, "plate_edge", rim_v, rim_f, white),
        "table": _make_mesh(mi, "table", table_v, table_f, wood),
    }
    if with_jelly:
        jelly_bsdf = mi.load_dict({"type": "dielectric", "int_ior": float(ior),
                                   "ext_ior": 1.0, "specular_transmittance": {
                                       "type": "rgb", "value": list(TINT)}})
        shapes["jelly"] = _make_mesh(mi, "jelly", v, _without_base(v, f), jelly_bsdf)
    scene = mi.load_dict({
        "type": "scene",
        "integrator": {"type": "path", "max_depth": MAX_DEPTH, "rr_depth": 6},
        "sensor": {
            "type": "perspective", "fov": FOV_Y_DEG, "fov_axis": "y",
            "to_world": mi.ScalarTransform4f().look_at(origin=origin.tolist(),
                                                      target=target.tolist(), up=up),
            "film": {"type": "hdrfilm", "width": width, "height": height,
                     "rfilter": {"type": "gaussian"}, "pixel_format": "rgb"},
            "sampler": {"type": SAMPLER, "sample_count": int(spp)},
        },
        "lamp": {"type": "point", "position": [0.0, 0.0, light_z], "sampling_weight": 1.0,
                 "intensity": {"type": "rgb", "value": (lamp * intensity).tolist()}},
        "room": {"type": "constant", "sampling_weight": FILL, "radiance": {
            "type": "rgb", "value": (np.asarray(FILL_RGB) * fill_radiance).tolist()}},
        **shapes,
    })
    img = np.asarray(mi.render(scene, seed=int(seed), spp=int(spp)), np.float64)[..., :3]
    t_camera = time.perf_counter() - t
    info: dict[str, Any] = {
        "size_px": [width, height],
        "seconds": {"light_pass": round(t_bake, 3), "camera_pass": round(t_camera, 3)},
        "light_pass": {"integrator": "mitsuba_render.render_mesh_caustic (light tracing)",
                       "traced": ("by the verification render" if bake is not None
                                  else "for the dessert"),
                       "paths": "L S+ D", "rays": rays, "texture_px": n_tex,
                       "texel_mm": round(texel_mm, 4), "lost_fraction": round(lost, 5)},
        "camera_pass": {"integrator": "path", "spp": int(spp), "max_depth": MAX_DEPTH,
                        "sampler": SAMPLER},
        "camera_position_mm": [round(float(c), 2) for c in origin],
        "camera_target_mm": [round(float(c), 2) for c in target],
        "elevation_deg": float(elevation_deg),
        "fov_y_deg": FOV_Y_DEG,
        "plate_radius_mm": round(r_plate, 2),
        "plate_radiance": float(np.mean(plate_rgb * lamp)) / math.pi,
    }
    return img, info


def _plate_edge(r_plate: float, seg: int) -> tuple[np.ndarray, np.ndarray]:
    """The plate's edge: a vertical band from the table (z = -PLATE_THICK_MM) up to z = 0."""
    ang = 2 * math.pi * np.arange(seg) / seg
    v = np.concatenate([np.stack([r_plate * np.cos(ang), r_plate * np.sin(ang),
                                  np.full(seg, z)], 1) for z in (0.0, -PLATE_THICK_MM)])
    k = np.arange(seg)
    k1 = (k + 1) % seg
    f = np.concatenate([np.stack([k, k + seg, k1 + seg], 1), np.stack([k, k1 + seg, k1], 1)])
    return v, f


def _camera(r_plate: float, h_jelly: float, aspect: float, elevation_deg: float
            ) -> tuple[np.ndarray, np.ndarray, list[float]]:
    """Camera origin, target and up: elevation_deg above the table on the -y side (so the
    picture's +y edge, its top row, is far from the diner), at a distance where the plate
    fills about 80 % of the width and the jelly's height fits."""
    tan_y = math.tan(math.radians(FOV_Y_DEG) / 2)
    target = np.array([0.0, 0.0, 0.3 * h_jelly])
    dist = max(r_plate / (0.8 * aspect * tan_y), 1.6 * (h_jelly + r_plate) / (2 * tan_y))
    el = math.radians(elevation_deg)
    origin = target + dist * np.array([0.0, -math.cos(el), math.sin(el)])
    up = [0.0, 0.0, 1.0] if elevation_deg < 89.0 else [0.0, 1.0, 0.0]
    return origin, target, up


