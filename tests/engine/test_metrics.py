"""The figures' convention (worker/engine/metrics.py) against independent references."""

from __future__ import annotations

import numpy as np
import pytest
from scipy import ndimage

from worker.engine.metrics import ceiling, judged_figures, pearson, ssim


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
