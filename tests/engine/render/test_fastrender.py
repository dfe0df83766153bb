"""FastRenderer against analytic flat-slab flux, energy, focusing, finite differences."""

import numpy as np
import pytest

from worker.engine.geometry.shapes import Shape
from worker.engine.render.backend import init_mitsuba

mi = init_mitsuba()
import drjit as dr  # noqa: E402

from worker.engine.render.facetrender import FacetRenderer  # noqa: E402
from worker.engine.render.fastrender import FastRenderer  # noqa: E402

LIGHT, IOR = 300.0, 1.35


def analytic_flat_flux_in_extent(shape: Shape, extent, n=1200) -> float:
    """Flux landing in the extent from a flat top with vertical side walls: fine quadrature
    over the top (numpy)."""
    hx, hy = shape.half_extents
    xs = np.linspace(-hx, hx, n, endpoint=False) + hx / n
    x, y = np.meshgrid(xs, xs * hy / hx)
    H = shape.height_mm
    D = np.stack([x, y, np.full_like(x, H - LIGHT)], -1)
    dist = np.linalg.norm(D, axis=-1)
    ci = (LIGHT - H) / dist
    ct = np.sqrt(1 - (1 - ci**2) / IOR**2)
    rs = (ci - IOR * ct) / (ci + IOR * ct)
    rp = (IOR * ci - ct) / (IOR * ci + ct)
    T = 1 - 0.5 * (rs**2 + rp**2)
    flux = ci / dist**2 * T * (2 * hx / n) * (2 * hy / n)
    tan_t = np.sqrt(1 - ct**2) / ct
    rho = np.hypot(x, y)
    scale = 1 + H * tan_t / np.maximum(rho, 1e-12)
    X, Y = x * scale, y * scale
    # rays that reach a side wall first are totally reflected back in (mirror about the wall)
    X = np.where(np.abs(X) > hx, np.sign(X) * (2 * hx - np.abs(X)), X)
    Y = np.where(np.abs(Y) > hy, np.sign(Y) * (2 * hy - np.abs(Y)), Y)
    inside = (np.abs(X) <= extent[0] / 2) & (np.abs(Y) <= extent[1] / 2)
    return float(flux[inside].sum())


@pytest.fixture(scope="module")
def cube():
    return Shape.make("cube")


def test_flat_slab_matches_analytic_and_energy(cube):
    ext = (60.0, 60.0)
    fr = FastRenderer(cube, LIGHT, IOR, ext, (32, 32), 16, seed=1)
    img = fr.render(mi.TensorXf(np.zeros((16, 16), np.float32))).numpy()
    want = analytic_flat_flux_in_extent(cube, ext)
    assert img.sum() == pytest.approx(want, rel=0.02)
    assert img.sum() <= fr.incident_flux()
    # a 67 mm flat top covers a 60 mm extent: near uniform inside (cos^3-like falloff)
    blocks = img.reshape(8, 4, 8, 4).sum(axis=(1, 3))
    inner = blocks[1:-1, 1:-1]
    assert inner.min() > 0.8 * inner.max()
    # the outer ring also gets the light totally reflected by the side walls
    assert blocks[0, 1:-1].mean() > 1.2 * inner.mean()
    # incident flux = solid angle of the top seen from the light (rectangle formula)
    a, b, d = cube.half_extents[0], cube.half_extents[1], LIGHT - cube.height_mm
    omega = 4 * np.arcsin(a * b / np.sqrt((a * a + d * d) * (b * b + d * d)))
    assert fr.incident_flux() == pytest.approx(omega, rel=1e-3)
    # deterministic for a seed and sample set; the next call uses another jittered set
    again = fr.render(mi.TensorXf(np.zeros((16, 16), np.float32)), sample_set=0).numpy()
    np.testing.assert_allclose(img, again, rtol=1e-5, atol=1e-12)
    other = fr.render(mi.TensorXf(np.zeros((16, 16), np.float32))).numpy()
    assert not np.allclose(img, other, rtol=1e-6)
    assert other.sum() == pytest.approx(img.sum(), rel=0.01)


def _dome(ny, nx, shape, amp):
    x, y = shape.grid_xy(ny, nx)
    return (amp * np.exp(-(x**2 + y**2) / (2 * 12.0**2))).astype(np.float32)


def test_dome_focuses_and_coarse_to_fine(cube):
    fr = FastRenderer(cube, LIGHT, IOR, (60.0, 60.0), (24, 24), 16)
    flat = fr.render(mi.TensorXf(np.zeros((12, 12), np.float32))).numpy()
    dome = fr.render(mi.TensorXf(_dome(12, 12, cube, 3.0))).numpy()
    c = slice(10, 14)
    assert dome[c, c].sum() > 1.3 * flat[c, c].sum()
    dome2 = fr.render(mi.TensorXf(_dome(25, 25, cube, 3.0))).numpy()  # another grid size
    assert dome2[c, c].sum() == pytest.approx(dome[c, c].sum(), rel=0.1)
    assert dome2.sum() <= fr.incident_flux()


def test_hemisphere_energy():
    sh = Shape.make("hemisphere")
    fr = FastRenderer(sh, LIGHT, IOR, sh.default_extent(1.0), (16, 16), 8)
    img = fr.render(mi.TensorXf(np.zeros((16, 16), np.float32))).numpy()
    assert np.isfinite(img).all()
    assert 0.5 * fr.incident_flux() < img.sum() <= fr.incident_flux()


def test_rays_meeting_the_hemispheres_flank_from_inside_are_reflected_as_the_mesh_does():
    """A top rippled near the rim sends refracted rays out at the flank; the exported mesh
    under Mitsuba reflects them there (total internal reflection) back onto the plate inside
    the footprint. The fast renderer's plate window agrees with Mitsuba's only when it folds
    those rays about the flank (``flank_fold``); the fold moves light and loses none."""
    from worker.engine.checks.metrics import judged, pearson
    from worker.engine.geometry.mesh import build_jelly_mesh
    from worker.engine.render.mitsuba_render import MeshScene

    sh = Shape.make("hemisphere")
    x, y = sh.grid_xy(64, 64)
    rho = np.hypot(x, y)
    h = (5.0 * np.sin(2 * np.pi * rho / 10.0)
         * ((rho > 0.55 * sh.radius_mm) & (rho < 0.9 * sh.radius_mm))).astype(np.float32)
    mesh = build_jelly_mesh(sh, h, 192)
    ext, hw = (120.0, 120.0), (96, 96)  # the footprint and a margin
    truth = MeshScene(np.asarray(mesh.vertices), np.asarray(mesh.faces), IOR).render(
        LIGHT, ext, hw, 64, seed=1).image
    seen = {}
    for fold in (False, True):
        fr = FastRenderer(sh, LIGHT, IOR, ext, hw, 16, seed=1)
        fr.hold_in_image, fr.flank_fold = True, fold
        seen[fold] = fr.render(mi.TensorXf(h), sample_set=0).numpy().astype(np.float64)
    r = {k: pearson(judged(v), judged(truth)) for k, v in seen.items()}
    assert r[True] > 0.98 and r[True] > r[False] + 0.03, r
    assert seen[True].sum() == pytest.approx(seen[False].sum(), rel=1e-4)
    assert not np.allclose(seen[True], seen[False])


@pytest.mark.parametrize("facets", [False, True], ids=["smooth", "facets"])
def test_gradient_matches_finite_differences(cube, facets):
    if facets:  # the exported mesh's flat facets (24 vertices a side) over the same heights
        fr = FacetRenderer(cube, LIGHT, IOR, (60.0, 60.0), (16, 16), 64, 24, seed=3)
    else:
        fr = FastRenderer(cube, LIGHT, IOR, (60.0, 60.0), (16, 16), 64, seed=3)
    h0 = _dome(8, 8, cube, 2.0)
    r, cc = np.meshgrid(np.arange(16), np.arange(16), indexing="ij")
    wimg = mi.TensorXf(np.exp(-((r - 5.0) ** 2 + (cc - 9.0) ** 2) / 18.0).astype(np.float32))

    def loss(hn):
        return dr.sum(fr.render(hn, sample_set=0) * wimg, axis=None)

    h = mi.TensorXf(h0)
    dr.enable_grad(h)
    lv = loss(h)
    dr.backward(lv)
    grad = dr.grad(h).numpy()
    eps = 0.05
    for i, j in ((2, 5), (3, 3), (4, 4)):
        hp, hm = h0.copy(), h0.copy()
        hp[i, j] += eps
        hm[i, j] -= eps
        fd = (loss(mi.TensorXf(hp)).numpy().item() - loss(mi.TensorXf(hm)).numpy().item()) \
            / (2 * eps)
        assert grad[i, j] == pytest.approx(fd, rel=0.05), (i, j, grad[i, j], fd)


@pytest.mark.parametrize("kind", ["hemisphere", "cube", "half_cylinder", "rectangular_prism"])
def test_device_geometry_is_the_shapes_top_and_fade(kind):
    """The renderer places its samples on the device every call; the geometry it computes
    there is the shape's own top and fade (and their slopes, by finite differences)."""
    from worker.engine.render.fastrender import _dr_ops, _top_terms

    shape = Shape.make(kind)
    hx, hy = shape.half_extents
    rng = np.random.default_rng(3)
    x, y = rng.uniform(-hx, hx, 4000), rng.uniform(-hy, hy, 4000)
    keep = shape.contains(x, y) & (shape.boundary_distance(x, y) > 0.5)
    x, y = x[keep], y[keep]
    z0, _ = shape.top(x, y)
    host = _top_terms(shape, x, y)
    dev = [np.asarray(t, np.float64) * np.ones_like(x) for t in _top_terms(
        shape, mi.Float(x.astype(np.float32)), mi.Float(y.astype(np.float32)), _dr_ops(dr))]
    np.testing.assert_allclose(host[0], z0, atol=1e-9)
    np.testing.assert_allclose(host[3], shape.fade(x, y), atol=1e-12)
    for a, b in zip(host, dev):
        np.testing.assert_allclose(b, a, rtol=1e-3, atol=2e-3)
    e = 1e-4  # slopes of z0 and of fade against central differences
    for k, (dx, dy) in ((1, (e, 0.0)), (2, (0.0, e))):
        fd = (shape.top(x + dx, y + dy)[0] - shape.top(x - dx, y - dy)[0]) / (2 * e)
        np.testing.assert_allclose(host[k], fd, rtol=1e-4, atol=1e-4)
    for k, (dx, dy) in ((4, (e, 0.0)), (5, (0.0, e))):
        fd = (shape.fade(x + dx, y + dy) - shape.fade(x - dx, y - dy)) / (2 * e)
        np.testing.assert_allclose(host[k], fd, rtol=1e-3, atol=1e-3)


def test_every_call_renders_fresh_samples_and_sets_repeat():
    """An optimiser must not be able to fit the heightmap to fixed rays: successive renders of
    the same heights differ (fresh jitter each call) but have the same mean, and an explicit
    sample set renders the same image every time."""
    shape = Shape.make("cube", (30.0,))
    fr = FastRenderer(shape, LIGHT, IOR, (30.0, 30.0), (32, 32), 4, seed=2)
    h = mi.TensorXf(np.asarray(np.random.default_rng(0).normal(0, 0.3, (16, 16)), np.float32))
    imgs = [np.asarray(fr.render(h).numpy(), np.float64) for _ in range(6)]
    assert all(not np.array_equal(imgs[0], im) for im in imgs[1:])
    sums = np.array([im.sum() for im in imgs])
    assert np.ptp(sums) < 0.02 * sums.mean()
    a = fr.render(h, sample_set=7).numpy()
    b = fr.render(h, sample_set=7).numpy()
    assert np.allclose(a, b, rtol=1e-5, atol=1e-12)  # atomic splats: up to the sums' order
