"""The optimal-transport start: its caustic resembles the target; sane heights."""

import numpy as np
import pytest

from worker.engine.geometry.shapes import Shape
from worker.engine.render.backend import init_mitsuba

mi = init_mitsuba()

from worker.engine.pipeline.ot import flat_landing, ot_initial_heightmap  # noqa: E402
from worker.engine.render.fastrender import FastRenderer  # noqa: E402

LIGHT, IOR, R = 300.0, 1.35, 64


def _targets():
    yy, xx = np.mgrid[0:R, 0:R]
    rr = np.hypot(xx - R / 2 + 0.5, yy - R / 2 + 0.5) / R
    ring = np.exp(-(((rr - 0.28) / 0.06) ** 2))
    blob = np.exp(-(((xx - 0.35 * R) / (0.12 * R)) ** 2 + ((yy - 0.4 * R) / (0.25 * R)) ** 2))
    return {"ring": ring, "blob": blob}


def _check(kind, name):
    sh = Shape.make(kind)
    ext = sh.default_extent(1.0)
    tgt = _targets()[name]
    grid = sh.grid_shape(64)
    h = ot_initial_heightmap(sh, LIGHT, IOR, ext, tgt, grid)
    assert h.shape == grid and np.isfinite(h).all()
    x, y = sh.grid_xy(*grid)
    fade = sh.fade(x, y)
    rim = sh.contains(x, y) & (fade < 0.1)
    assert np.abs((fade * h)[rim]).max() < 0.1 * np.abs(h).max() + 1e-9  # displacement
    img = FastRenderer(sh, LIGHT, IOR, ext, (R, R), 8).render(mi.TensorXf(h.astype(np.float32)))
    return float(np.corrcoef(img.numpy().ravel(), tgt.ravel())[0, 1])


@pytest.mark.parametrize("name", ["ring", "blob"])
def test_ot_cube_correlates(name):
    assert _check("cube", name) > 0.6


def test_ot_hemisphere_correlates():
    assert _check("hemisphere", "ring") > 0.6


def test_ot_respects_height_bounds():
    from worker.engine.pipeline.optimize import height_bounds

    sh = Shape.make("hemisphere")
    grid = sh.grid_shape(48)
    h = ot_initial_heightmap(sh, LIGHT, IOR, sh.default_extent(1.0), _targets()["blob"], grid,
                             max_abs_mm=12.0)
    lo, hi = height_bounds(sh, grid, 12.0)
    assert np.all(h >= lo - 1e-4) and np.all(h <= hi + 1e-4)


def test_uniform_target_gives_near_zero_heights():
    sh = Shape.make("cube")
    grid = sh.grid_shape(48)
    fx, _ = flat_landing(sh, LIGHT, IOR, grid)
    half = float(fx[grid[0] // 2, -1])  # where the flat top sends its edge's midpoint
    ext, flat = (2 * half, 2 * half), np.ones((32, 32))
    h = ot_initial_heightmap(sh, LIGHT, IOR, ext, flat, grid, refine_steps=0)
    assert np.isfinite(h).all()
    assert np.abs(h).max() < 1.0
    # the image refinement may correct the flat top's own falloff (and adds some sampling
    # noise), but stays small
    h = ot_initial_heightmap(sh, LIGHT, IOR, ext, flat, grid)
    assert np.isfinite(h).all() and np.abs(h).max() < 2.0


def test_the_device_flow_moves_points_as_scipy_interpolation_would():
    """``ot._flow`` (Dr.Jit) against the same RK2 steps with scipy's bilinear
    ``map_coordinates`` (mode "nearest"), on random fields and points that start and wander
    beyond the outer pixel centres."""
    from scipy import ndimage

    from worker.engine.pipeline.ot import _flow

    rng = np.random.default_rng(3)
    H, W, n, steps = 23, 31, 500, 8
    sig, tau = rng.uniform(0.2, 2.0, (H, W)), rng.uniform(0.2, 2.0, (H, W))
    gr, gc = rng.normal(0, 3.0, (H, W)), rng.normal(0, 3.0, (H, W))
    r0, c0 = rng.uniform(-0.5, H - 0.5, n), rng.uniform(-0.5, W - 0.5, n)
    floor = 0.3

    def at(a, rr, cc):
        return ndimage.map_coordinates(a, [rr, cc], order=1, mode="nearest")

    def vel(rr, cc, t):
        rho = np.maximum((1 - t) * at(sig, rr, cc) + t * at(tau, rr, cc), floor)
        return at(gr, rr, cc) / rho, at(gc, rr, cc) / rho

    r, c, dt = r0.copy(), c0.copy(), 1.0 / steps
    for k in range(steps):
        vr, vc = vel(r, c, k * dt)
        vr, vc = vel(np.clip(r + 0.5 * dt * vr, 0, H - 1), np.clip(c + 0.5 * dt * vc, 0, W - 1),
                     (k + 0.5) * dt)
        r, c = np.clip(r + dt * vr, -0.5, H - 0.5), np.clip(c + dt * vc, -0.5, W - 0.5)
    got_r, got_c = _flow(r0, c0, sig, tau, gr, gc, floor, steps)
    assert np.abs(r - r0).max() > 1.0  # the points did move
    np.testing.assert_allclose(got_r, r, atol=1e-9)
    np.testing.assert_allclose(got_c, c, atol=1e-9)


def test_a_photographs_start_sends_the_hemispheres_caps_into_the_picture():
    """With the whole plate, a photograph's start (auto.plate_reach_mm) sends the light of
    the hemisphere's caps beside a 3:2 picture into it: more of the start's light lands in
    the picture than with line art's reach (0.82 against 0.70 here)."""
    from worker.engine.pipeline import auto
    from worker.engine.pipeline.plate import window

    sh = Shape.make("hemisphere")
    H, W = 32, 48
    yy, xx = np.mgrid[0:H, 0:W]
    photo = 0.25 + 0.5 * (0.5 + 0.5 * np.sin(5 * xx / (W - 1)) * np.cos(3 * yy / (H - 1)))
    ext = sh.default_extent(W / H)
    win = window(sh, ext, (H, W))
    grid = sh.grid_shape(64)
    reach = auto.plate_reach_mm(photo)
    assert reach == auto.PHOTO_PLATE_REACH_MM > auto.PLATE_REACH_MM
    shares = {}
    for r in (auto.PLATE_REACH_MM, reach):
        h = ot_initial_heightmap(sh, LIGHT, IOR, ext, photo, grid,
                                 margin=auto.margin_density(photo, "hemisphere", True),
                                 reach_mm=r)
        img = FastRenderer(sh, LIGHT, IOR, win.extent_mm, win.image_hw, 16).render(
            mi.TensorXf(h.astype(np.float32))).numpy()
        shares[r] = float(win.crop(img).sum() / img.sum())
    assert shares[reach] > shares[auto.PLATE_REACH_MM] + 0.06, shares


def test_only_a_photographs_start_is_refined_on_the_image(tmp_path, monkeypatch):
    """The design's optimal-transport start runs the image refinement (ot.refine_image) for
    a photograph and not for line art (auto.start_refines_image), whose strokes' light it
    scatters into a haze the optimiser never gathers."""
    from worker.engine import design as d
    from worker.engine.params import DesignParams
    from worker.engine.pipeline import auto, ot

    yy, xx = np.mgrid[0:96, 0:96]
    bars = ((xx // 12) % 2 == 0) & (yy > 20) & (yy < 76)  # two-tone: line art
    line_art = np.where(bars, 1.0, 0.0)
    photo = 0.25 + 0.5 * (0.5 + 0.5 * np.sin(5 * xx / 95) * np.cos(3 * yy / 95))
    assert not auto.start_refines_image(line_art) and auto.start_refines_image(photo)
    real = ot.refine_image
    calls = []

    def spy(*args, **kwargs):  # the real refinement, counted
        calls.append(kwargs.get("steps"))
        return real(*args, **kwargs)

    monkeypatch.setattr(ot, "refine_image", spy)
    prm = DesignParams.from_preset("draft", shape="hemisphere")
    for target, refined in ((line_art, False), (photo, True)):
        calls.clear()
        run = d._Run(d.plan(target, prm), tmp_path / str(refined), None, None)
        start = d._ot_start(run, d._start(run))
        assert np.isfinite(start.detail).all()
        assert calls == ([ot.REFINE_STEPS] if refined else [])
