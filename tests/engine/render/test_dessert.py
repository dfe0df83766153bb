"""The picture of the dessert: real Mitsuba renders at tiny resolution, asserting properties."""

from __future__ import annotations

import math

import numpy as np
import pytest
import trimesh
from PIL import Image

mitsuba = pytest.importorskip("mitsuba")

from worker.engine.render.backend import BackendError, init_mitsuba  # noqa: E402

try:
    init_mitsuba()
except BackendError as exc:  # pragma: no cover - no usable LLVM / GPU
    pytest.skip(f"no Mitsuba backend: {exc}", allow_module_level=True)

from worker.engine.render import dessert  # noqa: E402
from worker.engine.render.dessert import render_dessert, render_dessert_hdr  # noqa: E402

LIGHT = 300.0
IOR = 1.35
HALF = 10.0  # a 20 x 20 mm column
HEIGHT = 40.0
# A converging top: a ray at radius r (nearly parallel light from the lamp) refracted by a
# surface of slope n/(n-1) * k r / d lands at r (1 - k) after a depth d (small angles), so
# k = 0.6 squeezes the column's light into 40 % of its width: about 6x the irradiance.
K, DEPTH = 0.6, 38.0
CURV = IOR / (IOR - 1) * K / (2 * DEPTH)
SMALL = dict(size_px=(96, 72), spp=4, bake_res=128, bake_rays_per_px=8)


def column(top, n: int = 33) -> trimesh.Trimesh:
    """Closed mesh: base on z = 0, vertical walls, top z = top(x, y) on an n x n grid."""
    xs, ys = np.linspace(-HALF, HALF, n), np.linspace(HALF, -HALF, n)
    x, y = np.meshgrid(xs, ys)
    vt = np.stack([x.ravel(), y.ravel(), top(x, y).ravel()], 1)
    vb = vt.copy()
    vb[:, 2] = 0.0
    vid = np.arange(n * n).reshape(n, n)
    a, b = vid[:-1, :-1].ravel(), vid[1:, :-1].ravel()
    c, d = vid[1:, 1:].ravel(), vid[:-1, 1:].ravel()
    top_f = np.concatenate([np.stack([a, b, c], 1), np.stack([a, c, d], 1)])
    loop = np.concatenate([vid[0, :], vid[1:, -1], vid[-1, -2::-1], vid[-2:0:-1, 0]])
    p, q = loop, np.roll(loop, -1)
    walls = np.concatenate([np.stack([p, q, q + n * n], 1),
                            np.stack([p, q + n * n, p + n * n], 1)])
    mesh = trimesh.Trimesh(np.concatenate([vt, vb]),
                           np.concatenate([top_f, top_f[:, ::-1] + n * n, walls]), process=True)
    trimesh.repair.fix_normals(mesh)
    assert mesh.is_watertight
    return mesh


@pytest.fixture(scope="module")
def lens() -> trimesh.Trimesh:
    return column(lambda x, y: HEIGHT - CURV * (x**2 + y**2))


@pytest.fixture(scope="module")
def slab() -> trimesh.Trimesh:
    return column(lambda x, y: np.full_like(x, HEIGHT - 3.0))


def luminance(rgb: np.ndarray) -> np.ndarray:
    return 0.2126 * rgb[..., 0] + 0.7152 * rgb[..., 1] + 0.0722 * rgb[..., 2]


def centre(img: np.ndarray, frac: float = 0.05) -> np.ndarray:
    h, w = img.shape[:2]
    dh, dw = max(1, round(h * frac)), max(1, round(w * frac))
    return img[h // 2 - dh:h // 2 + dh, w // 2 - dw:w // 2 + dw]


def test_png_has_the_requested_size_and_result(tmp_path, slab):
    out = tmp_path / "dessert.png"
    res = render_dessert(slab.vertices, slab.faces, LIGHT, IOR, out, **SMALL)
    with Image.open(out) as im:
        assert im.size == (96, 72) and im.mode == "RGB"
        px = np.asarray(im, np.float64)
    assert px.std() > 5  # a picture, not a blank
    assert sorted(p.name for p in tmp_path.iterdir()) == ["dessert.png"]  # no temp file left
    assert res["file"] == "dessert.png" and res["size_px"] == [96, 72]
    assert res["camera_pass"]["spp"] == 4 and res["light_pass"]["rays"] >= 128 * 128 * 8
    assert set(res["seconds"]) == {"light_pass", "camera_pass", "total"}
    # the diner: about 30 degrees above the table, on the -y side, a plate's width away
    cam, tgt = np.array(res["camera_position_mm"]), np.array(res["camera_target_mm"])
    d = cam - tgt
    assert math.degrees(math.atan2(d[2], math.hypot(d[0], d[1]))) == pytest.approx(30, abs=1)
    assert d[1] < 0 and 150 < np.linalg.norm(d) < 1500


def test_focusing_top_concentrates_light_on_the_plate(lens, slab):
    """Seen from straight above (near the lamp), a jelly shows the plate under it lit by its
    caustic: the converging top's picture is several times brighter than a flat top's. A
    render without the light pass (ptracer + path alone) shows both nearly black."""
    kw = dict(SMALL, elevation_deg=90.0)
    lit_lens, _ = render_dessert_hdr(lens.vertices, lens.faces, LIGHT, IOR, **kw)
    lit_slab, info = render_dessert_hdr(slab.vertices, slab.faces, LIGHT, IOR, **kw)
    ref = info["plate_radiance"]  # the bare plate's radiance under the lamp
    flat = luminance(centre(lit_slab)).mean() / ref
    focused = luminance(centre(lit_lens)).mean() / ref
    # a flat top passes the lamp's light at normal incidence, (1 - R) = 0.98 of it, and the
    # plate's radiance out again, 0.98 / n^2 (the plate is wet: only the light within the
    # critical angle leaves, spread over the whole hemisphere), so 0.53, plus the light the
    # top returns to the plate by total internal reflection (the first of it: 0.16)
    assert 0.45 < flat < 1.0
    assert focused > 2.5 * flat


def project(info: dict, p: np.ndarray, size_px: tuple[int, int]) -> tuple[float, float]:
    """(row, column) in pixels of the point p (mm) for the pinhole camera in ``info``."""
    w, h = size_px
    cam, tgt = np.array(info["camera_position_mm"]), np.array(info["camera_target_mm"])
    fwd = (tgt - cam) / np.linalg.norm(tgt - cam)
    up = np.array([0.0, 0.0, 1.0]) - fwd[2] * fwd
    up /= np.linalg.norm(up)
    right = np.cross(fwd, up)
    d = np.asarray(p, np.float64) - cam
    t = math.tan(math.radians(info["fov_y_deg"]) / 2)
    y, x = (d @ up) / (d @ fwd) / t, (d @ right) / (d @ fwd) / (t * w / h)
    return h / 2 * (1 - y) - 0.5, w / 2 * (1 + x) - 0.5


def test_jelly_is_visible_against_the_empty_plate(lens):
    """Where the jelly is, the picture differs from the empty plate's; elsewhere it does not
    (beyond noise): the jelly is in the picture, where it stands."""
    with_j, info = render_dessert_hdr(lens.vertices, lens.faces, LIGHT, IOR, **SMALL)
    empty, _ = render_dessert_hdr(lens.vertices, lens.faces, LIGHT, IOR, with_jelly=False,
                                  **SMALL)
    a = dessert.tonemap(with_j, info["plate_radiance"]).astype(np.float64)
    b = dessert.tonemap(empty, info["plate_radiance"]).astype(np.float64)
    changed = np.abs(a - b).mean(axis=2) > 10  # of 255
    lo, hi = lens.bounds
    corners = [(x, y, z) for x in (lo[0], hi[0]) for y in (lo[1], hi[1]) for z in (0, hi[2])]
    rc = np.array([project(info, c, SMALL["size_px"]) for c in corners])
    r0, c0 = np.floor(rc.min(0)).astype(int)
    r1, c1 = np.ceil(rc.max(0)).astype(int) + 1
    inside = np.zeros_like(changed)
    inside[r0:r1, c0:c1] = True
    assert changed[inside].mean() > 0.2
    near = np.zeros_like(changed)
    near[max(0, r0 - 3):r1 + 3, max(0, c0 - 3):c1 + 3] = True
    assert changed[~near].mean() < 0.01


def test_direct_light_on_the_plate_is_counted_once(lens):
    """The bare plate away from the jelly: radiance rho / pi (I cos / r^2 + fill) exactly
    once (the lamp's light is in the camera pass only; the light pass holds only light
    that went through the jelly)."""
    img, info = render_dessert_hdr(lens.vertices, lens.faces, LIGHT, IOR, with_jelly=False,
                                   size_px=(96, 72), spp=16, bake_res=64, bake_rays_per_px=1)
    r_plate = info["plate_radius_mm"]
    checked = 0
    for y in (-0.75 * r_plate, -0.55 * r_plate, 0.75 * r_plate):  # near and far side, x = 0
        row, col = project(info, (0.0, y, 0.0), (96, 72))
        assert col == pytest.approx(47.5)
        row = int(round(row))
        got = luminance(img[row - 1:row + 2, 47:49]).mean()
        # exact for the pixel's centre; the 3 x 2 px window averages over a few mm
        assert got == pytest.approx(plate_radiance_want(0.0, y), rel=0.06), y
        checked += 1
    assert checked == 3


def plate_radiance_want(x: float, y: float) -> float:
    """Luminance of the bare white plate at (x, y, 0): rho / pi (I cos / r^2 + fill)."""
    r = math.sqrt(x * x + y * y + LIGHT * LIGHT)
    lamp = LIGHT**2 * LIGHT / r**3  # I = LIGHT^2 W/sr, so 1 W/mm^2 at the plate's centre
    rho = np.array(dessert.PLATE_RGB)
    return float(luminance(rho / math.pi * (np.array(dessert.LAMP_RGB) * lamp
                                            + np.array(dessert.FILL_RGB) * dessert.FILL)))


def test_caustic_lies_under_the_jelly_not_mirrored(lens):
    """The light pass's texture is laid on the plate the right way round: a jelly standing off
    the axis at (+24, +14) mm focuses its light under itself, and the plate at the three
    mirror images of that spot shows only the lamp's direct light."""
    moved = lens.copy()
    moved.apply_translation((24.0, 14.0, 0.0))
    size = (96, 72)
    img, info = render_dessert_hdr(moved.vertices, moved.faces, LIGHT, IOR, size_px=size,
                                   spp=8, bake_res=128, bake_rays_per_px=8)
    for x, y in ((-24.0, 14.0), (24.0, -14.0), (-24.0, -14.0)):
        row, col = (int(round(c)) for c in project(info, (x, y, 0.0), size))
        got = luminance(img[row - 1:row + 2, col - 1:col + 2]).mean()
        assert got == pytest.approx(plate_radiance_want(x, y), rel=0.08), (x, y)


@pytest.mark.parametrize("change, message", [
    (dict(vertices=np.zeros((5, 2))), "vertices must be an"),
    (dict(vertices="nan"), "NaN"),
    (dict(faces=np.zeros((4, 3))), "faces must be an"),
    (dict(faces="big"), "outside"),
    (dict(vertices="lifted"), "base must lie on z = 0"),
    (dict(light_height_mm=30.0), "above the jelly's top"),
    (dict(ior=0.9), "ior must be"),
    (dict(ior=None), "must be numbers"),
    (dict(size_px=(8, 8)), "between 16 and 4096"),
    (dict(size_px="big"), "size_px must be"),
    (dict(spp=0), "spp must be"),
    (dict(elevation_deg=95), "elevation_deg"),
    (dict(path="missing"), "does not exist"),
])
def test_bad_inputs_raise_value_error(tmp_path, slab, change, message):
    args = dict(vertices=np.array(slab.vertices), faces=np.array(slab.faces),
                light_height_mm=LIGHT, ior=IOR, path=tmp_path / "dessert.png", size_px=(32, 24),
                spp=1)
    for k, v in change.items():
        if not isinstance(v, str) or k in ("size_px",):
            args[k] = v
        elif v == "nan":
            args["vertices"][0, 0] = np.nan
        elif v == "lifted":
            args["vertices"] = args["vertices"] + [0, 0, 5]
        elif v == "big":
            args["faces"] = args["faces"].copy()
            args["faces"][0, 0] = len(args["vertices"])
        elif v == "missing":
            args["path"] = tmp_path / "no" / "such" / "dessert.png"
    with pytest.raises(ValueError, match=message):
        render_dessert(**args)
    assert not (tmp_path / "dessert.png").exists()


def test_the_verification_render_can_be_the_light_pass(lens):
    """A render of the jelly that splats on ``plate_texture`` too (the design's verification)
    stands in for the dessert's own light pass: the same picture within the photons' noise,
    its rays counted; a texture of another size is refused."""
    from worker.engine.render.mitsuba_render import MeshScene

    v, f = np.asarray(lens.vertices), np.asarray(lens.faces)
    scene = MeshScene(v, f, IOR)
    kw = dict(SMALL, elevation_deg=90.0, scene=scene)
    own, info_own = render_dessert_hdr(v, f, LIGHT, IOR, **kw)
    n = SMALL["bake_res"]
    verify = scene.render(LIGHT, (30.0, 30.0), (32, 32), 64, seed=9,
                          also=dessert.plate_texture(v, n))
    shared, info = render_dessert_hdr(v, f, LIGHT, IOR, bake=verify, **kw)
    assert info["light_pass"]["traced"] == "by the verification render"
    assert info_own["light_pass"]["traced"] == "for the dessert"
    assert info["light_pass"]["rays"] == verify.rays
    a, b = luminance(centre(own)), luminance(centre(shared))
    assert abs(b.mean() / a.mean() - 1.0) < 0.05
    assert np.corrcoef(a.ravel(), b.ravel())[0, 1] > 0.9
    with pytest.raises(ValueError, match="plate_texture"):
        render_dessert_hdr(v, f, LIGHT, IOR, bake=scene.render(
            LIGHT, (30.0, 30.0), (32, 32), 4, seed=9, also=dessert.plate_texture(v, n // 2)),
            **kw)
