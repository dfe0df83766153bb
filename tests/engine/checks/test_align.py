"""The alignment the tolerance report compares after (``worker.engine.checks.align``): a known shift
and scale recovered, the warp against scipy's resampling, and the figures at the alignment
against numpy's correlation. No Mitsuba."""

from __future__ import annotations

import numpy as np
import pytest
from scipy import ndimage

from worker.engine.checks.align import MAX_SCALE_CHANGE, align, aligned_figures


def test_alignment_recovers_a_known_shift_and_scale():
    H_, W_ = 128, 160
    r, c = np.mgrid[0:H_, 0:W_]
    target = ((np.hypot(r - 64, c - 80) < 30) & (np.hypot(r - 64, c - 80) > 18)) * 1.0
    target[20:30, 100:140] = 1.0
    ext = (80.0, 64.0)  # 0.5 mm pixels
    # the picture moved 3 mm to +x and 2 mm to +y (toward row 0) and scaled 1.04
    s, sx_px, sy_px = 1.04, 6.0, -4.0
    cy, cx = (H_ - 1) / 2, (W_ - 1) / 2
    img = ndimage.map_coordinates(target, [cy + (r - cy - sy_px) / s, cx + (c - cx - sx_px) / s],
                                  order=1)
    img = ndimage.gaussian_filter(img, 1.0)
    al = align(img, target, ext)
    assert al.shift_mm == pytest.approx((3.0, 2.0), abs=0.15)
    assert al.scale == pytest.approx(1.04, abs=0.005)
    fig = aligned_figures(img, target, ext)
    raw = np.corrcoef(img.ravel(), target.ravel())[0, 1]
    assert fig["correlation"] > 0.9 > raw
    # a picture already in place is left in place
    still = align(ndimage.gaussian_filter(target, 1.0), target, ext)
    assert still.shift_mm == pytest.approx((0.0, 0.0), abs=0.1)
    assert still.scale == pytest.approx(1.0, abs=0.005)


@pytest.mark.parametrize("hw", [(128, 160), (33, 20), (2, 5)])
def test_alignment_warp_is_bilinear_resampling_zero_outside(hw):
    """The alignment's separable warp is scipy's order-1, constant-mode resampling."""
    from worker.engine.checks.align import _warp

    rng = np.random.default_rng(3)
    img = rng.random(hw)
    H_, W_ = hw
    r, c = np.mgrid[0:H_, 0:W_].astype(float)
    cy, cx = (H_ - 1) / 2, (W_ - 1) / 2
    for (dx, dy), s in (((0.0, 0.0), 1.0), ((3.3, -2.7), 1.1), ((-10.5, 4.2), 0.8),
                        ((0.5, 0.5), 1.25)):
        ref = ndimage.map_coordinates(img, [cy + s * (r - cy) + dy, cx + s * (c - cx) + dx],
                                      order=1, mode="constant", cval=0.0)
        assert np.abs(_warp(img, (dx, dy), s) - ref).max() < 1e-12


def _ring(hw: tuple[int, int] = (64, 80)) -> np.ndarray:
    r, c = np.mgrid[0:hw[0], 0:hw[1]]
    d = np.hypot(r - hw[0] / 2 + 3, c - hw[1] / 2 - 5)  # off centre: a scale moves it
    return ndimage.gaussian_filter(((d > 9) & (d < 15)) * 1.0, 1.0) + 0.05


def test_aligned_figures_are_numpys_correlation_at_the_alignment():
    """aligned_figures' correlation is numpy's corrcoef of the target and the picture,
    blurred 1 px (the figures' convention) and resampled (scipy) at the shift and scale it
    reports, rounded as reported."""
    target = _ring()
    H_, W_ = target.shape
    ext = (40.0, 32.0)  # 0.5 mm pixels
    r, c = np.mgrid[0:H_, 0:W_].astype(float)
    cy, cx = (H_ - 1) / 2, (W_ - 1) / 2
    # the picture moved 2 px to +x, 3 px toward row 0 (+y), scaled 0.95, 30 times as bright
    src = [cy + (r - cy + 3.0) / 0.95, cx + (c - cx - 2.0) / 0.95]
    img = ndimage.map_coordinates(target, src, order=1) * 30.0
    fig = aligned_figures(img, target, ext)
    assert set(fig) == {"ssim", "correlation", "shift_mm", "scale"}
    sx, sy = fig["shift_mm"]
    s = fig["scale"]
    back = [cy + s * (r - cy) - sy / 0.5, cx + s * (c - cx) + sx / 0.5]
    warped = ndimage.map_coordinates(ndimage.gaussian_filter(img, 1.0), back, order=1,
                                     mode="constant", cval=0.0)
    want = np.corrcoef(warped.ravel(), target.ravel())[0, 1]
    assert fig["correlation"] == pytest.approx(want, abs=2e-3)
    assert fig["shift_mm"] == pytest.approx([1.0, 1.5], abs=0.15)
    assert fig["scale"] == pytest.approx(0.95, abs=0.01)
    assert fig["correlation"] > np.corrcoef(img.ravel(), target.ravel())[0, 1] + 0.1


def test_alignment_never_scores_below_none_and_refuses_other_sizes():
    target = _ring()
    rng = np.random.default_rng(4)
    noise = rng.random(target.shape)  # nothing to align: left as it is, or better
    al = align(noise, target, (40.0, 32.0))
    plain = np.corrcoef(noise.ravel(), target.ravel())[0, 1]
    assert np.corrcoef(al.image.ravel(), target.ravel())[0, 1] >= plain - 1e-12
    assert abs(al.scale - 1.0) <= MAX_SCALE_CHANGE
    flat = align(np.full(target.shape, 2.0), target, (40.0, 32.0))  # nothing to correlate
    assert flat.shift_mm == (0.0, 0.0) and flat.scale == 1.0
    np.testing.assert_array_equal(flat.image, np.full(target.shape, 2.0))
    with pytest.raises(ValueError, match="same 2-D size"):
        align(target[:-1], target, (40.0, 32.0))


def _moved(target: np.ndarray, dx_px: float, dy_px: float, s: float) -> np.ndarray:
    """The target moved dx px to +x, dy px toward row 0 (+y) and scaled s about the centre."""
    H_, W_ = target.shape
    r, c = np.mgrid[0:H_, 0:W_].astype(float)
    cy, cx = (H_ - 1) / 2, (W_ - 1) / 2
    return ndimage.map_coordinates(target, [cy + (r - cy + dy_px) / s, cx + (c - cx - dx_px) / s],
                                   order=1, mode="nearest")


@pytest.mark.parametrize("dx, dy", [(11.0, -7.0), (-9.0, 12.0)])
def test_alignment_finds_a_large_shift(dx, dy):
    """A shift of many pixels (beyond the refinement's reach: the FFT's coarse search finds
    it) in either direction, in a picture whose sides differ."""
    target = _ring((72, 96))
    al = align(_moved(target, dx, dy, 1.0) * 3.0, target, (48.0, 36.0))  # 0.5 mm pixels
    assert al.shift_mm == pytest.approx((dx * 0.5, dy * 0.5), abs=0.15)
    assert al.scale == pytest.approx(1.0, abs=0.01)


@pytest.mark.parametrize("s, kept", [(1.32, 1.0 + MAX_SCALE_CHANGE), (0.7, 1.0 - MAX_SCALE_CHANGE)])
def test_alignment_stops_its_scale_at_the_limit(s, kept):
    """A picture scaled beyond the search's limit is aligned at that limit, not past it."""
    target = _ring((96, 96))
    al = aligned_figures(_moved(target, 0.0, 0.0, s), target, (48.0, 48.0))
    assert al["scale"] == pytest.approx(kept, abs=1e-4)


def test_aligned_figures_are_rounded_as_reported():
    target = _ring()
    fig = aligned_figures(_moved(target, 2.0, 3.0, 0.95) * 30.0, target, (40.0, 32.0))
    for key, digits in (("ssim", 4), ("correlation", 4), ("scale", 4)):
        assert isinstance(fig[key], float) and fig[key] == round(fig[key], digits)
        assert fig[key] != round(fig[key], digits - 1), (key, fig[key])  # no fewer digits
    assert all(isinstance(v, float) and v == round(v, 2) for v in fig["shift_mm"])
    assert any(v != round(v, 1) for v in fig["shift_mm"])
    # the SSIM is skimage's of the aligned picture, blurred 1 px first (unit mean, clipped to
    # the target's white)
    from skimage.metrics import structural_similarity

    blurred = ndimage.gaussian_filter(_moved(target, 2.0, 3.0, 0.95) * 30.0, 1.0)
    al = align(blurred, target, (40.0, 32.0))
    t, c = target / target.mean(), al.image / al.image.mean()
    want = structural_similarity(np.clip(c, 0, t.max()), t, data_range=float(t.max()))
    assert fig["ssim"] == pytest.approx(want, abs=1e-4)
