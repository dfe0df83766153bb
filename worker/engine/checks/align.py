"""The picture as a diner sees it: a rendered caustic compared with its target after the best
whole-picture shift and scale.

A lamp hung a little off the axis or off its height moves or scales the whole picture by a
millimetre or so; nobody at the table notices that, but a pixel-by-pixel comparison
punishes it hard. ``align`` finds the shift (mm on the plate) and the scale about the
extent's centre that make the rendered picture correlate best with the target, and
``aligned_figures`` scores the picture so aligned.

Convention: the rendered picture is the target moved by ``shift_mm`` and scaled by ``scale``
about the centre, ``image(s q + shift) ~ target(q)`` for plate points q (mm; x right, y up,
as in ``shapes``). Images follow the contract of ``shapes`` (row 0 = +y edge, column 0 =
-x edge, pixel-centred over the extent).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy import fft as sp_fft
from scipy import optimize

from .metrics import fidelity, judged, pearson

MAX_SCALE_CHANGE = 0.25  # the search keeps 0.75 <= scale <= 1.25
MAX_SHIFT_FRACTION = 0.25  # and the shift within a quarter of the extent


@dataclass(frozen=True)
class Alignment:
    shift_mm: tuple[float, float]  # (x, y) on the plate, mm
    scale: float
    image: np.ndarray  # (H, W) the rendered picture resampled onto the target's pixels


def _warp(image: np.ndarray, shift_px: tuple[float, float], scale: float) -> np.ndarray:
    """image(s q + shift) on the target's pixel grid; shift_px is (columns, rows). Bilinear,
    0 where the source point lies outside the image (``ndimage.map_coordinates`` with
    order 1 and mode "constant", which it equals: tests/engine/checks/test_align.py). The warp is
    separable (rows and columns each move by an affine map of their own index), so the
    weights are computed once per row and once per column, not per pixel; the alignment
    evaluates it about sixty times a picture."""
    H, W = image.shape
    rows = _axis_taps(H, scale, float(shift_px[1]))
    cols = _axis_taps(W, scale, float(shift_px[0]))
    (r0, r1, wr0, wr1), (c0, c1, wc0, wc1) = rows, cols
    top = image[r0][:, c0] * wc0 + image[r0][:, c1] * wc1
    bottom = image[r1][:, c0] * wc0 + image[r1][:, c1] * wc1
    return top * wr0[:, None] + bottom * wr1[:, None]


def _axis_taps(n: int, scale: float, shift: float
               ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Along one axis of n pixels: for each output pixel the two source pixels and their
    weights, both weights 0 where the source point falls outside [0, n - 1]."""
    centre = (n - 1) / 2.0
    src = centre + scale * (np.arange(n, dtype=np.float64) - centre) + shift
    inside = (src >= 0.0) & (src <= n - 1)
    i0 = np.clip(np.floor(src), 0, max(n - 2, 0)).astype(np.int64)
    t = np.clip(src - i0, 0.0, 1.0)
    i1 = np.minimum(i0 + 1, n - 1)
    return i0, i1, np.where(inside, 1.0 - t, 0.0), np.where(inside, t, 0.0)


def align(image: np.ndarray, target: np.ndarray, extent_mm: tuple[float, float]) -> Alignment:
    """The shift (mm) and scale that make ``image`` correlate best with ``target``.

    The integer shift at scale 1 comes from the FFT cross-correlation of the two (zero-mean)
    pictures; Nelder-Mead then refines shift and scale on the bilinearly resampled pictures
    at half resolution; the result is never worse than no alignment at full resolution.
    ``image`` and ``target`` are (H, W) over the same ``extent_mm`` (width x, height y)."""
    img = np.asarray(image, np.float64)
    tgt = np.asarray(target, np.float64)
    if img.shape != tgt.shape or img.ndim != 2:
        raise ValueError(f"image {img.shape} and target {tgt.shape} must be the same 2-D size")
    H, W = img.shape
    px_x, px_y = float(extent_mm[0]) / W, float(extent_mm[1]) / H
    a, b = img - img.mean(), tgt - tgt.mean()
    if not (np.any(a) and np.any(b)):
        return Alignment((0.0, 0.0), 1.0, img)
    # circular cross-correlation, zero-padded: xc[dr, dc] = sum a[q + d] b[q]; padded to
    # n + lim (a fast FFT size), enough that no shift within the limit wraps round
    lim_r, lim_c = int(MAX_SHIFT_FRACTION * H), int(MAX_SHIFT_FRACTION * W)
    size = (sp_fft.next_fast_len(H + lim_r + 1, real=True),
            sp_fft.next_fast_len(W + lim_c + 1, real=True))
    fa = sp_fft.rfft2(a, s=size)
    fb = sp_fft.rfft2(b, s=size)
    xc = sp_fft.irfft2(fa * np.conj(fb), s=size)
    dr = np.r_[0:lim_r + 1, -lim_r:0]
    dc = np.r_[0:lim_c + 1, -lim_c:0]
    sub = xc[np.ix_(dr % size[0], dc % size[1])]
    i, j = np.unravel_index(int(np.argmax(sub)), sub.shape)
    # refined on the pictures halved (block means; four times cheaper, shifts in half pixels)
    k = 2 if min(H, W) >= 64 else 1
    hi, hw = H // k * k, W // k * k
    small_img = img[:hi, :hw].reshape(hi // k, k, hw // k, k).mean(axis=(1, 3))
    small_tgt = tgt[:hi, :hw].reshape(hi // k, k, hw // k, k).mean(axis=(1, 3))
    start = np.array([float(dc[j]), float(dr[i]), 1.0])

    def cost(v: np.ndarray) -> float:
        s = float(np.clip(v[2], 1.0 - MAX_SCALE_CHANGE, 1.0 + MAX_SCALE_CHANGE))
        return -pearson(_warp(small_img, (v[0] / k, v[1] / k), s), small_tgt)

    simplex = np.array([start, start + [1.0, 0, 0], start + [0, 1.0, 0], start + [0, 0, 0.02]])
    res = optimize.minimize(cost, start, method="Nelder-Mead",
                            options={"initial_simplex": simplex, "xatol": 0.02,
                                     "fatol": 1e-6, "maxiter": 200})
    best = res.x if res.fun <= cost(start) else start
    s = float(np.clip(best[2], 1.0 - MAX_SCALE_CHANGE, 1.0 + MAX_SCALE_CHANGE))
    if pearson(img, tgt) >= pearson(_warp(img, (best[0], best[1]), s), tgt):
        best, s = np.zeros(2), 1.0  # never worse than no alignment at all
    # a shift of +1 column is +x; of +1 row is -y (row 0 is the +y edge)
    return Alignment((float(best[0]) * px_x, -float(best[1]) * px_y), s,
                     _warp(img, (best[0], best[1]), s))


def aligned_figures(image: np.ndarray, target: np.ndarray, extent_mm: tuple[float, float]
                    ) -> dict[str, object]:
    """SSIM and correlation against ``target`` after ``align``, with the shift (mm, x y)
    and the scale it took: the keys of each tolerance case in result.json. The render is
    judged as every reported figure is (``metrics.judged``: blurred 1 px, then aligned)."""
    al = align(judged(image), target, extent_mm)
    f = fidelity(al.image, np.asarray(target, np.float64))
    return {"ssim": round(f["ssim"], 4), "correlation": round(f["correlation"], 4),
            "shift_mm": [round(al.shift_mm[0], 2), round(al.shift_mm[1], 2)],
            "scale": round(al.scale, 4)}
