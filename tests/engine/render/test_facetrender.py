"""The facet renderer: the optimiser's picture of the exported mesh's own flat triangles.

Against Mitsuba's full transport of the very mesh that ``build_jelly_mesh`` exports, it must
agree where the smooth renderer does not (detail near the mesh's own scale). Its gradients
are checked beside the smooth renderer's in test_fastrender.py.
"""

from __future__ import annotations

import numpy as np
import pytest

from worker.engine.geometry.mesh import build_jelly_mesh
from worker.engine.geometry.shapes import Shape
from worker.engine.render.backend import init_mitsuba
from worker.engine.render.facetrender import FacetRenderer, mesh_top
from worker.engine.render.fastrender import FastRenderer
from worker.engine.render.mitsuba_render import render_mesh_caustic

mi = init_mitsuba()
LIGHT_MM = 300.0
IOR = 1.35


def _corr(a: np.ndarray, b: np.ndarray) -> float:
    return float(np.corrcoef(a.ravel(), b.ravel())[0, 1])


@pytest.mark.parametrize("kind", ["hemisphere", "cube", "half_cylinder"])
def test_mesh_top_is_the_displaced_part_of_the_export(kind):
    shape = Shape.make(kind)
    xy, tris = mesh_top(shape, 48)
    assert tris.max() == len(xy) - 1
    # every top vertex lies in the footprint, and the top's area seen from above is the
    # footprint's (it covers it once, no base or wall faces among them)
    assert shape.contains(xy[:, 0] * 0.999, xy[:, 1] * 0.999).all()
    a, b, c = (xy[tris[:, k]] for k in range(3))
    area = 0.5 * ((b[:, 0] - a[:, 0]) * (c[:, 1] - a[:, 1])
                  - (b[:, 1] - a[:, 1]) * (c[:, 0] - a[:, 0]))
    assert (area > 0).all()  # all counter-clockwise from above: facing up
    hx, hy = shape.half_extents
    footprint = np.pi * shape.radius_mm**2 if kind == "hemisphere" else 4.0 * hx * hy
    assert area.sum() == pytest.approx(footprint, rel=0.01)


def test_facets_match_the_printed_mesh_where_the_smooth_surface_does_not():
    """Ripples of 1.2 mm on a hemisphere meshed at 0.9 mm: the exported facets cannot follow
    the smooth surface, and only the facet renderer sees what they do to the picture."""
    hemi = Shape.make("hemisphere", (80,))
    grid = hemi.grid_shape(128)
    x, y = hemi.grid_xy(*grid)
    h = 0.05 * np.sin(2 * np.pi * x / 1.2) * np.cos(2 * np.pi * y / 1.5) \
        + 2.0 * np.exp(-((x - 10) ** 2 + (y - 6) ** 2) / 60.0)
    ext = hemi.default_extent(1.0)
    mesh_res = 96
    hw = (48, 48)
    facets = FacetRenderer(hemi, LIGHT_MM, IOR, ext, hw, 64, mesh_res, seed=1)
    smooth = FastRenderer(hemi, LIGHT_MM, IOR, ext, hw, 64, seed=1)
    ht = mi.TensorXf(h.astype(np.float32))
    img_f = np.asarray(facets.render(ht, sample_set=0).numpy(), np.float64)
    img_s = np.asarray(smooth.render(ht, sample_set=0).numpy(), np.float64)
    mesh = build_jelly_mesh(hemi, h, mesh_res)
    ref = render_mesh_caustic(np.asarray(mesh.vertices), np.asarray(mesh.faces), LIGHT_MM, IOR,
                              ext, hw, 256, seed=2)
    c_f, c_s = _corr(img_f, ref.image), _corr(img_s, ref.image)
    assert c_f > 0.9, c_f
    assert c_f > c_s + 0.1, (c_f, c_s)
    # one refraction and Fresnel at the top: the same flux in the extent as the full transport
    assert img_f.sum() == pytest.approx(ref.image.sum(), rel=0.05)
    assert facets.incident_flux() == pytest.approx(ref.incident_flux, rel=0.02)
