"""The surface as the printer makes it (issue 8): the layer and finish model on a grid, the
optimiser's differentiable model of it, and the printed verification renders."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from worker.engine.fabrication.printers import (
    PRINTERS,
    finished_heights,
    get_printer,
    layered_heights,
)
from worker.engine.geometry.shapes import Shape

L = 0.1


def ramp(slope_x: float, slope_y: float = 0.0, z0: float = 10.0):
    def z(x, y):
        return z0 + slope_x * np.asarray(x) + slope_y * np.asarray(y)
    return z


def grid(n: int = 201, half: float = 10.0):
    xs = np.linspace(-half, half, n)
    x, y = np.meshgrid(xs, xs[::-1])
    return x, y, xs[1] - xs[0]


# --- the grid model ----------------------------------------------------------------------
def test_upright_layers_are_the_mid_plane_cross_sections() -> None:
    x, y, _ = grid()
    f = ramp(0.037, 0.011)
    z = f(x, y)
    zp = layered_heights(z, x, y, f, "z", L, 0.0)
    k = np.round(zp / L)
    assert np.allclose(zp, k * L), "a printed top lies on a layer boundary"
    assert np.all(np.abs(zp - z) <= L / 2 + 1e-9), "never more than half a layer away"
    # a column is solid in layer k exactly when the layer's mid-plane is below the top
    mid = (k - 0.5) * L
    assert np.all(mid < z + 1e-9) and np.all(mid + L >= z - 1e-9)


def test_standing_layers_repeat_the_cross_section_at_their_mid_plane() -> None:
    x, y, _ = grid()
    f = ramp(0.3, 0.2)
    origin = -10.0
    zp = layered_heights(f(x, y), x, y, f, "x", L, origin)
    layer = np.floor((x - origin) / L + 1e-9)
    mid = origin + (layer + 0.5) * L
    assert np.allclose(zp, f(mid, y))
    # across a layer the raw print keeps no slope along x at all
    same = layer[:, 1:] == layer[:, :-1]
    assert np.allclose(np.diff(zp, axis=1)[same], 0.0)


def test_a_finish_as_wide_as_a_layer_levels_standing_layers_but_not_shallow_terraces() -> None:
    """Why the box shapes print standing: standing layers repeat every L across the top,
    whatever its slope, so a finish of about L levels them; upright layers on a top of slope
    0.05 leave 2 mm wide flat treads that no such finish levels."""
    x, y, step = grid(n=401)
    f = ramp(0.05)
    sigma = 0.1
    inner = (slice(40, -40), slice(40, -40))

    def slope_error(axis: str) -> float:
        zp = layered_heights(f(x, y), x, y, f, axis, L, -10.0 if axis == "x" else 0.0)
        zf = finished_heights(zp, (step, step), sigma)
        sx = np.gradient(zf, step, axis=1)[inner]
        return float(np.sqrt(np.mean((sx - 0.05) ** 2)) / 0.05)

    assert slope_error("x") < 0.02, "standing layers, finished: the slope is kept"
    assert slope_error("z") > 0.5, "upright layers on a shallow top: terraces remain"


def test_print_blocks_follow_the_contract() -> None:
    for name, prof in PRINTERS.items():
        for kind in ("hemisphere", "cube", "half_cylinder", "rectangular_prism"):
            shape = Shape.make(kind)
            b = prof.print_block(shape)
            assert b["printer"] == name
            assert b["layer_axis"] in ("x", "y", "z")
            assert b["layer_mm"] >= 0 and b["finish"]["sigma_mm"] >= 0
            if name == "ideal":
                assert b["layer_mm"] == 0
            json.dumps(b)
    hemi = get_printer("fdm-0.1").print_block(Shape.make("hemisphere"))
    assert (hemi["layer_axis"], hemi["layer_origin_mm"]) == ("x", 0.0), "split at x = 0"
    assert get_printer("fdm-0.1").print_block(Shape.make("cube"))["layer_axis"] == "x"
    assert get_printer("fdm-0.1").print_block(Shape.make("cube"))["layer_origin_mm"] == -33.5
    assert get_printer("resin-0.05").print_block(Shape.make("hemisphere"))["layer_axis"] == "z"
    with pytest.raises(ValueError, match="unknown printer"):
        get_printer("laser-cutter")


# --- the optimiser's differentiable model ------------------------------------------------
@pytest.mark.parametrize("axis,sigma,slope,levelled", [
    ("z", 0.1, 0.6, True), ("z", 0.1, 0.25, False), ("z", 0.03, 0.5, False),
    ("x", 0.03, 0.4, False), ("x", 0.1, 0.4, True)])
def test_differentiable_model_matches_the_grid_model_on_a_plane(axis, sigma, slope,
                                                                 levelled) -> None:
    """On a plane the blurred staircase is exact: the renderer's printed heights and slopes
    agree with the grid model (a fine grid, a Gaussian of sigma on the printed heights)."""
    from worker.engine.render.fastrender import FastRenderer

    shape = Shape.make("cube", (30.0,))
    block = {"layer_mm": L, "layer_axis": axis, "layer_origin_mm": 0.0,
             "finish": {"kind": "test", "sigma_mm": sigma}}
    r = FastRenderer(shape, 300.0, 1.35, (20.0, 20.0), (8, 8), 1, print_block=block)
    mi = r.mi
    step = 0.002
    xs = np.arange(-1.0, 1.0, step)
    x, y = np.meshgrid(xs, np.zeros(1))
    f = ramp(slope, 0.0, 20.0)
    zp = layered_heights(f(x, y), x, y, f, axis, L, 0.0)
    zf = finished_heights(zp, (step, step), sigma)[0]
    sf = np.gradient(zf, step)
    sel = slice(300, -300)
    P = mi.Vector3f(mi.Float(xs[sel]), mi.Float(np.zeros(xs[sel].size)),
                    mi.Float(f(xs[sel], 0.0)))
    N = mi.Vector3f(-slope, 0.0, 1.0)
    P2, N2 = r._printed(P, N)
    z_model = np.asarray(P2.z, float)
    s_model = -np.asarray(N2.x, float) / np.asarray(N2.z, float) * np.ones(xs[sel].size)
    if axis == "z":
        assert np.max(np.abs(z_model - zf[sel])) < 0.004, "printed heights within 4 um"
    tol = 0.05 * max(1.0, float(np.abs(sf[sel]).max()))
    assert np.max(np.abs(s_model - sf[sel])) < tol, "printed slopes agree"
    if levelled:
        assert np.std(sf[sel]) < 0.01 * slope, "the finish levels these steps"
    else:
        assert np.std(sf[sel]) > 0.05 * slope, "the case has visible steps left"


# --- renders -------------------------------------------------------------------------------
def _bumps(shape: Shape, res: int = 48, amp: float = 3.0) -> np.ndarray:
    ny, nx = shape.grid_shape(res)
    x, y = shape.grid_xy(ny, nx)
    hx, hy = shape.half_extents
    return amp * (np.cos(2.1 * math.pi * x / hx) * np.cos(1.7 * math.pi * y / hy))


def test_print_aware_renderer_sees_the_printed_terraces() -> None:
    """Upright 0.2 mm layers with a thin finish on a gently curved cube top: the optimiser's
    printed model is far closer to Mitsuba's render of the printed surface than the plain
    renderer is."""
    from worker.engine.checks.metrics import pearson
    from worker.engine.geometry.mesh import build_jelly_mesh
    from worker.engine.render.fastrender import FastRenderer
    from worker.engine.render.mitsuba_render import render_mesh_caustic
    from worker.engine.render.printed import printed_top, top_surface

    shape = Shape.make("cube", (30.0,))
    h = _bumps(shape)
    block = {"printer": "test", "layer_mm": 0.2, "layer_axis": "z", "layer_origin_mm": 0.0,
             "finish": {"kind": "test", "sigma_mm": 0.05}}
    extent, hw = (30.0, 30.0), (48, 48)
    jelly = build_jelly_mesh(shape, h, 200)
    top = printed_top(np.asarray(jelly.vertices), np.asarray(jelly.faces), shape, block, 0.05)
    v, f = top_surface(top, top.finished)
    truth = render_mesh_caustic(v, f, 300.0, 1.35, extent, hw, 256, seed=3).image
    plain = FastRenderer(shape, 300.0, 1.35, extent, hw, 256, seed=1, jitter=False)
    aware = FastRenderer(shape, 300.0, 1.35, extent, hw, 256, seed=1, jitter=False,
                         print_block=block)
    r_plain = pearson(plain.render(h).numpy(), truth)
    r_aware = pearson(aware.render(h).numpy(), truth)
    assert r_aware > 0.85, f"the printed model renders the printed top (r {r_aware:.3f})"
    assert r_aware > r_plain + 0.1, f"aware {r_aware:.3f} vs plain {r_plain:.3f}"


def _mesh_vertex_heights(shape: Shape, h: np.ndarray, mesh_res: int) -> np.ndarray:
    """The exported mesh's top-vertex heights for ``h`` (facetrender.mesh_top's order)."""
    from worker.engine.geometry.shapes import catmull_rom_stencil
    from worker.engine.render.facetrender import mesh_top
    from worker.engine.render.fastrender import top_geometry

    xy, _ = mesh_top(shape, mesh_res)
    g = top_geometry(shape, xy[:, 0], xy[:, 1])
    idx, w = catmull_rom_stencil(shape, h.shape, xy[:, 0], xy[:, 1])
    return g["S"][:, 2] + g["fade"] * (w * h.ravel()[idx]).sum(0)


@pytest.mark.parametrize("kind,size", [("hemisphere", (40.0,)), ("cube", (30.0,)),
                                       ("half_cylinder", (40.0, 30.0, 15.0))])
def test_printed_grid_is_the_verification_s_printed_top(kind, size) -> None:
    """The optimiser's linear model of the printed and finished top (the mesh's facets met at
    each grid point's layer point, the finish's taps, the rim held) gives the heights that
    the verification measures on the exported STL by casting rays, to float32 precision;
    the standing layers do move it off the designed surface."""
    from worker.engine.geometry.mesh import build_jelly_mesh
    from worker.engine.render.printed import printed_grid, printed_top

    shape = Shape.make(kind, size)
    block = get_printer("fdm-0.1").print_block(shape)
    h = _bumps(shape, amp=1.5)
    jelly = build_jelly_mesh(shape, h, 128)
    top = printed_top(np.asarray(jelly.vertices), np.asarray(jelly.faces), shape, block)
    got = printed_grid(shape, 128, block).heights(_mesh_vertex_heights(shape, h, 128))
    assert np.abs(got - top.finished).max() < 1e-3
    assert np.abs(top.finished - top.designed).max() > 0.01


@pytest.mark.parametrize("kind,size,res", [("hemisphere", (104.0,), 256), ("cube", (30.0,), 128)])
def test_verification_measures_the_read_back_stl_through_the_grid(kind, size, res, tmp_path
                                                                  ) -> None:
    """The verification reads the printed top of jelly.stl as read back (float32) through
    the grid model (the heights of the STL's own top vertices, found by their (x, y)) and
    casts only the rim's points, where the hemisphere stands vertical: that gives the
    heights that casting rays onto that STL everywhere measures. A mesh of another
    resolution is not taken for the plan's."""
    from worker.engine.checks.verify import measured_top
    from worker.engine.design import plan
    from worker.engine.geometry.mesh import build_jelly_mesh, read_stl, write_stl
    from worker.engine.params import DesignParams
    from worker.engine.render.printed import printed_top, top_vertex_heights

    p = plan(np.ones((32, 32)), DesignParams.from_preset("draft", shape=kind, size_mm=size,
                                                         mesh_res=res, printer="fdm-0.1"))
    write_stl(build_jelly_mesh(p.shape, _bumps(p.shape, amp=1.5), res), tmp_path / "j.stl")
    v, f = read_stl(tmp_path / "j.stl")
    top = measured_top(v, f, p)
    assert top.designed is None, "measured through the grid, not by casts everywhere"
    cast = printed_top(v, f, p.shape, p.print_block)
    assert np.abs(top.finished - cast.finished).max() < 2e-3
    assert np.abs(top.raw - cast.raw).max() < 2e-3
    assert np.abs(cast.finished - cast.raw).max() > 1e-3  # the finish does level the layers
    assert top_vertex_heights(v, p.shape, res // 2) is None


def test_printed_grid_renderer_runs_the_model_on_the_device_with_its_gradient() -> None:
    """On the device the grid's heights are the numpy model's, and the gradient of a sum
    over them (the rim weighted heavily) is the linear map's own."""
    from worker.engine.render.backend import init_mitsuba
    from worker.engine.render.facetrender import PrintedGridRenderer

    mi = init_mitsuba()
    import drjit as dr

    shape = Shape.make("hemisphere", (30.0,))
    block = get_printer("fdm-0.1").print_block(shape)
    r = PrintedGridRenderer(shape, 200.0, 1.35, (30.0, 30.0), (16, 16), 1, 64, block)
    rng = np.random.default_rng(1)
    h = rng.normal(0.0, 0.5, (16, 16))
    weight = rng.random(r.grid.x.size)
    weight[r.grid.rim] *= 1000.0

    def total(hh: np.ndarray) -> float:
        return float((r.grid.heights(_mesh_vertex_heights(shape, hh, 64)).ravel()
                      * weight).sum())

    t = mi.TensorXf(h.astype(np.float32))
    dr.enable_grad(t)
    z = r._vertices(t).z
    np.testing.assert_allclose(np.asarray(z), r.grid.heights(
        _mesh_vertex_heights(shape, h, 64)).ravel(), atol=1e-4)
    dr.backward(dr.sum(z * mi.Float(weight.astype(np.float32))))
    grad = np.asarray(dr.grad(t), np.float64)
    d = rng.normal(0.0, 1.0, h.shape)
    assert float((grad * d).sum()) == pytest.approx(total(h + d) - total(h), rel=1e-3)


def test_printed_grid_renderer_sees_what_the_verification_renders() -> None:
    """Standing 0.1 mm layers and a 0.1 mm finish on relief at the mesh's facet scale: the
    optimiser's last-level view of the printed top is Mitsuba's render of the printed and
    finished STL, far closer than the smooth surface with the finish put on its heights."""
    from worker.engine.checks.metrics import pearson
    from worker.engine.geometry.mesh import build_jelly_mesh
    from worker.engine.render.facetrender import PrintedGridRenderer
    from worker.engine.render.fastrender import FastRenderer
    from worker.engine.render.mitsuba_render import render_mesh_caustic
    from worker.engine.render.printed import printed_top, top_surface

    shape = Shape.make("hemisphere", (40.0,))
    block = get_printer("fdm-0.1").print_block(shape)
    ny, nx = shape.grid_shape(96)
    h = np.random.default_rng(5).normal(0.0, 0.15, (ny, nx))
    extent, hw = (26.0, 26.0), (48, 48)
    jelly = build_jelly_mesh(shape, h, 192)
    top = printed_top(np.asarray(jelly.vertices), np.asarray(jelly.faces), shape, block)
    truth = render_mesh_caustic(*top_surface(top, top.finished), 200.0, 1.35, extent, hw,
                                1024, seed=3).image  # two such renders correlate 0.99
    grid = PrintedGridRenderer(shape, 200.0, 1.35, extent, hw, 256, 192, block, seed=1)
    smooth = FastRenderer(shape, 200.0, 1.35, extent, hw, 256, seed=1, print_block=block)
    r_grid = pearson(grid.render(h).numpy(), truth)
    r_smooth = pearson(smooth.render(h).numpy(), truth)
    assert r_grid > 0.96, f"the grid model renders the printed top (r {r_grid:.3f})"
    assert r_grid > r_smooth + 0.05, f"grid {r_grid:.3f} vs smooth {r_smooth:.3f}"


def test_printed_grid_renderer_with_fewer_rays_than_cells_traces_only_those() -> None:
    """A view of under half a ray a cell (a picture beside a code on the hemisphere: 0.49)
    traces the rays it asks for, each for its own run of cells, and renders the same picture
    as a view of several rays a cell: the same light, and the mean of its sample sets correlates
    with the other's render as closely as their noise allows."""
    from worker.engine.checks.metrics import pearson
    from worker.engine.render.facetrender import PrintedGridRenderer

    shape = Shape.make("hemisphere", (40.0,))
    block = get_printer("fdm-0.1").print_block(shape)
    ny, nx = shape.grid_shape(96)
    h = np.random.default_rng(5).normal(0.0, 0.15, (ny, nx))
    extent, hw = (26.0, 26.0), (48, 48)
    many = PrintedGridRenderer(shape, 200.0, 1.35, extent, hw, 256, 192, block, seed=1)
    few = PrintedGridRenderer(shape, 200.0, 1.35, extent, hw, 16, 192, block, seed=2)
    assert many.per_cell == 5.0 and few.per_cell < 0.5
    assert few._samples == 16 * 48 * 48  # not one a cell
    # from half a ray a cell (a square picture on the hemisphere: 0.97), one a cell as before
    square = PrintedGridRenderer(shape, 200.0, 1.35, extent, hw, 44, 192, block)
    assert 0.5 < 44 * 48 * 48 / len(square._quads) < 1 and square.per_cell == 1.0
    assert square._samples == len(square._quads)
    a = many.render(h).numpy()
    sets = [few.render(h).numpy() for _ in range(16)]
    assert float(np.mean(sets, 0).sum()) == pytest.approx(float(a.sum()), rel=0.01)
    assert pearson(np.mean(sets, 0), a) > 0.98
    assert pearson(sets[0], a) < 0.95  # one set alone is noisier: the mean is what agrees


@pytest.mark.slow
def test_design_reports_its_print_block_and_printed_pictures(tmp_path) -> None:
    from worker.engine.design import design
    from worker.engine.params import DesignParams

    yy, xx = np.mgrid[0:64, 0:64]
    target = (np.hypot(xx - 32, yy - 32) < 14).astype(float)
    params = DesignParams.from_preset("draft", shape="cube", size_mm=(30.0,),
                                      printer="fdm-0.2", verify_printed=True)
    res = design(target, params, tmp_path)
    pb = res["print"]
    assert pb == {"printer": "fdm-0.2", "layer_mm": 0.2, "layer_axis": "x",
                  "layer_origin_mm": -15.0,
                  "finish": {"kind": "levelling-coat", "sigma_mm": 0.2}}
    # each printed figure is the correlation of its picture, blurred 1 px (the figures'
    # convention), with the target, as read back from its PNG (tone map undone; the 8 bits
    # and the 99.5 % white point cost ~0.01)
    from PIL import Image
    from scipy import ndimage

    from worker.engine.design import plan

    planned = plan(target, params)
    want = planned.target.ravel()
    for k in ("raw", "finished"):
        png = np.asarray(Image.open(tmp_path / f"caustic_{k}.png"), np.float64) / 255.0
        ref = float(np.corrcoef(ndimage.gaussian_filter(png ** 2.2, 1.0).ravel(), want)[0, 1])
        assert res["printed"][k]["correlation"] == pytest.approx(ref, abs=0.03), (k, ref)
    assert (tmp_path / "caustic_raw.png").is_file()
    assert (tmp_path / "caustic_finished.png").is_file()
    assert res["printed"]["finished"]["correlation"] > res["printed"]["raw"]["correlation"], \
        "the finish levels the standing layers' steps"
    t = res["tolerance"]
    assert len(t["cases"]) == 5 and t["summary"]
    # the designed row is the verification render's (caustic.npy) correlation at its own
    # shift and scale, by an independent resampling; the summary quotes every case's figure
    from tests.engine.test_lamp_design import _aligned_correlation

    d = t["designed"]
    ref = _aligned_correlation(np.load(tmp_path / "caustic.npy"), planned.target,
                               planned.extent_mm, d["shift_mm"], d["scale"])
    assert d["correlation"] == pytest.approx(ref, abs=3e-3), (d, ref)
    for c in t["cases"]:
        assert f"{c['case']}: {c['correlation']:.2f} (moved" in t["summary"], c
    assert res["optimizer_vs_mesh"]["optimizer_sees"] == \
        "printed and finished, and as exported, in turn"


def test_the_finish_blurs_the_design_relief_as_the_grid_model_does() -> None:
    """The optimiser's finish blurs the heightmap with the finish's Gaussian, in mm, as
    ``printers.finished_heights`` does on the grid."""
    from worker.engine.render.fastrender import FastRenderer

    shape = Shape.make("rectangular_prism", (60.0, 40.0, 30.0))
    block = {"layer_mm": 0.1, "layer_axis": "x", "layer_origin_mm": -30.0,
             "finish": {"kind": "test", "sigma_mm": 0.6}}
    r = FastRenderer(shape, 300.0, 1.35, (20.0, 20.0), (8, 8), 1, print_block=block)
    h = np.random.default_rng(4).normal(size=shape.grid_shape(97))
    got = np.asarray(r._finish_blur(r.mi.TensorXf(h.astype(np.float32))).numpy(), float)
    ny, nx = h.shape
    want = finished_heights(h, (40.0 / (ny - 1), 60.0 / (nx - 1)), 0.6)
    assert np.max(np.abs(got - want)) < 0.01 * np.abs(h).max()
    assert np.std(got) < 0.8 * np.std(h), "a real blur"


def test_grid_heights_are_the_exported_top_everywhere() -> None:
    """The 0.1 mm grid measures the exported mesh: no ray slips between triangles to the base
    (rays through the hemisphere's ring vertices on y = 0 did), and the heights are the
    designed surface's to within the mesh's own facet error."""
    from worker.engine.geometry.mesh import build_jelly_mesh
    from worker.engine.render.printed import printed_top

    shape = Shape.make("hemisphere")  # the standard design's mesh: 104 mm at 512
    h = _bumps(shape, amp=2.0)
    jelly = build_jelly_mesh(shape, h, 512)
    block = get_printer("ideal").print_block(shape)
    top = printed_top(np.asarray(jelly.vertices), np.asarray(jelly.faces), shape, block, 0.1)
    inside = shape.boundary_distance(top.x, top.y) > 0.5
    from worker.engine.geometry.shapes import sample_heightmap

    want = shape.displaced_top(top.x, top.y, sample_heightmap(h, shape, top.x, top.y))[..., 2]
    err = np.abs(top.designed - want)[inside]
    assert err.max() < 0.05, f"worst {err.max():.3f} mm at the mesh's facets"
    assert np.array_equal(top.raw, top.designed) and np.array_equal(top.finished, top.designed)


@pytest.mark.parametrize("s", [0.2, 0.38, 0.76, 2.0])
def test_finish_kernel_levels_each_grid_frequency_as_the_finish_does(s):
    """The optimiser's finish blur on a heightmap acts on each frequency the grid holds as the
    Gaussian acts on the surface (the sampled Gaussian does not where it is under a cell)."""
    from worker.engine.render.fastrender import finish_kernel

    n, w = finish_kernel(s)
    assert w.sum() == pytest.approx(1.0)
    nu = np.linspace(0.0, 0.5, 11)
    response = (w[None, :] * np.cos(2 * np.pi * nu[:, None] * n[None, :])).sum(1)
    np.testing.assert_allclose(response, np.exp(-2 * np.pi**2 * s * s * nu * nu), atol=0.04)
    if s <= 0.4:  # a sampled Gaussian would pass the finest relief nearly whole
        g = np.exp(-0.5 * (n / s) ** 2)
        g /= g.sum()
        sampled = (g * np.cos(np.pi * n)).sum()
        assert sampled - response[-1] > 0.14


@pytest.mark.parametrize("printer", ["fdm-0.1", "resin-0.025", "ideal"])
def test_last_level_renders_the_finished_print_and_the_exported_top_in_turn(printer) -> None:
    """The finish is done by hand, so the last level is made for both ends of it: its
    renders alternate between the top as printed and finished and the top as exported (one
    view for ``ideal``, where the two are the same)."""
    from worker.engine.design import _final_renderer, plan
    from worker.engine.params import DesignParams
    from worker.engine.render.backend import init_mitsuba

    mi = init_mitsuba()
    target = np.zeros((32, 32))
    target[8:24, 8:24] = 1.0
    p = plan(target, DesignParams.from_preset("draft", shape="cube", printer=printer))
    r = _final_renderer(p)
    views = getattr(r, "renderers", [r])
    assert [v.print_block is not None for v in views] == (
        [True] if printer == "ideal" else [True, False])
    if printer == "ideal":
        return
    rng = np.random.default_rng(1)
    h = mi.TensorXf(rng.normal(0.0, 0.05, (24, 24)).astype(np.float32))
    # the picture's pixels of each view's plate window (the light beside the picture is the
    # footprint's outline, alike in every view)
    a, b, c = (p.plate.crop(np.asarray(r.render(h).numpy(), np.float64)) for _ in range(3))
    finished = np.asarray(views[0].render(h, sample_set=0).numpy(), np.float64)
    exported = np.asarray(views[1].render(h, sample_set=1).numpy(), np.float64)
    # the printed-and-finished view levels the fine relief: its picture differs from the
    # exported top's, and the calls take the two views in turn
    assert np.corrcoef(finished.ravel(), exported.ravel())[0, 1] < 0.999
    assert np.corrcoef(a.ravel(), c.ravel())[0, 1] > np.corrcoef(a.ravel(), b.ravel())[0, 1]


@pytest.mark.parametrize("kind,size", [("hemisphere", (40.0,)), ("cube", (30.0,)),
                                       ("half_cylinder", (40.0, 30.0, 15.0))])
def test_printed_surfaces_are_wound_outward_and_one_scene_renders_both(kind, size) -> None:
    """The printed tops (``top_surface``) are wound outward, as ``verify_printed`` declares
    them, and its one scene, moved from the raw top to the finished one, renders what a scene
    built afresh for the finished top renders."""
    from worker.engine.geometry.mesh import build_jelly_mesh
    from worker.engine.render.mitsuba_render import MeshScene, _signed_volume, render_mesh_caustic
    from worker.engine.render.printed import printed_top, top_surface

    shape = Shape.make(kind, size)
    block = get_printer("fdm-0.2").print_block(shape)
    jelly = build_jelly_mesh(shape, _bumps(shape, amp=1.5), 96)
    top = printed_top(np.asarray(jelly.vertices), np.asarray(jelly.faces), shape, block)
    raw, fin = top_surface(top, top.raw), top_surface(top, top.finished)
    assert _signed_volume(*raw) > 0 and _signed_volume(*fin) > 0
    extent, hw = (0.6 * shape.width_mm, 0.6 * shape.depth_mm), (48, 48)
    scene = MeshScene(*raw, 1.35, outward=True)
    first = scene.render(200.0, extent, hw, 8, seed=5).image
    scene.move_vertices(fin[0])
    moved = scene.render(200.0, extent, hw, 8, seed=5).image
    fresh = render_mesh_caustic(*fin, 200.0, 1.35, extent, hw, 8, seed=5).image
    assert np.allclose(moved, fresh, rtol=1e-4, atol=1e-6 * fresh.max())
    assert not np.allclose(first, fresh, rtol=1e-3)  # the finish did change the picture
