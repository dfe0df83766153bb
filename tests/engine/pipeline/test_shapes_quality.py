"""Every shape sharp: the extent's margin, where the rejected light goes, the per-target
lambda. Properties at tiny resolutions (numpy; one tiny fast-renderer design)."""

from __future__ import annotations

import numpy as np
import pytest

from worker.engine.geometry.shapes import DEFAULT_FILL, Shape
from worker.engine.params import DesignParams
from worker.engine.pipeline import auto
from worker.engine.pipeline.ot import EMPTY, _canvas_density


def text_like(n: int = 48) -> np.ndarray:
    """White bars on black, about 15 % lit: two-tone like text."""
    t = np.zeros((n, n))
    t[n // 4:n // 4 + n // 10, n // 6:-n // 6] = 1.0
    t[n // 2:n // 2 + n // 10, n // 6:-n // 6] = 1.0
    return t


def photo_like(n: int = 48) -> np.ndarray:
    """Smooth grey levels, no pure black or white."""
    y, x = np.mgrid[0:n, 0:n] / (n - 1)
    return 0.25 + 0.5 * (0.5 + 0.5 * np.sin(5 * x) * np.cos(3 * y))


@pytest.mark.parametrize("kind", ["cube", "rectangular_prism", "half_cylinder"])
def test_box_like_extent_leaves_a_margin_to_the_walls(kind):
    sh = Shape.make(kind)
    lx, ly = sh.lit_half_extents()
    ex, ey = sh.default_extent(1.5)
    fill = DEFAULT_FILL[kind]
    assert 0.5 <= fill < 1.0
    assert abs(ex / ey - 1.5) < 1e-9
    # the largest such rectangle in the lit region, scaled by the fill: one side touches
    # the lit region's fill-scaled bound
    assert ex <= 2 * lx * fill + 1e-9 and ey <= 2 * ly * fill + 1e-9
    assert max(ex / (2 * lx), ey / (2 * ly)) == pytest.approx(fill)
    assert sh.default_extent(1.5, fill=1.0)[0] == pytest.approx(ex / fill)


def test_hemisphere_extent_is_unchanged_by_the_fill():
    sh = Shape.make("hemisphere")
    assert sh.default_extent(1.0) == sh.default_extent(1.0, fill=1.0)
    with pytest.raises(ValueError, match="fill"):
        sh.default_extent(1.0, fill=0.0)


def test_canvas_keeps_the_picture_and_gives_the_margin_its_flat_share():
    sh = Shape.make("cube")
    t = text_like()
    tau, (cx, cy) = _canvas_density(sh, sh.default_extent(1.0), t, floor=0.0)
    # the canvas covers the footprint, at the image's pixel pitch
    assert cx == pytest.approx(sh.half_extents[0], rel=0.03)
    assert cy == pytest.approx(sh.half_extents[1], rel=0.03)
    pr = (tau.shape[0] - t.shape[0]) // 2
    pc = (tau.shape[1] - t.shape[1]) // 2
    inner = tau[pr:pr + t.shape[0], pc:pc + t.shape[1]]
    # the extent's own light forms the picture, the margin keeps its flat share
    np.testing.assert_allclose(inner, t / t.mean())
    np.testing.assert_allclose(tau.sum() - inner.sum(), tau.size - t.size)


def test_hemisphere_canvas_is_its_lit_disk_with_the_picture_inside():
    """The hemisphere's start maps its disk onto the lit disk: the picture where the extent
    is, the disk's caps beyond it at the top's own density, nothing past the lit disk."""
    sh = Shape.make("hemisphere")
    t = text_like()
    tau, (cx, cy) = _canvas_density(sh, sh.default_extent(1.0), t, floor=0.0)
    lit = sh.lit_half_extents()[0]
    assert cx == pytest.approx(lit, rel=0.03) and cy == pytest.approx(lit, rel=0.03)
    pr = (tau.shape[0] - t.shape[0]) // 2
    pc = (tau.shape[1] - t.shape[1]) // 2
    assert pr > 0 and pc > 0
    np.testing.assert_allclose(tau[pr:pr + t.shape[0], pc:pc + t.shape[1]], t / t.mean())
    H, W = tau.shape
    xs = -cx + (np.arange(W) + 0.5) * 2 * cx / W
    ys = cy - (np.arange(H) + 0.5) * 2 * cy / H
    rho = np.hypot(*np.meshgrid(xs, ys))
    margin = np.ones(tau.shape, bool)
    margin[pr:pr + t.shape[0], pc:pc + t.shape[1]] = False
    np.testing.assert_allclose(tau[margin & (rho > lit)], EMPTY)
    np.testing.assert_allclose(tau[margin & (rho <= lit)], 1.0)


def test_hemisphere_start_sends_its_flanks_light_past_the_picture():
    """The steep flanks steer light poorly; the start sends most of theirs beyond the
    extent instead of into a line art's black background (mapping the disk onto the extent
    sent all of it inside)."""
    from worker.engine.pipeline.ot import ot_transport_map, source_flux

    sh = Shape.make("hemisphere")
    n = 64
    yy, xx = np.mgrid[0:n, 0:n]
    rr = np.hypot(xx - n / 2 + 0.5, yy - n / 2 + 0.5)
    ring = ((rr > 15) & (rr < 19)).astype(float)
    ext = sh.default_extent(1.0)
    grid = sh.grid_shape(48)
    X, Y = ot_transport_map(sh, 300.0, ext, ring, grid)
    x, y = sh.grid_xy(*grid)
    w = source_flux(sh, 300.0, x, y)
    flank = np.hypot(x, y) > 0.8 * sh.radius_mm
    beyond = (np.abs(X) > ext[0] / 2) | (np.abs(Y) > ext[1] / 2)
    assert (w * (flank & beyond)).sum() > 0.6 * (w * flank).sum()
    assert (w * (~flank & beyond)).sum() < 0.2 * (w * ~flank).sum()


def test_uniform_target_on_a_margin_canvas_is_uniform():
    """A white picture rejects nothing: the density is flat and a flat top stays flat."""
    sh = Shape.make("rectangular_prism")
    tau, _ = _canvas_density(sh, sh.default_extent(1.0), np.ones((30, 30)), 0.0)
    np.testing.assert_allclose(tau, 1.0)


def test_line_art_share_tells_text_from_photographs():
    assert auto.line_art_share(text_like()) == pytest.approx(1.0)
    assert auto.line_art_share(photo_like()) == pytest.approx(0.0)
    assert auto.smoothing_for(text_like()) == auto.LINE_ART_SMOOTHING
    assert auto.smoothing_for(photo_like()) == auto.PHOTO_SMOOTHING
    # the hemisphere's line art is smoothed more, its photographs not
    assert auto.smoothing_for(text_like(), "hemisphere") == 1e8
    assert auto.smoothing_for(text_like(), "cube") == auto.LINE_ART_SMOOTHING
    assert auto.smoothing_for(photo_like(), "hemisphere") == auto.PHOTO_SMOOTHING
    with pytest.raises(ValueError, match="black"):
        auto.line_art_share(np.zeros((8, 8)))


def test_smoothing_is_auto_by_default_and_can_be_overridden():
    assert DesignParams.from_preset("standard").smoothing is None
    assert DesignParams.from_preset("paper").smoothing == 1.0e7  # the poster's
    p = DesignParams.from_preset("standard", smoothing=2e7)
    assert auto.resolved_smoothing(p.smoothing, text_like()) == 2e7
    assert auto.resolved_smoothing(0.0, text_like()) == 0.0


def test_crease_is_auto_by_default_and_the_poster_keeps_its_squared_term():
    assert DesignParams.from_preset("standard").crease is None
    assert auto.resolved_crease(None) == auto.CREASE > 0
    assert auto.resolved_crease(None, "hemisphere") == auto.CREASE
    assert auto.resolved_crease(None, "cube") == 0.0  # the cube keeps the squared term
    assert auto.resolved_crease(3e-5, "cube") == 3e-5
    assert DesignParams.from_preset("paper").crease == 0.0
    assert auto.resolved_crease(0.0) == 0.0


def test_smoothing_penalty_is_squared_for_small_laplacians_and_linear_for_large():
    from worker.engine.pipeline.optimize import smoothing_penalty

    c = 2e-5
    small = np.array([1e-8, -1e-7, 1e-6])
    np.testing.assert_allclose(smoothing_penalty(small, c), small**2, rtol=2e-3)
    np.testing.assert_allclose(smoothing_penalty(small, 0.0), small**2)
    big = np.array([1e-3, 2e-3, 4e-3])
    pen = smoothing_penalty(big, c)
    # linear: doubling the crease doubles its cost (a squared term would quadruple it)
    np.testing.assert_allclose(pen[1:] / pen[:-1], 2.0, rtol=0.03)
    np.testing.assert_allclose(pen, 2 * c * np.abs(big), rtol=0.03)
    # a crease spread over k cells costs k times less per cell but k cells: no gain
    assert smoothing_penalty(np.full(4, 1e-3 / 4), c).sum() == pytest.approx(pen[0], rel=0.1)
    assert (np.full(4, 1e-3 / 4) ** 2).sum() < 0.3 * 1e-3**2


def test_stray_light_counts_the_light_far_from_every_stroke():
    from worker.engine.checks.metrics import stray_light

    t = text_like()
    assert stray_light(t, t) == 0.0
    far = __import__("scipy").ndimage.distance_transform_edt(t <= 0.5) > 3
    haze = t + 0.05 * far
    share = 0.05 * far.sum() / haze.sum()
    assert stray_light(haze, t) == pytest.approx(share)
    blurred = __import__("scipy").ndimage.gaussian_filter(t, 3.0)
    assert 0.0 < stray_light(blurred, t) < stray_light(haze + blurred, t)
    with pytest.raises(ValueError, match="differ"):
        stray_light(t[:-1], t)


def test_haze_potential_is_the_distance_past_the_margin_from_the_nearest_stroke():
    from worker.engine.pipeline.optimize import haze_potential

    t = np.zeros((9, 20))
    t[:, 3] = 1.0  # one lit column; a dim grey below half the white counts as background
    t[:, 15] = 0.4
    pot = haze_potential(t, margin_px=1.0)
    np.testing.assert_array_equal(pot[:, 3], 0.0)  # on the stroke
    np.testing.assert_array_equal(pot[:, 4], 0.0)  # within the margin
    np.testing.assert_allclose(pot[4, 5:], np.arange(1, 16))  # one more per pixel away
    np.testing.assert_allclose(pot[4, :3], [2.0, 1.0, 0.0])
    np.testing.assert_allclose(haze_potential(t, 1.0, px_scale=4.0), 4.0 * pot)


def test_haze_weight_is_auto_for_line_art_off_for_photographs_and_can_be_overridden():
    t = text_like()
    assert auto.resolved_haze_weight(None, t, "cube") == auto.LINE_ART_HAZE_WEIGHT > 0
    assert (auto.resolved_haze_weight(None, t, "hemisphere")
            == auto.LINE_ART_HAZE_WEIGHT_BY_SHAPE["hemisphere"] > 0)
    photo = np.random.default_rng(0).uniform(0.0, 1.0, (32, 32))
    assert auto.resolved_haze_weight(None, photo, "cube") == 0.0
    assert auto.resolved_haze_weight(2.5, photo, "cube") == 2.5
    assert auto.resolved_haze_weight(0.0, t, "cube") == 0.0


def test_margin_density_sends_a_photographs_margin_light_into_the_picture_on_the_cube():
    assert auto.margin_density(text_like(), "cube") == 1.0  # line art keeps its margin
    assert auto.margin_density(photo_like(), "cube") == auto.PHOTO_MARGIN_DENSITY_BY_SHAPE[
        "cube"] < 1.0
    assert auto.margin_density(photo_like(), "hemisphere") == 1.0
    sh = Shape.make("cube")
    t = photo_like()
    tau, _ = _canvas_density(sh, sh.default_extent(1.0), t, 0.0, margin=0.3)
    pr = (tau.shape[0] - t.shape[0]) // 2
    pc = (tau.shape[1] - t.shape[1]) // 2
    inner = tau[pr:pr + t.shape[0], pc:pc + t.shape[1]]
    np.testing.assert_allclose(tau.sum() - inner.sum(), 0.3 * (tau.size - t.size))


def test_a_photographs_start_on_the_cube_brings_more_light_into_the_picture():
    from worker.engine.pipeline.ot import ot_transport_map

    sh = Shape.make("cube")
    ext = sh.default_extent(1.0)
    share = {}
    for m in (1.0, 0.3):
        X, Y = ot_transport_map(sh, 300.0, ext, photo_like(), (32, 32), margin=m)
        inside = (np.abs(X) <= ext[0] / 2) & (np.abs(Y) <= ext[1] / 2)
        share[m] = inside.mean()
    assert share[0.3] > share[1.0] + 0.1, share


def test_a_photographs_plate_reach_is_longer_than_line_arts():
    """auto.plate_reach_mm: line art keeps PLATE_REACH_MM, a photograph reaches
    PHOTO_PLATE_REACH_MM, so the start's density 18 mm beside a photograph is still well
    under the flat top's while line art's is back to it."""
    assert auto.plate_reach_mm(text_like()) == auto.PLATE_REACH_MM
    assert auto.plate_reach_mm(photo_like()) == auto.PHOTO_PLATE_REACH_MM > 20.0
    sh = Shape.make("hemisphere")
    t = photo_like()
    ext = sh.default_extent(1.5)
    dens = {}
    for r in (auto.PLATE_REACH_MM, auto.PHOTO_PLATE_REACH_MM):
        tau, (hx, hy) = _canvas_density(sh, ext, t, 0.02, auto.PLATE_MARGIN_DENSITY, r)
        row = int(round((hy - ext[1] / 2 - 18.0) / (2 * hy) * tau.shape[0]))  # 18 mm above
        dens[r] = float(tau[row, tau.shape[1] // 2])
    assert dens[auto.PLATE_REACH_MM] == pytest.approx(1.0)
    assert dens[auto.PHOTO_PLATE_REACH_MM] < 0.9


@pytest.mark.parametrize("preset", ["standard", "fine"])
def test_the_box_shapes_and_the_half_cylinder_take_a_finer_heightmap(preset):
    """standard and fine design the cube, the prism and the half-cylinder on a 512 px last
    heightmap over four coarse-to-fine steps (32 .. 512 px), the hemisphere on 256 over
    three; the CLI's and the API form's parameters agree, and a request's own resolution
    wins."""
    from core.form import build_params

    for shape in ("cube", "rectangular_prism", "half_cylinder", "hemisphere"):
        want = (256, 3) if shape == "hemisphere" else (512, 4)
        p = DesignParams.from_preset(preset, shape=shape)
        assert (p.heightmap_res, p.upsampling_steps) == want
        assert p.heightmap_res >> p.upsampling_steps == 32  # the same first level
        form = build_params({"preset": preset, "shape": shape})
        assert (form.heightmap_res, form.upsampling_steps) == want
    own = DesignParams.from_preset(preset, shape="cube", heightmap_res=256, upsampling_steps=3)
    assert (own.heightmap_res, own.upsampling_steps) == (256, 3)
    assert build_params({"preset": preset, "shape": "cube", "heightmap_res": "128"}
                        ).heightmap_res == 128
    draft = DesignParams.from_preset("draft", shape="cube")
    assert (draft.heightmap_res, draft.upsampling_steps) == (64, 2)
