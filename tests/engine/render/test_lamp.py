"""A lamp of a size: the disk emitter of the verification and of the fast renderer, checked
against physics (a disk lamp is the point lamps over its disk averaged; it blurs a focal spot
by D z / ((H - z) n)). The alignment the tolerance report compares after: test_align.py."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy import ndimage

pytest.importorskip("mitsuba")

from worker.engine.render.backend import BackendError, init_mitsuba  # noqa: E402

try:
    mi = init_mitsuba()
except BackendError as exc:  # pragma: no cover - no usable LLVM / GPU
    pytest.skip(f"no Mitsuba backend: {exc}", allow_module_level=True)

from tests.engine.render.test_mitsuba_render import heightfield_solid  # noqa: E402
from worker.engine.render.mitsuba_render import MeshScene  # noqa: E402

H, N = 300.0, 1.35
SLAB = 40.0


def focusing_lens(ap: float = 4.0):
    """A slab SLAB mm thick with a spherical cap that focuses the point lamp at (0, 0, H)
    onto the plate: one refracting surface, n / z_i + 1 / z_o = (n - 1) / R."""
    R = (N - 1) / (N / SLAB + 1 / (H - SLAB))
    cap = R - math.sqrt(R * R - ap * ap)

    def top(x, y):
        rr = x**2 + y**2
        return SLAB + np.where(rr < ap * ap, np.sqrt(np.maximum(R * R - rr, 0)) - (R - cap), 0.0)

    lens = heightfield_solid(top, 8, 8, 257)
    return np.asarray(lens.vertices), np.asarray(lens.faces)


def spot_variance(img: np.ndarray, px_mm: float) -> float:
    """Second moment (mm^2) of the bright spot about its centroid."""
    w = np.where(img > 0.02 * img.max(), img, 0.0)
    r, c = np.mgrid[0:img.shape[0], 0:img.shape[1]]
    m = w.sum()
    cr, cc = (w * r).sum() / m, (w * c).sum() / m
    return float((w * ((r - cr) ** 2 + (c - cc) ** 2)).sum() / m) * px_mm**2


def test_disk_lamp_blurs_a_focal_spot_by_the_formula():
    """A disk lamp of diameter D images through the lens to a disk of diameter
    b = D z / ((H - z) n) on the plate (the lens's magnification), so the spot's second
    moment grows by that disk's, b^2 / 8; the flux stays the point lamp's (same intensity)."""
    v, f = focusing_lens()
    scene = MeshScene(v, f, N)
    ext, hw = (6.0, 6.0), (96, 96)
    px = ext[0] / hw[1]
    point = scene.render(H, ext, hw, 64, seed=1)
    same = scene.render(H, ext, hw, 64, seed=1, lamp_diameter_mm=0.0)
    np.testing.assert_allclose(same.image, point.image, rtol=1e-5, atol=1e-12)
    disk = scene.render(H, ext, hw, 64, seed=1, lamp_diameter_mm=10.0)
    b = 10.0 * SLAB / ((H - SLAB) * N)  # 1.14 mm
    grown = spot_variance(disk.image, px) - spot_variance(point.image, px)
    assert grown == pytest.approx(b * b / 8.0, rel=0.1)
    assert disk.image.sum() == pytest.approx(point.image.sum(), rel=0.02)
    assert disk.image.max() < 0.5 * point.image.max()


def test_disk_lamp_is_the_point_lamps_over_its_disk_averaged():
    """Every point of the disk emits equally in every direction: the disk's caustic is the
    mean of point-lamp caustics from points spread evenly over its area (a sunflower)."""
    scene = MeshScene(*focusing_lens(), N)
    ext, hw = (6.0, 6.0), (48, 48)
    D, n_pts = 8.0, 37
    disk = scene.render(H, ext, hw, 64, seed=2, lamp_diameter_mm=D).image
    golden = math.pi * (3.0 - math.sqrt(5.0))
    pts = [(0.5 * D * math.sqrt((i + 0.5) / n_pts) * math.cos(i * golden),
            0.5 * D * math.sqrt((i + 0.5) / n_pts) * math.sin(i * golden)) for i in range(n_pts)]
    mean = np.mean([scene.render(H, ext, hw, 16, seed=3 + i, light_offset_mm=o).image
                    for i, o in enumerate(pts)], axis=0)
    point = scene.render(H, ext, hw, 64, seed=2).image
    a, b = ndimage.gaussian_filter(disk, 1.0), ndimage.gaussian_filter(mean, 1.0)
    c = ndimage.gaussian_filter(point, 1.0)
    r_disk = np.corrcoef(a.ravel(), b.ravel())[0, 1]
    assert r_disk > 0.99
    assert r_disk > np.corrcoef(c.ravel(), b.ravel())[0, 1] + 0.01
    assert disk.sum() == pytest.approx(mean.sum(), rel=0.02)


def test_fast_renderer_disk_lamp_matches_the_verification():
    """The optimiser's disk lamp (each sample its own point of the disk, afresh each call)
    renders what the verification's disk lamp renders of the same top; the point lamp's
    picture of it is sharper and differs."""
    from worker.engine.geometry.mesh import build_jelly_mesh
    from worker.engine.geometry.shapes import Shape
    from worker.engine.render.fastrender import FastRenderer

    shape = Shape.make("cube", (30.0,))
    ny, nx = shape.grid_shape(96)
    x, y = shape.grid_xy(ny, nx)
    # a paraboloid cap that focuses the point lamp onto the plate (see focusing_lens)
    R = (N - 1) / (N / 30.0 + 1 / (H - 30.0))
    rr = (x - 1.0) ** 2 + y**2
    h = np.maximum(0.0, (16.0 - rr) / (2 * R))
    ext, hw = (8.0, 8.0), (48, 48)
    D = 12.0
    fast = FastRenderer(shape, H, N, ext, hw, spp=64, seed=1)
    fast.lamp_diameter_mm = D
    disk_fast = np.mean([fast.render(h).numpy() for _ in range(8)], axis=0)
    fast.lamp_diameter_mm = 0.0
    point_fast = fast.render(h).numpy()
    jelly = build_jelly_mesh(shape, h, 128)
    scene = MeshScene(np.asarray(jelly.vertices), np.asarray(jelly.faces), N)
    disk_ref = scene.render(H, ext, hw, 256, seed=4, lamp_diameter_mm=D).image
    g = [ndimage.gaussian_filter(np.asarray(i, np.float64), 1.0)
         for i in (disk_fast, point_fast, disk_ref)]
    r_disk = np.corrcoef(g[0].ravel(), g[2].ravel())[0, 1]
    r_point = np.corrcoef(g[1].ravel(), g[2].ravel())[0, 1]
    assert r_disk > 0.98
    assert r_point < r_disk - 0.01
    assert g[0].max() < 0.9 * g[1].max()  # the disk lamp blurs the bright spot
