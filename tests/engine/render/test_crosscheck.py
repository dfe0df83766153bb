"""The optimiser's fast renderer against Mitsuba's full transport of the exported mesh.

The fast renderer models one refraction and a straight path to the plate; the verification
render traces the triangle mesh that gets printed (flat facets, Fresnel, internal
reflections, the sides). On simple lenses the two must agree, or the optimiser would be
optimising the wrong picture.
"""

from __future__ import annotations

import numpy as np
import pytest
from scipy import ndimage

from worker.engine.geometry.mesh import build_jelly_mesh
from worker.engine.geometry.shapes import Shape
from worker.engine.render.backend import init_mitsuba
from worker.engine.render.fastrender import FastRenderer
from worker.engine.render.mitsuba_render import render_mesh_caustic

LIGHT_MM = 300.0
IOR = 1.35


def both(shape: Shape, h: np.ndarray, extent, hw=(48, 48), spp=16, rays=256):
    mi = init_mitsuba()
    fast = FastRenderer(shape, LIGHT_MM, IOR, extent, hw, spp, seed=1)
    img_fast = np.asarray(fast.render(mi.TensorXf(h.astype(np.float32))).numpy(), np.float64)
    mesh = build_jelly_mesh(shape, h, 256)
    ref = render_mesh_caustic(np.asarray(mesh.vertices), np.asarray(mesh.faces), LIGHT_MM, IOR,
                              extent, hw, rays, seed=2)
    return img_fast, ref.image, fast.incident_flux(), ref.incident_flux


def test_flat_slab_fields_agree():
    cube = Shape.make("cube", (60,))
    h = np.zeros(cube.grid_shape(64))
    # 40 mm: no light that lands in it has met a side wall (side reflections are the full
    # transport's alone; they brighten the outer 5 mm of a 60 mm cube's plate).
    fast, ref, inc_fast, inc_ref = both(cube, h, (40.0, 40.0))
    # Same light, same top face: the same flux strikes it (solid angle of the top).
    assert inc_fast == pytest.approx(inc_ref, rel=0.02)
    # Same total in the extent: Fresnel transmittance at the top (the base is in contact).
    assert fast.sum() == pytest.approx(ref.sum(), rel=0.03)
    # Both near-uniform, within noise.
    for img in (fast, ref):
        blocks = img.reshape(6, 8, 6, 8).mean(axis=(1, 3))
        assert blocks.min() > 0.85 * blocks.max()


def test_spherical_cap_focal_spot_agrees():
    """A smooth convex cap off-centre focuses light to a spot; both renderers put it in the
    same pixel neighbourhood with a similar concentration."""
    cube = Shape.make("cube", (60,))
    grid = cube.grid_shape(96)
    x, y = cube.grid_xy(*grid)
    cx, cy, rad = 8.0, -5.0, 12.0
    r2 = (x - cx) ** 2 + (y - cy) ** 2
    h = np.where(r2 < rad**2, 4.0 * (1 - r2 / rad**2) ** 2, 0.0)  # C1 cap, 4 mm high
    fast, ref, _, _ = both(cube, h, (50.0, 50.0))
    fb, rb = ndimage.gaussian_filter(fast, 1.0), ndimage.gaussian_filter(ref, 1.0)
    pf = np.unravel_index(np.argmax(fb), fb.shape)
    pr = np.unravel_index(np.argmax(rb), rb.shape)
    assert abs(pf[0] - pr[0]) <= 2 and abs(pf[1] - pr[1]) <= 2, (pf, pr)
    # The spot sits towards +x (higher columns) and -y (higher rows) as the cap does.
    assert pf[1] > 24 and pf[0] > 24
    ratio_fast, ratio_ref = fb.max() / fb.mean(), rb.max() / rb.mean()
    assert ratio_fast > 3.0 and ratio_fast == pytest.approx(ratio_ref, rel=0.25)
    assert np.corrcoef(fb.ravel(), rb.ravel())[0, 1] > 0.9
    assert fast.sum() == pytest.approx(ref.sum(), rel=0.05)


def test_displaced_hemisphere_agrees():
    """The curved start, displaced by smooth bumps: the same picture from both renderers."""
    hemi = Shape.make("hemisphere", (80,))
    grid = hemi.grid_shape(96)
    x, y = hemi.grid_xy(*grid)
    h = 2.5 * np.exp(-((x - 10) ** 2 + (y - 6) ** 2) / 60.0) \
        - 2.0 * np.exp(-((x + 12) ** 2 + (y + 8) ** 2) / 80.0)
    ext = hemi.default_extent(1.0)
    fast, ref, _, _ = both(hemi, h, ext)
    fb, rb = ndimage.gaussian_filter(fast, 1.5), ndimage.gaussian_filter(ref, 1.5)
    assert np.corrcoef(fb.ravel(), rb.ravel())[0, 1] > 0.9
    assert fast.sum() == pytest.approx(ref.sum(), rel=0.06)


def test_side_wall_reflections_agree():
    """Over the whole footprint of a box, light refracted towards a side wall is totally
    reflected back in: both renderers brighten the outer band by the same amount."""
    cube = Shape.make("cube", (60,))
    h = np.zeros(cube.grid_shape(64))
    fast, ref, _, _ = both(cube, h, (60.0, 60.0))
    assert fast.sum() == pytest.approx(ref.sum(), rel=0.03)
    band_fast = fast[:, :3].mean() / fast[16:32, 16:32].mean()
    band_ref = ref[:, :3].mean() / ref[16:32, 16:32].mean()
    assert band_ref > 1.1  # the walls' light is really there
    assert band_fast == pytest.approx(band_ref, rel=0.1)
