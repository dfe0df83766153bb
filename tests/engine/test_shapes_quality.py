"""Every shape sharp: the extent's margin, where the rejected light goes, the per-target
lambda. Properties at tiny resolutions (numpy; one tiny fast-renderer design)."""

from __future__ import annotations

import numpy as np
import pytest

from worker.engine import auto
from worker.engine.ot import _canvas_density
from worker.engine.params import DesignParams
from worker.engine.shapes import DEFAULT_FILL, Shape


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
    # the hemisphere keeps mapping its disk onto the extent itself
    hemi = Shape.make("hemisphere")
    assert _canvas_density(hemi, hemi.default_extent(1.0), t, 0.0)[0].shape == t.shape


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
