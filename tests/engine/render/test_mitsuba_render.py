"""Real Mitsuba light tracing of simple jellies: slab, lens, wedges, differentiable renderer."""

from __future__ import annotations

import math

import numpy as np
import pytest
import trimesh
from scipy import ndimage

mitsuba = pytest.importorskip("mitsuba")

from worker.engine.render.backend import BackendError, init_mitsuba  # noqa: E402

try:
    mi = init_mitsuba()
except BackendError as exc:  # pragma: no cover - no usable LLVM / GPU
    pytest.skip(f"no Mitsuba backend: {exc}", allow_module_level=True)

import drjit as dr  # noqa: E402

from worker.engine.geometry.shapes import Shape  # noqa: E402
from worker.engine.render.mitsuba_render import MitsubaRenderer, render_mesh_caustic  # noqa: E402

LIGHT = 300.0
IOR = 1.35


def heightfield_solid(top, half_x: float, half_y: float, n: int) -> trimesh.Trimesh:
    """Closed mesh: base on z = 0, vertical walls, top z = top(x, y) on an n x n grid."""
    xs, ys = np.linspace(-half_x, half_x, n), np.linspace(half_y, -half_y, n)
    x, y = np.meshgrid(xs, ys)
    z = top(x, y)
    vt = np.stack([x.ravel(), y.ravel(), z.ravel()], 1)
    vb = vt.copy()
    vb[:, 2] = 0.0
    v = np.concatenate([vt, vb])
    vid = np.arange(n * n).reshape(n, n)
    a, b = vid[:-1, :-1].ravel(), vid[1:, :-1].ravel()
    c, d = vid[1:, 1:].ravel(), vid[:-1, 1:].ravel()
    top_f = np.concatenate([np.stack([a, b, c], 1), np.stack([a, c, d], 1)])
    bot_f = top_f[:, ::-1] + n * n
    loop = np.concatenate([vid[0, :], vid[1:, -1], vid[-1, -2::-1], vid[-2:0:-1, 0]])
    p, q = loop, np.roll(loop, -1)
    walls = np.concatenate([np.stack([p, q, q + n * n], 1), np.stack([p, q + n * n, p + n * n], 1)])
    mesh = trimesh.Trimesh(v, np.concatenate([top_f, bot_f, walls]), process=True)
    trimesh.repair.fix_normals(mesh)
    assert mesh.is_watertight
    return mesh


def box(w: float, d: float, h: float) -> trimesh.Trimesh:
    m = trimesh.creation.box(extents=(w, d, h))
    m.apply_translation((0, 0, h / 2))
    return m


def fresnel_t(ci: np.ndarray, n: float) -> np.ndarray:
    si = np.sqrt(np.maximum(0.0, 1 - ci**2))
    ct = np.sqrt(1 - (si / n) ** 2)
    rs = ((ci - n * ct) / (ci + n * ct)) ** 2
    rp = ((n * ci - ct) / (n * ci + ct)) ** 2
    return 1 - 0.5 * (rs + rp)


def analytic_slab_flux(light: float, thick: float, n: float, ex: float, ey: float) -> float:
    """Flux (W, 1 W/sr light) landing in the centred ex x ey rectangle under a flat slab."""
    th = np.linspace(0, 1.2, 200001)
    rho = (light - thick) * np.tan(th) + thick * np.tan(np.arcsin(np.sin(th) / n))
    m = 400
    xs = -ex / 2 + (np.arange(m) + 0.5) * ex / m
    ys = -ey / 2 + (np.arange(m) + 0.5) * ey / m
    p = np.hypot(*np.meshgrid(xs, ys))
    t = np.interp(p, rho, th)
    drho = np.interp(p, rho, np.gradient(rho, th))
    irr = fresnel_t(np.cos(t), n) * np.sin(t) / p / drho  # W / mm^2
    return float(irr.sum() * (ex / m) * (ey / m))


def centroid(img: np.ndarray) -> tuple[float, float]:
    r, c = np.indices(img.shape)
    return float((img * r).sum() / img.sum()), float((img * c).sum() / img.sum())


def test_flat_slab_matches_analytic_flux_and_is_uniform():
    m = box(60, 60, 30)
    r = render_mesh_caustic(m.vertices, m.faces, LIGHT, IOR, (30, 30), (32, 32), 64, seed=3)
    want = analytic_slab_flux(LIGHT, 30.0, IOR, 30, 30)
    assert r.flux_in_extent == pytest.approx(want, rel=0.02)
    assert r.image.shape == (32, 32) and r.image.dtype == np.float64
    blocks = r.image.reshape(8, 4, 8, 4).sum(axis=(1, 3))
    assert np.abs(blocks / blocks.mean() - 1).max() < 0.15
    # energy: what lands in the extent <= what lands on the plate <= what hits the jelly
    assert 0 < r.flux_in_extent <= r.flux_on_plate <= r.incident_flux
    # the light sees the top face: its solid angle is the incident flux for 1 W/sr
    a, d = 30.0, LIGHT - 30.0
    omega = 4 * math.atan(a * a / (d * math.sqrt(2 * a * a + d * d)))
    assert r.incident_flux == pytest.approx(omega, rel=0.01)
    assert r.flux_on_plate > 0.9 * r.incident_flux  # ~Fresnel-transmitted share
    assert r.rays >= 64 * 32 * 32
    # every ray carries ray_flux: the fluxes are whole numbers of rays, at most all of them
    for flux in (r.incident_flux, r.flux_on_plate):
        n = flux / r.ray_flux
        assert abs(n - round(n)) < 1e-3 * n and 0 < n <= r.rays
    again = render_mesh_caustic(m.vertices, m.faces, LIGHT, IOR, (30, 30), (32, 32), 64, seed=3)
    np.testing.assert_array_equal(again.image, r.image)


def test_convex_lens_concentrates_light_where_geometry_predicts():
    slab_t, rs, ap, x0 = 40.0, 20.0, 12.0, 6.0
    cap = rs - math.sqrt(rs * rs - ap * ap)

    def top(x, y):
        rr = (x - x0) ** 2 + y**2
        return slab_t + np.where(rr < ap * ap,
                                 np.sqrt(np.maximum(rs * rs - rr, 0)) - (rs - cap), 0.0)

    lens = heightfield_solid(top, 30, 30, 161)
    ext, hw = (30.0, 30.0), (48, 48)
    r = render_mesh_caustic(lens.vertices, lens.faces, LIGHT, IOR, ext, hw, 32, seed=1)
    s = box(60, 60, slab_t)
    f = render_mesh_caustic(s.vertices, s.faces, LIGHT, IOR, ext, hw, 32, seed=1)
    blur = ndimage.gaussian_filter(r.image, 1.0)
    flat = ndimage.gaussian_filter(f.image, 1.0)
    assert blur.max() / blur.mean() > 4 * flat.max() / flat.mean()
    # the spot is centred on the line from the light through the centre of curvature
    zc = slab_t + cap - rs
    want_x = x0 * LIGHT / (LIGHT - zc)
    spot = np.where(blur > 0.5 * blur.max(), blur, 0.0)
    row, col = centroid(spot)
    px = ext[0] / hw[1]
    assert -ext[0] / 2 + (col + 0.5) * px == pytest.approx(want_x, abs=1.0)
    assert ext[1] / 2 - (row + 0.5) * px == pytest.approx(0.0, abs=1.0)


def test_image_orientation_of_tilted_tops():
    s = 0.3
    flat = box(30, 30, 30)
    wx = heightfield_solid(lambda x, y: 30 + s * x, 15, 15, 9)  # thicker at +x
    wy = heightfield_solid(lambda x, y: 30 + s * y, 15, 15, 9)  # thicker at +y
    ext, hw = (60.0, 60.0), (32, 32)
    imgs = [render_mesh_caustic(m.vertices, m.faces, LIGHT, IOR, ext, hw, 16, seed=2).image
            for m in (flat, wx, wy)]
    (r0, c0), (rx, cx), (ry, cy) = (centroid(i) for i in imgs)
    assert cx > c0 + 0.5 and abs(rx - r0) < 0.2  # toward +x: higher column indices
    assert ry < r0 - 0.5 and abs(cy - c0) < 0.2  # toward +y: toward row 0


def test_differentiable_renderer_matches_verification_on_flat_slab():
    shape = Shape.make("cube", (30.0,))
    ext, hw = (60.0, 60.0), (32, 32)
    ren = MitsubaRenderer(shape, LIGHT, IOR, ext, hw, spp=32, mesh_res=32, seed=4)
    h = mi.TensorXf(np.zeros((24, 24), np.float32))
    dr.enable_grad(h)
    img = ren.render(h)
    assert tuple(img.shape) == hw
    m = box(30, 30, 30)
    ref = render_mesh_caustic(m.vertices, m.faces, LIGHT, IOR, ext, hw, 32, seed=4)
    a = ndimage.gaussian_filter(img.numpy().astype(np.float64), 1.5)
    b = ndimage.gaussian_filter(ref.image, 1.5)
    assert np.corrcoef(a.ravel(), b.ravel())[0, 1] > 0.9
    assert a.sum() == pytest.approx(b.sum(), rel=0.05)
    assert ren.incident_flux() == pytest.approx(ref.incident_flux, rel=0.02)
    dr.backward(dr.sum(dr.square(img.array)) * 1e6)
    g = h.grad.numpy()
    assert np.isfinite(g).all() and np.abs(g).max() > 0


def test_one_scene_renders_every_lamp_and_ior_as_a_fresh_one():
    """The tolerance cases share the jelly's scene: changing the ior or moving the lamp on it
    gives what a scene built for that case gives, and the ior change takes effect."""
    from worker.engine.render.mitsuba_render import MeshScene

    lens = heightfield_solid(lambda x, y: 20 + 10 * np.exp(-(x**2 + y**2) / 60.0), 15, 15, 33)
    v, f = np.asarray(lens.vertices), np.asarray(lens.faces)
    ext, hw = (40.0, 40.0), (32, 32)
    scene = MeshScene(v, f, IOR)
    nominal = scene.render(LIGHT, ext, hw, 16, seed=5).image
    denser = scene.render(LIGHT, ext, hw, 16, seed=5, ior=IOR + 0.1).image
    fresh = MeshScene(v, f, IOR + 0.1).render(LIGHT, ext, hw, 16, seed=5).image
    assert np.allclose(denser, fresh, rtol=1e-5, atol=1e-12)
    assert not np.allclose(denser, nominal, rtol=1e-3)  # the lens focuses closer
    # (the splats are atomic adds across threads: equal up to the order of the sums)
    back = scene.render(LIGHT, ext, hw, 16, seed=5, ior=IOR).image
    assert np.allclose(back, nominal, rtol=1e-5, atol=1e-12)
    # the lamp 5 mm off axis is the jelly 5 mm the other way under a lamp on the axis,
    # with the picture staying under the jelly
    moved = scene.render(LIGHT, ext, hw, 16, seed=5, light_offset_mm=(5.0, 0.0)).image
    shifted = MeshScene(v - np.array([5.0, 0.0, 0.0]), f, IOR)
    ref = shifted.render(LIGHT, ext, hw, 16, seed=5).image
    # (that scene's picture window is centred on the lamp's axis: shift it back by 5 mm)
    px = ext[0] / hw[1]
    ref = ndimage.shift(ref, (0.0, 5.0 / px), order=1)
    a, b = ndimage.gaussian_filter(moved, 1.0), ndimage.gaussian_filter(ref, 1.0)
    assert np.corrcoef(a[:, 6:-6].ravel(), b[:, 6:-6].ravel())[0, 1] > 0.95
    far = scene.render(LIGHT, ext, hw, 16, seed=5, light_offset_mm=(20.0, 0.0)).image
    (r0, c0), (r1, c1) = centroid(nominal), centroid(far)
    # the lamp 20 mm to +x: the focus 20 mm below the lens moves about 20 * 20 / 280 mm
    # (1.4 mm, 1.1 px) to -x
    assert c1 < c0 - 0.5 and abs(r1 - r0) < 0.2


def test_a_second_picture_takes_the_same_light_paths():
    """``render(also=)`` splats every landing on a second square too: the render's own
    picture is unchanged, and the second is what a render over that square with as many
    rays (the same stratified paths) gives."""
    from worker.engine.render.mitsuba_render import MeshScene

    lens = heightfield_solid(lambda x, y: 20 + 10 * np.exp(-(x**2 + y**2) / 60.0), 15, 15, 33)
    scene = MeshScene(np.asarray(lens.vertices), np.asarray(lens.faces), IOR)
    plain = scene.render(LIGHT, (20.0, 20.0), (32, 32), 16, seed=3)
    both = scene.render(LIGHT, (20.0, 20.0), (32, 32), 16, seed=3, also=((90.0, 90.0), (64, 64)))
    alone = scene.render(LIGHT, (90.0, 90.0), (64, 64), 4, seed=3)  # 16 x 32^2 = 4 x 64^2
    assert plain.also is None and both.also.shape == (64, 64)
    assert np.allclose(both.image, plain.image, rtol=1e-5, atol=1e-12)
    assert np.allclose(both.also, alone.image, rtol=1e-5, atol=1e-12)
    assert alone.image.sum() > 1.05 * plain.image.sum()  # the wider square holds more light
