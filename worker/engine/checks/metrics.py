"""Fidelity of a caustic against its target (numpy and scikit-image only).

The convention of every figure the product reports (result.json's ``fidelity``, ``printed``
and ``tolerance`` blocks, the page, recipe.md's lamp guidance): the render is blurred by a
Gaussian of ``JUDGE_BLUR_PX`` (1 px) and then scored against the unblurred target
(``judged_figures``), from a render of as many rays as the verification's (``verify_spp``;
64 a pixel in the standard preset: within 0.03 of a 4M-ray render, benchmarks/figures_check.py).
Beside each, ``ceiling``: what a perfect caustic, the target itself, scores so judged.
"""

from __future__ import annotations

import numpy as np
from scipy import ndimage
from skimage.metrics import structural_similarity


def unit_mean(img: np.ndarray) -> np.ndarray:
    """The image scaled to mean 1 (the light's power is arbitrary); zeros stay zeros."""
    img = np.asarray(img, np.float64)
    m = float(img.mean())
    return img / m if m > 0 else np.zeros_like(img)


def pearson(a: np.ndarray, b: np.ndarray) -> float:
    """Pearson correlation of two images (0 when either is constant)."""
    a = np.asarray(a, np.float64).ravel() - np.mean(a)
    b = np.asarray(b, np.float64).ravel() - np.mean(b)
    den = float(np.sqrt((a * a).sum() * (b * b).sum()))
    return float((a * b).sum() / den) if den > 0 else 0.0


def ssim(caustic: np.ndarray, target: np.ndarray) -> float:
    """SSIM of the two images after both are scaled to unit mean.

    The data range is the target's range after scaling, so the figure does not depend on the
    light's power; the caustic is clipped to it.
    """
    t = unit_mean(target)
    c = unit_mean(caustic)
    hi = float(t.max())
    if hi <= 0:
        raise ValueError("the target is black; SSIM is undefined")
    return float(structural_similarity(np.clip(c, 0, hi), t, data_range=hi))


def fidelity(caustic: np.ndarray, target: np.ndarray, blur_px: float = 0.0) -> dict[str, float]:
    """SSIM and correlation of a caustic against the target of the same size.

    ``blur_px`` > 0 applies a small Gaussian to the caustic first (to look past ray noise of
    a Monte Carlo render; reported as such).
    """
    if caustic.shape != target.shape:
        raise ValueError(f"caustic {caustic.shape} and target {target.shape} differ in size")
    c = ndimage.gaussian_filter(caustic, blur_px) if blur_px > 0 else caustic
    return {"ssim": ssim(c, target), "correlation": pearson(c, target)}


JUDGE_BLUR_PX = 1.0  # the Gaussian (sigma, px) every reported figure blurs the render by


def judged(image: np.ndarray) -> np.ndarray:
    """The render as the product's figures see it: blurred by ``JUDGE_BLUR_PX`` (it looks
    past the ray noise of a Monte Carlo render, as a diner's eye does)."""
    return ndimage.gaussian_filter(np.asarray(image, np.float64), JUDGE_BLUR_PX)


def judged_figures(caustic: np.ndarray, target: np.ndarray) -> dict[str, float]:
    """SSIM and correlation (to 4 places) of ``judged(caustic)`` against ``target``: the
    figures result.json reports."""
    f = fidelity(judged(caustic), target)
    return {"ssim": round(f["ssim"], 4), "correlation": round(f["correlation"], 4)}


def ceiling(target: np.ndarray) -> dict[str, float]:
    """What a perfect caustic of ``target`` scores under ``judged_figures``: the target
    itself blurred as the render is. No render can do better on average; sharp line art
    loses most to the blur, a photograph's soft tones little."""
    return judged_figures(target, target)


def stroke_distance(target: np.ndarray) -> np.ndarray:
    """(H, W) float: each pixel's distance in pixels from the nearest lit pixel of the
    target (lit: brighter than half the target's white; 0 on the strokes)."""
    t = np.asarray(target, np.float64)
    return ndimage.distance_transform_edt(t <= 0.5 * float(t.max()))


def stray_light(caustic: np.ndarray, target: np.ndarray, px: float = 3.0) -> float:
    """The share of the picture's light that lands more than ``px`` pixels from every lit
    pixel of the target (``stroke_distance``): the haze over a dark
    background that correlation forgives and SSIM and a diner do not. In [0, 1]; a figure
    for line art and text (a photograph's dark greys count as background)."""
    if caustic.shape != target.shape:
        raise ValueError(f"caustic {caustic.shape} and target {target.shape} differ in size")
    t = np.asarray(target, np.float64)
    top = float(t.max())
    if not top > 0:
        raise ValueError("the target is black; there is no picture to judge")
    far = stroke_distance(t) > px
    c = np.clip(np.asarray(caustic, np.float64), 0.0, None)
    total = float(c.sum())
    return float(c[far].sum() / total) if total > 0 else 0.0
