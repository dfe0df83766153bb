"""The image term scores the render as every figure is judged (optimize.judged_loss)."""

from __future__ import annotations

import numpy as np
import pytest
from scipy import ndimage

from worker.engine.checks.metrics import JUDGE_BLUR_PX, judged
from worker.engine.params import DesignParams
from worker.engine.render.backend import init_mitsuba


def test_the_loss_blur_is_the_figures_blur():
    """``_judged`` on the device is ``metrics.judged`` (scipy's Gaussian, reflected at the
    border) within 5e-4 of the brightest pixel (its taps stop at 3 sigma), with light
    on its border; at a coarse level's half size it is half the pixels' blur."""
    mi = init_mitsuba()
    import drjit as dr

    from worker.engine.pipeline.optimize import _judged, judged_kernel

    img = np.random.default_rng(4).random((48, 64)).astype(np.float32)
    img[:, :3] += 5.0  # a bright border, where the reflection matters
    got = _judged(dr, mi.TensorXf(img), judged_kernel(JUDGE_BLUR_PX)).numpy()
    np.testing.assert_allclose(got, judged(img), atol=5e-4 * float(img.max()))
    half = _judged(dr, mi.TensorXf(img), judged_kernel(JUDGE_BLUR_PX / 2)).numpy()
    np.testing.assert_allclose(half, ndimage.gaussian_filter(img.astype(np.float64), 0.5),
                               atol=5e-4 * float(img.max()))
    assert judged_kernel(0.0) is None


def test_the_image_term_is_the_squared_error_of_the_judged_render():
    """With a kernel the image term is the mean squared error of the blurred render (unit
    mean) against the target, with RAW_SHARE of the raw one's (no detail finer than the blur
    goes unseen); without, the poster's raw Eq. (1)."""
    mi = init_mitsuba()
    import drjit as dr

    from worker.engine.pipeline.optimize import RAW_SHARE, _loss_terms, judged_kernel

    rng = np.random.default_rng(5)
    img = rng.random((32, 32)).astype(np.float32)
    img[10:20, 10:20] += 3.0
    t = np.zeros((32, 32))
    t[10:20, 10:20] = 1.0
    t_unit = t * t.size / t.sum()
    h = mi.TensorXf(np.zeros((8, 8), np.float32))

    def term(kernel):
        li, _ = _loss_terms(dr, h, mi.TensorXf(img), mi.TensorXf(t_unit.astype(np.float32)),
                            None, None, 0.0, 0.0, 0.0, float(t.size), float(t.size), kernel)
        return float(li.array[0])

    unit = img / img.mean()
    raw = np.mean((unit - t_unit) ** 2)
    blurred = np.mean((judged(unit) - t_unit) ** 2)
    assert 0.0 < RAW_SHARE < 1.0
    assert term(judged_kernel(JUDGE_BLUR_PX)) == pytest.approx(
        (1.0 - RAW_SHARE) * blurred + RAW_SHARE * raw, rel=1e-3)
    assert term(None) == pytest.approx(raw, rel=1e-4)
    assert abs(blurred - raw) > 0.05 * raw  # the two differ, so the test tells them apart


def test_every_preset_but_the_posters_judges_its_loss_and_a_tag_does_not():
    """None is on; paper keeps the poster's raw loss, and a tag's design the raw one too (a
    reader reads the render as it is), unless the request says otherwise."""
    from worker.engine.pipeline.plan import plan
    from worker.engine.tag import design_target

    for name in ("draft", "standard", "fine"):
        assert DesignParams.from_preset(name).judged_loss is None
    assert DesignParams.from_preset("paper").judged_loss is False
    tag = DesignParams.from_preset("standard", tag="JELLY-7Q")
    assert plan(design_target(None, tag), tag).params.judged_loss is False
    own = tag.model_copy(update={"judged_loss": True})
    assert plan(design_target(None, own), own).params.judged_loss is True
    picture = DesignParams.from_preset("standard")
    assert plan(np.ones((32, 32)), picture).params.judged_loss is None


def test_the_low_pass_term_charges_the_lights_large_scale_balance():
    """``low`` = (weight, k) adds weight times the squared error of the k x k block means,
    each block counted for its k^2 pixels: a render whose left half is 20 % too bright and
    its right 20 % too dark pays for it; pixel-scale noise of about the same squared error
    pays next to nothing; weight 0 is the term off."""
    mi = init_mitsuba()
    import drjit as dr

    from worker.engine.pipeline.optimize import _block_mean, _loss_terms

    rng = np.random.default_rng(6)
    t = 0.5 + rng.random((40, 48))
    t_unit = t / t.mean()
    tilted = t_unit.copy()
    tilted[:, :24] *= 1.2
    tilted[:, 24:] *= 0.8
    tilted /= tilted.mean()
    noisy = t_unit + rng.choice([-1.0, 1.0], t.shape) * np.sqrt(np.mean((tilted - t_unit) ** 2))
    h = mi.TensorXf(np.zeros((8, 8), np.float32))
    blocks = _block_mean(dr, mi.TensorXf(t.astype(np.float32)), 8).numpy()
    np.testing.assert_allclose(blocks, t[:40, :48].reshape(5, 8, 6, 8).mean(axis=(1, 3)),
                               rtol=1e-5)

    def term(img, low):
        li, _ = _loss_terms(dr, h, mi.TensorXf(img.astype(np.float32)),
                            mi.TensorXf(t_unit.astype(np.float32)), None, None, 0.0, 0.0, 0.0,
                            float(t.size), float(t.size), None, low)
        return float(li.array[0])

    for img in (tilted, noisy):
        off = term(img, None)
        assert off == pytest.approx(np.mean((img / img.mean() - t_unit) ** 2), rel=1e-3)
        coarse = (img / img.mean() - t_unit).reshape(5, 8, 6, 8).mean(axis=(1, 3))
        assert term(img, (4.0, 8)) == pytest.approx(off + 4.0 * 64 * np.sum(coarse ** 2)
                                                    / t.size, rel=1e-3)
    assert term(tilted, (4.0, 8)) > 4.0 * term(tilted, None)  # the tilt: mostly coarse
    assert term(noisy, (4.0, 8)) < 1.2 * term(noisy, None)  # the noise: next to none


def test_the_low_pass_term_is_on_for_a_photograph_but_on_the_hemisphere():
    from worker.engine.pipeline.auto import resolved_low_pass_weight

    yy, xx = np.mgrid[:64, :64]
    photo = 0.2 + 0.6 * (xx + yy) / 126.0
    text = (xx // 8 % 2 == 0).astype(float)
    for shape in ("cube", "half_cylinder", "rectangular_prism"):
        assert resolved_low_pass_weight(None, photo, shape) > 0
    assert resolved_low_pass_weight(None, photo, "hemisphere") == 0
    assert resolved_low_pass_weight(None, text, "cube") == 0
    assert resolved_low_pass_weight(2.5, text, "hemisphere") == 2.5
