"""The figures' convention (worker/engine/checks/metrics.py) against independent references: SSIM
written from the paper, numpy's Pearson coefficient, skimage's SSIM, scipy's filters and
distances, sums by hand."""

from __future__ import annotations

import numpy as np
import pytest
from scipy import ndimage
from skimage.metrics import structural_similarity

from worker.engine.checks import metrics
from worker.engine.checks.metrics import ceiling, judged_figures, pearson, ssim


def _ssim_by_hand(x: np.ndarray, y: np.ndarray, data_range: float) -> float:
    """Wang, Bovik, Sheikh and Simoncelli (2004), eq. 13, over 7 x 7 uniform windows with
    the sample (n - 1) covariances and K1 = 0.01, K2 = 0.03, averaged over the windows that
    lie wholly inside the image: written here from the paper, not from scikit-image."""
    n = 7
    win = np.lib.stride_tricks.sliding_window_view
    wx = win(x, (n, n)).reshape(-1, n * n)
    wy = win(y, (n, n)).reshape(-1, n * n)
    mx, my = wx.mean(1), wy.mean(1)
    vx, vy = wx.var(1, ddof=1), wy.var(1, ddof=1)
    cxy = ((wx - mx[:, None]) * (wy - my[:, None])).sum(1) / (n * n - 1)
    c1, c2 = (0.01 * data_range) ** 2, (0.03 * data_range) ** 2
    s = ((2 * mx * my + c1) * (2 * cxy + c2)) / ((mx ** 2 + my ** 2 + c1) * (vx + vy + c2))
    return float(s.mean())


def _pair(seed: int = 3) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    yy, xx = np.mgrid[0:48, 0:64]
    target = 0.2 + 0.8 * (np.hypot(xx - 32, yy - 24) < 14)
    caustic = ndimage.gaussian_filter(target, 2.0) + 0.25 * rng.random(target.shape)
    return caustic, target


def test_ssim_is_the_papers_on_the_unit_mean_images():
    """metrics.ssim scales both images to unit mean and clips the caustic to the target's
    range (its docstring); on those images it is Wang et al.'s SSIM, computed by hand."""
    caustic, target = _pair()
    t = target / target.mean()
    c = np.clip(caustic / caustic.mean(), 0, t.max())
    want = _ssim_by_hand(c, t, float(t.max()))
    assert ssim(caustic, target) == pytest.approx(want, abs=2e-3)
    assert 0.2 < want < 0.8  # a pair far from equal: a metric that ignores one image fails


def test_ssim_compares_the_caustic_not_the_target_with_itself():
    """Issue 27: an SSIM that scored the target against itself reads 1 for any caustic.
    Here a worse caustic must score lower, and a black-and-white swap far lower."""
    caustic, target = _pair()
    assert ssim(target, target) == pytest.approx(1.0)
    noisier = caustic + 0.5 * np.random.default_rng(5).random(caustic.shape)
    assert ssim(noisier, target) < ssim(caustic, target) < 0.95
    assert ssim(target.max() - target + 0.05, target) < 0.5


def test_judged_figures_blur_the_render_by_one_pixel():
    """The reported figures are the render blurred by a Gaussian of 1 px (scipy's) and
    scored against the unblurred target; the correlation is numpy's own."""
    caustic, target = _pair()
    blurred = ndimage.gaussian_filter(caustic, 1.0)
    f = judged_figures(caustic, target)
    assert f["correlation"] == pytest.approx(np.corrcoef(blurred.ravel(), target.ravel())[0, 1],
                                             abs=1e-4)
    assert f["ssim"] == pytest.approx(ssim(blurred, target), abs=1e-4)
    assert f["correlation"] != pytest.approx(pearson(caustic, target), abs=1e-3)


def test_the_ceiling_is_what_the_blur_leaves_of_a_perfect_caustic():
    """A broad disc keeps nearly all under a 1 px blur; one-pixel stripes (a checkerboard of
    lines) lose most of their contrast: the ceiling tells them apart, and no caustic of the
    stripes does better on average than the stripes themselves."""
    _, disc = _pair()
    stripes = 0.1 + 0.9 * (np.arange(64)[None, :] % 2 == 0) * np.ones((48, 1))
    assert ceiling(disc)["correlation"] > 0.97 and ceiling(disc)["ssim"] > 0.85
    # a 1 px Gaussian keeps exp(-2 pi^2 / 4) < 1 % of a period-2 px pattern's contrast
    assert ceiling(stripes)["ssim"] < 0.5
    assert ceiling(stripes)["correlation"] < ceiling(disc)["correlation"] - 0.3


def _ring_pair(seed: int = 0, hw: tuple[int, int] = (40, 56)) -> tuple[np.ndarray, np.ndarray]:
    """A target (a bright ring on a dim ground) and a noisy, blurred caustic of it."""
    r, c = np.mgrid[0:hw[0], 0:hw[1]]
    d = np.hypot(r - hw[0] / 2, c - hw[1] / 2)
    target = np.where(np.abs(d - 12) < 3, 1.0, 0.1)
    rng = np.random.default_rng(seed)
    caustic = ndimage.gaussian_filter(target, 1.5) * 40.0 + rng.gamma(2.0, 2.0, hw)
    return caustic, target


def test_unit_mean():
    img = np.array([[0.0, 2.0], [4.0, 6.0]])
    np.testing.assert_allclose(metrics.unit_mean(img), img / 3.0)
    dark = metrics.unit_mean(np.zeros((2, 3)))
    assert dark.shape == (2, 3) and dark.dtype == np.float64 and not dark.any()
    # float32 pictures (caustic.npy) come back in float64
    one = metrics.unit_mean(np.array([[1.0, 2.0]], np.float32))
    assert one.dtype == np.float64 and one.tolist() == [[2 / 3, 4 / 3]]


def test_pearson_is_numpys_correlation_coefficient():
    caustic, target = _ring_pair()
    want = np.corrcoef(caustic.ravel(), target.ravel())[0, 1]
    assert metrics.pearson(caustic, target) == pytest.approx(want, abs=1e-12)
    assert metrics.pearson(target, caustic) == pytest.approx(want, abs=1e-12)
    assert metrics.pearson(-caustic, target) == pytest.approx(-want, abs=1e-12)
    # a row-major (H, W) picture and its transpose are different pictures
    rng = np.random.default_rng(1)
    a, b = rng.random((6, 9)), rng.random((6, 9))
    assert metrics.pearson(a, b) == pytest.approx(np.corrcoef(a.ravel(), b.ravel())[0, 1])
    # faint pictures are pictures too (only a constant one has no correlation)
    assert metrics.pearson(a * 1e-4, b * 1e-4) == pytest.approx(
        np.corrcoef(a.ravel(), b.ravel())[0, 1], abs=1e-9)
    # float32 pictures (caustic.npy) are correlated in float64
    a32, b32 = (a * 1e3 + 1e4).astype(np.float32), b.astype(np.float32)
    assert metrics.pearson(a32, b32) == pytest.approx(np.corrcoef(
        a32.astype(np.float64).ravel(), b32.astype(np.float64).ravel())[0, 1], abs=1e-12)
    assert metrics.pearson(np.full((4, 4), 3.0), target[:4, :4]) == 0.0  # constant: 0
    assert metrics.pearson(target[:4, :4], np.full((4, 4), 3.0)) == 0.0


def test_ssim_is_skimages_at_unit_mean_with_the_caustic_clipped():
    caustic, target = _ring_pair()
    t, c = target / target.mean(), caustic / caustic.mean()
    want = structural_similarity(np.clip(c, 0, t.max()), t, data_range=float(t.max()))
    got = metrics.ssim(caustic, target)
    assert got == pytest.approx(want, abs=1e-12)
    assert 0.2 < got < 0.95  # a real comparison, not the target with itself
    # the light's power does not count; the target with itself is 1
    assert metrics.ssim(caustic * 7.5, target * 0.2) == pytest.approx(got, abs=1e-12)
    assert metrics.ssim(target, target) == pytest.approx(1.0, abs=1e-12)
    # a hot pixel above the target's white counts as that white, a negative one as 0
    hot = caustic.copy()
    hot[3, 4] = caustic.max() * 100
    hot[5, 6] = -caustic.max() * 10
    h = hot / hot.mean()
    want_hot = structural_similarity(np.clip(h, 0, t.max()), t, data_range=float(t.max()))
    assert metrics.ssim(hot, target) == pytest.approx(want_hot, abs=1e-12)
    # an even target (white 1 at unit mean) is a target too
    even = np.full(target.shape, 0.3)
    want_even = structural_similarity(np.clip(c, 0, 1.0), np.ones(target.shape), data_range=1.0)
    assert metrics.ssim(caustic, even) == pytest.approx(want_even, abs=1e-12)
    with pytest.raises(ValueError, match="^the target is black; SSIM is undefined$"):
        metrics.ssim(caustic, np.zeros_like(target))


def test_fidelity_and_its_blurred_figures():
    caustic, target = _ring_pair(2)
    f = metrics.fidelity(caustic, target)
    assert f == {"ssim": metrics.ssim(caustic, target),
                 "correlation": pytest.approx(np.corrcoef(caustic.ravel(),
                                                          target.ravel())[0, 1], abs=1e-12)}
    b = metrics.fidelity(caustic, target, blur_px=1.0)
    blurred = ndimage.gaussian_filter(caustic, 1.0)
    assert b["correlation"] == pytest.approx(
        np.corrcoef(blurred.ravel(), target.ravel())[0, 1], abs=1e-12)
    assert b["ssim"] == pytest.approx(metrics.ssim(blurred, target), abs=1e-12)
    assert b["correlation"] > f["correlation"]  # the blur looks past the noise
    with pytest.raises(ValueError, match="differ in size"):
        metrics.fidelity(caustic, target[:-1])


def test_stroke_distance_and_stray_light_by_hand():
    target = np.zeros((9, 12))
    target[4, 2] = 4.0  # one lit pixel
    target[0, 0] = 2.0  # half the white: not lit
    target[8, 0] = 0.2  # dim: not lit
    d = metrics.stroke_distance(target)
    r, c = np.mgrid[0:9, 0:12]
    np.testing.assert_allclose(d, np.hypot(r - 4, c - 2))
    caustic = np.zeros((9, 12))
    caustic[4, 2] = 5.0  # on the stroke
    caustic[4, 5] = 1.0  # 3 px away: near enough
    caustic[4, 6] = 2.0  # 4 px away: stray
    caustic[8, 11] = 2.0  # far: stray
    caustic[0, 1] = -4.0  # negative noise counts as no light
    assert metrics.stray_light(caustic, target) == pytest.approx(4.0 / 10.0)
    assert metrics.stray_light(caustic, target, px=4.0) == pytest.approx(2.0 / 10.0)
    assert metrics.stray_light(caustic * 1e-3, target) == pytest.approx(4.0 / 10.0)  # faint
    assert metrics.stray_light(np.zeros((9, 12)), target) == 0.0
    with pytest.raises(ValueError, match="^the target is black; there is no picture to judge$"):
        metrics.stray_light(caustic, np.zeros((9, 12)))
    with pytest.raises(ValueError, match="differ in size"):
        metrics.stray_light(caustic[:, :-1], target)


def test_judged_figures_blur_float32_renders_in_float64_and_round_to_4_places():
    """caustic.npy is float32: the 1 px blur runs in float64 (scipy keeps its input's type),
    and the reported figures carry 4 decimals."""
    caustic, target = _ring_pair(5)  # figures of four significant decimals
    c32 = caustic.astype(np.float32)
    blurred = metrics.judged(c32)
    assert blurred.dtype == np.float64
    np.testing.assert_allclose(blurred, ndimage.gaussian_filter(c32.astype(np.float64), 1.0),
                               rtol=0, atol=1e-12)
    f = judged_figures(c32, target)
    for key in ("ssim", "correlation"):
        assert f[key] == round(f[key], 4) and f[key] != round(f[key], 3), (key, f[key])
