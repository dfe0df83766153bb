"""The poster's Eq. (1), optimised with Adam, coarse to fine.

    loss(h) = 1/N_pix sum_pix (I(h)/mean I - T/mean T)^2
              + lambda / N_pix * sum_cells (L h)^2

``I(h)`` is a differentiable caustic render of heightmap ``h``, ``T`` the target, ``L`` the
5-point Laplacian filter applied to the heightmap with heights in *metres* (the poster's
scene unit as we read it), so that the poster's lambda = 1e7 means what it meant there.
Dividing both terms by the pixel count keeps Eq. (1)'s argmin and makes the image term
a mean squared error of unit-mean images: independent of the light's power.

The fast presets replace ``(L h)^2`` by ``smoothing_penalty``'s Charbonnier term, the same
for small Laplacians and linear beyond ``params.crease`` (``paper`` keeps the poster's).

The image term scores the render mostly as every reported figure does, blurred by
``checks.metrics.JUDGE_BLUR_PX`` (1 px of the last level's picture), so the optimiser makes
the top whose caustic, so seen, is the picture; the raw render keeps ``RAW_SHARE`` of the
squared error, so that no detail finer than the blur hides in it. ``judged_loss`` False
keeps the raw render alone (``paper``, as the poster, and a tag's design,
``tag.tag_params``).

Line art adds two image terms (weights from ``auto``; 0 for a photograph): the squared
error of square roots (``dark_weight``), and the light on the target's black background
times its distance from the nearest stroke (``haze_weight``, ``haze_potential``), whose
gradient pulls each ray of a haze toward the strokes.

Heights are held in millimetres; Adam's step is invariant to the gradient's scale, so a
learning rate of 0.03 mm is the poster's 3e-5 (in metres).
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any, Protocol

import numpy as np

from ..checks.metrics import JUDGE_BLUR_PX
from ..geometry.shapes import Shape, resample_heightmap
from ..params import DesignParams
from .auto import (
    resolved_crease,
    resolved_dark_weight,
    resolved_haze_weight,
    resolved_low_pass_weight,
    resolved_outside_weight,
    resolved_plate_weight,
    resolved_smoothing,
)

ROOT_EPS = 0.01  # of the unit mean: keeps the root's gradient finite at black
HAZE_MARGIN_PX = 1.0  # the haze term spares light this close to a stroke (its blurred edge)
# A coarse level's iterations after its renderer's first replay its kernels
# (``_frozen_step``). The last level's are traced: it is kernel-bound, so a replay gains
# nothing there, and its recordings would hold a few hundred MB through the checks.
FREEZE = True


class Cancelled(Exception):
    """The design was cancelled between iterations (a checkpoint was written first)."""


class CausticRenderer(Protocol):
    def render(self, h: Any) -> Any:  # mi.TensorXf (ny, nx) mm -> mi.TensorXf (H, W)
        ...

    def incident_flux(self) -> float:
        ...


@dataclass
class View:
    """What one level renders and fits: its renderer, the target of its image (the picture,
    or the plate window with the picture inside it, ``plate.Window``), the picture's pixel
    count (the image term is a mean over the picture's pixels, with the caustic and the
    target scaled to unit mean over them, so a window beside the picture adds only its
    light's cost), each pixel's distance from the picture (0 inside it; None for a picture
    alone) and the picture's pixels of an image (``crop``)."""

    renderer: Any
    target: np.ndarray
    pixels: int
    outside_px: np.ndarray | None = None
    crop: Callable[[np.ndarray], np.ndarray] | None = None

    def weights(self, outside: float) -> np.ndarray | None:
        """Each pixel's weight in the image term: 1 on the picture, ``outside`` beside it
        (None: all 1)."""
        if self.outside_px is None or outside == 1.0:
            return None
        return np.where(self.outside_px > 0, outside, 1.0)


@dataclass
class Step:
    """What the optimiser reports after each iteration."""

    iteration: int  # 1-based, over all levels
    iterations: int
    level: int
    loss: float
    image_loss: float
    smooth_loss: float
    elapsed_s: float
    image: Callable[[], np.ndarray]  # the current caustic (H, W), computed on demand


@dataclass
class State:
    """Everything needed to resume: the heightmap, where we are and the loss history."""

    heightmap: np.ndarray
    iteration: int = 0
    losses: list[tuple[float, float, float]] = field(default_factory=list)
    elapsed_s: float = 0.0


def level_resolutions(shape: Shape, params: DesignParams) -> list[tuple[int, int]]:
    """(ny, nx) of each coarse-to-fine level, coarsest first."""
    steps = params.upsampling_steps
    return [shape.grid_shape(max(4, params.heightmap_res >> (steps - k)))
            for k in range(steps + 1)]


def level_share(params: DesignParams) -> int:
    """A level's iterations when every level takes an equal share (the last what remains)."""
    return max(1, math.ceil(params.iterations / (params.upsampling_steps + 1)))


def level_starts(params: DesignParams) -> list[int]:
    """The first iteration (0-based) of each level, and the iterations' count last: the
    coarser levels share equally what ``last_level_iterations`` leaves (without it, every
    level ``level_share``, the last one what remains)."""
    n, steps = params.iterations, params.upsampling_steps
    last = params.last_level_iterations
    if last is None:
        per = level_share(params)
        return [min(k * per, n) for k in range(steps + 1)] + [n]
    coarse = max(0, n - min(last, n))
    per = math.ceil(coarse / steps) if steps else 0
    return [min(k * per, coarse) for k in range(steps)] + [coarse, n]


def level_of(iteration: int, params: DesignParams) -> int:
    """The level (0-based) that iteration ``iteration`` (0-based) belongs to."""
    starts = level_starts(params)
    return max(k for k in range(params.upsampling_steps + 1) if starts[k] <= iteration)


def level_iterations(level: int, params: DesignParams) -> range:
    """The iterations (0-based) of level ``level``, as ``level_of`` assigns them."""
    starts = level_starts(params)
    return range(starts[level], starts[level + 1])


def height_bounds(shape: Shape, grid_hw: tuple[int, int], max_disp: float,
                  min_thickness_mm: float = 3.0) -> tuple[np.ndarray, np.ndarray]:
    """Per-cell (lower, upper) bounds on h: +-max_disp, and the top stays min_thickness above
    the base where the displacement acts (fade > 0). The displacement is vertical, so the
    top stays a heightfield whatever h is: no bound is needed against undercuts."""
    x, y = shape.grid_xy(*grid_hw)
    z0, _ = shape.top(x, y)
    f = shape.fade(x, y)
    room = np.maximum(z0 - min_thickness_mm, 0.0)
    lower = np.where(f > 1e-6, -room / np.maximum(f, 1e-6), -max_disp)
    upper = np.full(grid_hw, max_disp)
    return np.maximum(lower, -max_disp), upper


def optimize(
    renderer: CausticRenderer | None,
    target: np.ndarray,
    shape: Shape,
    params: DesignParams,
    state: State,
    on_step: Callable[[Step], None] | None = None,
    should_cancel: Callable[[], bool] | None = None,
    on_checkpoint: Callable[[State], None] | None = None,
    detail: np.ndarray | None = None,
    views: Callable[[int], View] | None = None,
    smoothing_weights: Callable[[tuple[int, int]], np.ndarray] | None = None,
) -> State:
    """Run the remaining iterations of ``state`` and return the final state.

    ``target`` is (H, W) of the renderer's image size. ``state.heightmap`` may be of any level's
    size: it is resampled to the level of ``state.iteration`` first.

    ``detail`` (a fine heightmap, e.g. the optimal-transport start) puts back, at each step up
    to a finer level, the band of detail that the coarser level could not hold:
    ``h_k = up(h_{k-1}) + detail_k - up(detail_{k-1})``. Without it, a fine start would be
    blurred away by the coarse levels.

    ``views(level)`` may give each level its own ``View``: a coarse heightmap can only shape
    a coarse caustic, so a coarse level is better served by a coarser image with as many
    rays (less noise per pixel) than by the full-size one; and a view of the plate window
    counts the light beside the picture (``plate``), charged by ``plate_weight`` times its
    distance from the picture on top of the image term. ``renderer`` (every level's, and
    ``target`` its image size) is needed only without ``views``.

    ``smoothing_weights(grid_hw)`` may weigh the smoothing term cell by cell (an array of
    the level's heightmap size, 1 where the term is as ``params`` says): a picture beside
    an edible tag smooths the top under its flat ground more than under the code
    (``tag.smoothing_weights``).
    """
    from ..render.backend import init_mitsuba

    mi = init_mitsuba()
    import drjit as dr

    def unit(t: np.ndarray, pixels: int):
        t = np.asarray(t, np.float64)
        if t.mean() <= 0:
            raise ValueError("the target image is black")
        return mi.TensorXf((t * (pixels / t.sum())).astype(np.float32)), float(pixels)

    t_unit, npix = unit(target, np.size(target))
    npix_final = npix  # the smoothing term keeps Eq. (1)'s weight on every level
    levels = level_resolutions(shape, params)
    lam = resolved_smoothing(params.smoothing, target, shape.kind)
    dark = resolved_dark_weight(params.dark_weight, target)
    haze = resolved_haze_weight(params.haze_weight, target, shape.kind)
    plate = resolved_plate_weight(params.plate_weight, target)
    beside = resolved_outside_weight(target)
    low_weight = resolved_low_pass_weight(params.low_pass_weight, target, shape.kind)
    crease = resolved_crease(params.crease, shape.kind)
    blur = 0.0 if params.judged_loss is False else JUDGE_BLUR_PX  # None: on

    h_np = np.asarray(state.heightmap, np.float64)
    it = state.iteration
    t_start = time.perf_counter() - state.elapsed_s
    losses = list(state.losses)

    while it < params.iterations:
        level = level_of(it, params)
        grid = levels[level]
        if h_np.shape != grid:
            prev = h_np.shape
            h_np = resample_heightmap(h_np, *grid)
            if detail is not None and prev != detail.shape:
                h_np += resample_heightmap(detail, *grid) - resample_heightmap(
                    resample_heightmap(detail, *prev), *grid)
        lo, hi = height_bounds(shape, grid, params.max_displacement_mm)
        h_np = np.clip(h_np, lo, hi)
        lo_t, hi_t = mi.TensorXf(lo.astype(np.float32)), mi.TensorXf(hi.astype(np.float32))
        if views is not None:
            view = views(level)
        elif renderer is not None:
            view = View(renderer, target, int(np.size(target)))
        else:
            raise ValueError("optimize needs a renderer or per-level views")
        level_renderer, level_target = view.renderer, view.target
        t_unit, npix = unit(level_target, view.pixels)
        px_scale = math.sqrt(np.size(target) / view.pixels)  # this level's pixels in the last's
        potential = np.zeros(np.shape(level_target))
        if haze > 0:
            potential += haze * haze_potential(level_target, HAZE_MARGIN_PX, px_scale)
        if view.outside_px is not None:  # beside the picture: the plate term's alone
            potential = np.where(view.outside_px > 0, plate * view.outside_px * px_scale,
                                 potential)
        kernel = judged_kernel(blur / px_scale)  # 1 px of the last level's picture
        blocks = low_pass_blocks(px_scale)
        low = (low_weight, blocks) if low_weight > 0 and blocks is not None else None
        wmap = view.weights(beside)
        if wmap is not None:
            wmap = mi.TensorXf(wmap.astype(np.float32))
        pot = mi.TensorXf(potential.astype(np.float32)) if potential.any() else None
        smap = None
        if smoothing_weights is not None:  # the smoothing term's weight per interior cell
            smap = mi.TensorXf(np.ascontiguousarray(smoothing_weights(grid)[1:-1, 1:-1],
                                                    np.float32))
        crop = view.crop
        lr0 = params.learning_rate * params.level_lr_scale ** level
        opt = mi.ad.Adam(lr=lr0)
        opt["h"] = mi.TensorXf(h_np.astype(np.float32))
        span = level_iterations(level, params)
        frozen: dict[int, tuple[Any, Any]] = {}  # per renderer of this level
        decay = level == len(levels) - 1 and params.final_lr_decay < 1.0
        while it < span.stop:
            if decay:
                opt.set_learning_rate(lr0 * final_lr_factor((it - span.start) / len(span),
                                                            params.final_lr_decay))
            if should_cancel is not None and should_cancel():
                state = State(_host(opt["h"]), it, losses, time.perf_counter() - t_start)
                if on_checkpoint is not None:
                    on_checkpoint(state)
                raise Cancelled("the design was cancelled")
            h = opt["h"]
            r = level_renderer.pick() if hasattr(level_renderer, "pick") else level_renderer
            if id(r) in frozen:  # the same step, its kernels replayed (``_frozen_step``)
                step, arrays = frozen[id(r)]
                grad, img, image_loss, smooth_loss = step(
                    dr.detach(h), r.next_key(), t_unit, pot, wmap, arrays, lam, dark, crease,
                    npix, npix_final, kernel, low, smap)
                dr.set_grad(h, grad)
            else:
                img = r.render(h)
                image_loss, smooth_loss = _loss_terms(dr, h, img, t_unit, pot, wmap, lam,
                                                      dark, crease, npix, npix_final, kernel,
                                                      low, smap)
                dr.backward(image_loss + smooth_loss)
                if FREEZE and level < len(levels) - 1 and hasattr(r, "device_state"):
                    frozen[id(r)] = (_frozen_step(dr, r), r.device_state())  # caches built
            opt.step()
            opt["h"] = dr.clip(opt["h"], lo_t, hi_t)
            it += 1
            li = float(image_loss.array[0])
            ls = float(smooth_loss.array[0])
            if not math.isfinite(li + ls):
                raise RuntimeError("the optimisation diverged (loss is not finite)")
            losses.append((it, li + ls, li))
            if on_step is not None:
                detached = dr.detach(img)
                on_step(Step(it, params.iterations, level, li + ls, li, ls,
                             time.perf_counter() - t_start,
                             lambda d=detached, c=crop: _picture(d.numpy(), c)))
            if on_checkpoint is not None and it % params.checkpoint_every == 0:
                on_checkpoint(State(_host(opt["h"]), it, losses,
                                    time.perf_counter() - t_start))
        h_np = _host(opt["h"])  # copied to the host once a level, not every iteration
        for step, _ in frozen.values():
            step.clear()
        del opt, frozen
    final_grid = levels[-1]
    if h_np.shape != final_grid:
        h_np = resample_heightmap(h_np, *final_grid)
    return State(h_np, it, losses, time.perf_counter() - t_start)


def _picture(image: np.ndarray, crop: Callable[[np.ndarray], np.ndarray] | None
             ) -> np.ndarray:
    """A level's image as float64, cut to the picture's pixels when it is a plate window."""
    image = np.asarray(image, np.float64)
    return crop(image) if crop is not None else image


# With the judged loss, the raw render's share of the squared error: the blurred render alone
# is blind to detail at the pixel's scale, where the optimiser would otherwise draw stripes a
# pixel wide that the 1 px blur hides and a diner under a point lamp sees
# (benchmarks/results-plate/judged-loss).
RAW_SHARE = 0.3
# The low-pass term (``_loss_terms`` ``low``): the squared error of the render's and the
# target's means over blocks of this many of the last level's pixels.
LOW_PASS_PX = 8


def judged_kernel(sigma_px: float) -> tuple[float, ...] | None:
    """The 1-D taps of ``metrics.judged``'s Gaussian of ``sigma_px`` pixels, truncated at 3
    sigma (scipy's reaches 4; the taps between weigh 1e-4 of the whole); None for none."""
    if sigma_px <= 0:
        return None
    r = max(1, int(3.0 * sigma_px + 0.5))
    k = np.exp(-0.5 * (np.arange(-r, r + 1) / sigma_px) ** 2)
    return tuple(float(v) for v in k / k.sum())


def _judged(dr: Any, img: Any, kernel: tuple[float, ...] | None) -> Any:
    """``img`` (an (H, W) Dr.Jit tensor) blurred along both axes by ``kernel``, reflected at
    its border as scipy's ``gaussian_filter`` is (``metrics.judged``); the image itself for
    None. Shifted slices of the padded image, which a frozen step records (``drjit.convolve``
    keeps a buffer from before the recording)."""
    if kernel is None:
        return img
    r = len(kernel) // 2
    for axis in (0, 1):
        n = img.shape[axis]
        edge = [_cut(img, i, i + 1, axis) for i in range(r - 1, -1, -1)], \
            [_cut(img, i, i + 1, axis) for i in range(n - 1, n - 1 - r, -1)]
        pad = dr.concat(edge[0] + [img] + edge[1], axis=axis)
        img = sum(w * _cut(pad, k, k + n, axis) for k, w in enumerate(kernel))
    return img


def _block_mean(dr: Any, img: Any, k: int) -> Any:
    """The (H, W) tensor ``img`` as the means of its k x k blocks (the rows and columns past
    the last whole block dropped)."""
    h, w = img.shape[0] // k * k, img.shape[1] // k * k
    blocks = dr.reshape(type(img), img[:h, :w], (h // k, k, w // k, k))
    return dr.sum(dr.sum(blocks, axis=3), axis=1) / (k * k)


def low_pass_blocks(px_scale: float) -> int | None:
    """The low-pass term's block on a level whose pixels are ``px_scale`` of the last
    level's: ``LOW_PASS_PX`` of the last level's pixels, None where that is under 2 of
    this level's."""
    k = int(round(LOW_PASS_PX / px_scale))
    return k if k >= 2 else None


def _cut(a: Any, lo: int, hi: int, axis: int) -> Any:
    """Rows (axis 0) or columns (axis 1) lo..hi of the (H, W) tensor ``a``."""
    return a[lo:hi, :] if axis == 0 else a[:, lo:hi]


def _loss_terms(dr: Any, h: Any, img: Any, t_unit: Any, pot: Any, wmap: Any, lam: float,
                dark: float, crease: float, npix: float, npix_final: float,
                kernel: tuple[float, ...] | None = None,
                low: tuple[float, int] | None = None, smap: Any = None) -> tuple[Any, Any]:
    """Eq. (1)'s two terms for heights ``h`` (mm) and their caustic ``img``: the image term
    (the caustic at unit mean over the ``npix`` picture pixels; with the square roots' term
    when ``dark``, and the light on the potential ``pot``, the haze and the plate terms, when
    given; each pixel's squared errors weighed by ``wmap`` when given; with ``kernel`` the
    squared error is of the caustic blurred by it, as judged, and ``RAW_SHARE`` of the raw
    caustic's, and the square roots' of the blurred one) and the smoothing term (0 when
    ``lam`` is; each interior cell's weighed by ``smap``, (H - 2, W - 2), when given)."""
    mean = dr.maximum(dr.sum(img, axis=None) / npix, 1e-30)
    seen = _judged(dr, img, kernel)
    diff = seen / mean - t_unit
    sq = diff * diff
    if kernel is not None:  # and the raw render's, which no blur hides stripes from
        raw = img / mean - t_unit
        sq = (1.0 - RAW_SHARE) * sq + RAW_SHARE * raw * raw
    if dark > 0:  # the same on square roots: a dim background costs as a bright one
        droot = dr.sqrt(seen / mean + ROOT_EPS) - dr.sqrt(t_unit + ROOT_EPS)
        sq = sq + dark * droot * droot
    image_loss = dr.sum(sq if wmap is None else sq * wmap, axis=None) / npix
    if low is not None:  # (weight, block): the light's large-scale balance, weighed again
        weight, k = low
        coarse = _block_mean(dr, seen / mean, k) - _block_mean(dr, t_unit, k)
        image_loss = image_loss + weight * k * k * dr.sum(coarse * coarse, axis=None) / npix
    if pot is not None:  # every background ray is pulled toward the nearest stroke
        image_loss = image_loss + dr.sum(img / mean * pot, axis=None) / npix
    if lam <= 0:
        return image_loss, image_loss * 0.0
    hm = h * 1e-3  # 5-point Laplacian filter in metres (the poster's unit), on the grid
    lap = hm[2:, 1:-1] + hm[:-2, 1:-1] + hm[1:-1, 2:] + hm[1:-1, :-2] - 4.0 * hm[1:-1, 1:-1]
    penalty = smoothing_penalty(lap, crease)
    if smap is not None:
        penalty = penalty * smap
    return image_loss, lam * dr.sum(penalty, axis=None) / npix_final


def _frozen_step(dr: Any, renderer: Any) -> Any:
    """One iteration's render, loss and gradient with ``renderer`` as a frozen function
    (``drjit.freeze``): traced and compiled on its first call, its kernels replayed on the
    next ones (for the same heightmap size), with the heights, the sample set's key, the
    target, the haze potential and ``renderer.device_state()`` as its inputs: tracing the
    renderer in Python is about half of a coarse level's iteration."""

    def step(h: Any, key: Any, t_unit: Any, pot: Any, wmap: Any, state: Any, lam: float,
             dark: float, crease: float, npix: float, npix_final: float,
             kernel: tuple[float, ...] | None = None,
             low: tuple[float, int] | None = None, smap: Any = None
             ) -> tuple[Any, Any, Any, Any]:
        dr.enable_grad(h)
        img = renderer.render(h, key=key)
        image_loss, smooth_loss = _loss_terms(dr, h, img, t_unit, pot, wmap, lam, dark, crease,
                                              npix, npix_final, kernel, low, smap)
        dr.backward(image_loss + smooth_loss)
        return dr.grad(h), dr.detach(img), dr.detach(image_loss), dr.detach(smooth_loss)

    return dr.freeze(step)


def final_lr_factor(frac: float, floor: float) -> float:
    """The last level's learning rate, as a factor of its own: a half cosine from 1 at its
    start (``frac`` 0) to ``floor`` at its end (``frac`` 1). Adam with noisy gradients
    wanders in a ball as wide as its step; shrinking the step at the end lets the heights
    settle (astronaut on the hemisphere, standard: exported mesh SSIM 0.65 -> 0.69, r 0.85 ->
    0.88 at 64 rays; text on the cube SSIM 0.62 -> 0.66; printed and finished unchanged)."""
    return floor + (1.0 - floor) * 0.5 * (1.0 + math.cos(math.pi * min(1.0, max(0.0, frac))))


def _host(h: Any) -> np.ndarray:
    """A Dr.Jit heightmap tensor as float64 numpy."""
    return h.numpy().astype(np.float64)


def smoothing_penalty(lap: Any, crease: float) -> Any:
    """The smoothing term of each 5-point Laplacian ``lap`` (metres; numpy or Dr.Jit): the
    poster's ``lap^2`` for ``crease`` 0, else the Charbonnier ``2 c^2 (sqrt(1 + (lap/c)^2)
    - 1)``, equal to ``lap^2`` where ``|lap| << c`` and growing as ``2 c |lap|`` beyond. A
    squared term always prefers to spread a crease over many cells; this one charges a
    crease by its size alone, so the top can fold its light sharply away from a black
    background (a line's edge) while small relief stays as smooth as the poster's."""
    if crease <= 0:
        return lap * lap
    return 2.0 * crease * crease * ((1.0 + (lap / crease) ** 2) ** 0.5 - 1.0)


def haze_potential(target: np.ndarray, margin_px: float = 1.0,
                   px_scale: float = 1.0) -> np.ndarray:
    """(H, W) float: how far each pixel lies from the target's lit pixels (brighter than half
    its white), less ``margin_px``, never negative, in pixels times ``px_scale`` (a coarse
    level's pixels in the final image's). Light on it costs in proportion to the distance,
    so the gradient pulls every ray of a black background toward the nearest stroke, however
    far and however dim the haze (a per-pixel error only spreads a haze evenly)."""
    from ..checks.metrics import stroke_distance

    return np.maximum(stroke_distance(target) - margin_px, 0.0) * px_scale


def laplacian_energy(h: np.ndarray) -> float:
    """Sum of squared 5-point Laplacians of a heightmap in mm (for tests and reports)."""
    h = np.asarray(h, np.float64)
    lap = h[2:, 1:-1] + h[:-2, 1:-1] + h[1:-1, 2:] + h[1:-1, :-2] - 4.0 * h[1:-1, 1:-1]
    return float((lap * lap).sum())
