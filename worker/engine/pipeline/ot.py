"""A starting heightmap from the target by optimal-transport-like mass transport.

1. Source: the light's flux over the footprint, per heightmap vertex the undisplaced top's
   irradiance times its area element (as seen from the light; zero outside the footprint and
   where the light grazes or misses the top).
2. Target: the image's brightness over the extent, plus a floor of ``floor`` (default 2 %) of
   its mean, normalised to the source's total. The floor keeps the map from tearing in black
   regions (a density of zero would need infinite compression); the price is that dark
   regions receive that floor's share of light (about ``floor / (1 + floor)`` of the mean).
   Where the shape leaves a margin between the extent and its walls (``_canvas_density``),
   the map's canvas includes the margin, at the flat top's density.
3. Map: an initial diffeomorphism of the footprint onto the canvas (a scaling; the
   hemisphere's disk onto its lit disk, or by the elliptical disk-to-square map onto a
   canvas that does not hold the lit disk), then a few passes of the
   Dacorogna-Moser flow: push the source through the current map (splat), solve one Neumann
   Poisson problem ``-L phi = tau - sigma'`` on the image grid by DCT, move the points along
   ``v_t = grad(phi) / ((1 - t) sigma' + t tau)`` for t in [0, 1] (RK2). Each pass is exact
   in the continuum; repeating it removes splatting/discretisation error.
4. Normals by Snell (``n ~ d_in - ior * d_out``), converted to a target gradient of the top's
   height field, tapered by ``fade`` (and zero outside the footprint, which extends the
   heights smoothly across the hemisphere's corners), integrated by a least-squares Neumann
   Poisson solve (the discrete divergence of any edge field sums to zero, so the right-hand
   side is consistent). The flow's map is not a gradient map: the curl part that the
   least-squares fit drops is lost, so the realised caustic is a smoothed version of the map.
5. The height change is turned into the contract's normal displacement (first order:
   ``dz = fade * h * n_z``), with its constant chosen so that it is zero along the rim band;
   two fixed-point passes re-evaluate the normals at the displaced points (one on curved tops,
   where that first-order step is poor: it ignores that moving along n also moves P sideways).
6. Curved tops: a few projected Levenberg-Marquardt steps fit h directly to the map through
   the contract's displaced surface (the landing residual, exact in h), on a grid of at most
   ``FIT_MAX_RES``, within ``optimize.height_bounds``.
7. A few dozen projected Adam steps on the fast renderer's image loss (kept only if they lower
   the loss over all its sample sets).
"""

from __future__ import annotations

import numpy as np
from scipy import fft, ndimage

from ..geometry.shapes import Shape, resample_heightmap
from ..render.fastrender import top_geometry
from .auto import margin_density

FIT_MAX_RES = 64  # long side of the grid of the landing fit
REFINE_STEPS = 30  # Adam steps of the start's image refinement (refine_image)
EMPTY = 1e-3  # canvas density where no light can go (the hemisphere's corners)


def _poisson_neumann(rhs: np.ndarray, wy: float = 1.0, wx: float = 1.0) -> np.ndarray:
    """Solve (wy Dy^T Dy + wx Dx^T Dx) z = rhs on a grid (path-graph Laplacian, Neumann).

    The right-hand side's mean is removed (it must sum to zero); the solution has zero mean.
    """
    ny, nx = rhs.shape
    r = fft.dctn(rhs - rhs.mean(), type=2, norm="ortho")
    ly = 2.0 - 2.0 * np.cos(np.pi * np.arange(ny) / ny)
    lx = 2.0 - 2.0 * np.cos(np.pi * np.arange(nx) / nx)
    lam = wy * ly[:, None] + wx * lx[None, :]
    lam[0, 0] = 1.0
    r = r / lam
    r[0, 0] = 0.0
    return fft.idctn(r, type=2, norm="ortho")


def _disk_to_square(u: np.ndarray, v: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Elliptical grid mapping of the unit disk onto [-1, 1]^2 (smooth inside the disk)."""
    s2 = 2.0 * np.sqrt(2.0)
    a = 2.0 + u * u - v * v
    b = 2.0 - u * u + v * v
    x = 0.5 * np.sqrt(np.maximum(a + s2 * u, 0)) - 0.5 * np.sqrt(np.maximum(a - s2 * u, 0))
    y = 0.5 * np.sqrt(np.maximum(b + s2 * v, 0)) - 0.5 * np.sqrt(np.maximum(b - s2 * v, 0))
    return np.clip(x, -1, 1), np.clip(y, -1, 1)


def _splat(r: np.ndarray, c: np.ndarray, m: np.ndarray, H: int, W: int) -> np.ndarray:
    """Bilinear splat of masses m at pixel coordinates (r, c) (centres at integers)."""
    r = np.clip(r, 0, H - 1)
    c = np.clip(c, 0, W - 1)
    r0 = np.minimum(np.floor(r).astype(int), H - 2)
    c0 = np.minimum(np.floor(c).astype(int), W - 2)
    fr, fc = r - r0, c - c0
    out = np.zeros(H * W)
    for dr_, dc_, w in ((0, 0, (1 - fr) * (1 - fc)), (0, 1, (1 - fr) * fc),
                        (1, 0, fr * (1 - fc)), (1, 1, fr * fc)):
        out += np.bincount((r0 + dr_) * W + c0 + dc_, weights=m * w, minlength=H * W)
    return out.reshape(H, W)


def _moser_pass(r, c, m, tau, steps: int):
    """Move points (r, c) of masses m so that their splatted density becomes tau."""
    H, W = tau.shape
    sig = ndimage.gaussian_filter(_splat(r, c, m, H, W), 0.7, mode="nearest")
    sig *= tau.sum() / max(sig.sum(), 1e-300)
    phi = _poisson_neumann(sig - tau)  # L phi = sig - tau  <=>  Laplace(phi) = tau - sig
    # grad of the continuum phi with Laplace(phi) = sig - tau is -grad(this phi)
    gr, gc = np.gradient(-phi)
    return _flow(r, c, sig, tau, gr, gc, 1e-3 * tau.mean(), steps)


def _flow(r, c, sig, tau, gr, gc, floor: float, steps: int):
    """The points (r, c) (pixel coordinates, centres at integers) moved along
    ``v_t = (gr, gc) / max((1 - t) sig + t tau, floor)`` for t from 0 to 1 in ``steps`` RK2
    steps, each field read bilinearly and held constant beyond the outer pixel centres
    (``ndimage.map_coordinates(order=1, mode="nearest")``), on the device in float64: a
    start evaluates the velocity of all its points 128 times."""
    from ..render.backend import init_mitsuba

    mi = init_mitsuba()
    import drjit as dr

    F = mi.Float64
    H, W = tau.shape
    dev = [F(np.ascontiguousarray(a, np.float64).ravel()) for a in (sig, tau, gr, gc)]
    r, c = F(np.asarray(r, np.float64)), F(np.asarray(c, np.float64))
    r1, c1 = (W if H > 1 else 0), (1 if W > 1 else 0)
    floor = dr.opaque(F, floor)  # the target's: not a literal, or each design compiles anew

    def vel(rr, cc, t):
        rr, cc = dr.clip(rr, 0.0, H - 1.0), dr.clip(cc, 0.0, W - 1.0)
        r0, c0 = dr.minimum(dr.floor(rr), max(H - 2, 0)), dr.minimum(dr.floor(cc), max(W - 2, 0))
        fr, fc = rr - r0, cc - c0
        i = mi.UInt32(r0) * W + mi.UInt32(c0)

        def at(a):
            top = dr.lerp(dr.gather(F, a, i), dr.gather(F, a, i + c1), fc)
            return dr.lerp(top, dr.lerp(dr.gather(F, a, i + r1), dr.gather(F, a, i + r1 + c1),
                                        fc), fr)

        s_, t_, g_r, g_c = (at(a) for a in dev)
        rho = dr.maximum((1.0 - t) * s_ + t * t_, floor)
        return g_r / rho, g_c / rho

    dt = 1.0 / steps
    for k in range(steps):
        t = dr.opaque(F, k * dt)  # not a literal: one kernel for every step
        vr, vc = vel(r, c, t)
        rm = dr.clip(r + 0.5 * dt * vr, 0.0, H - 1.0)
        cm = dr.clip(c + 0.5 * dt * vc, 0.0, W - 1.0)
        vr, vc = vel(rm, cm, t + 0.5 * dt)
        r = dr.clip(r + dt * vr, -0.5, H - 0.5)
        c = dr.clip(c + dt * vc, -0.5, W - 0.5)
        dr.eval(r, c)
    return r.numpy(), c.numpy()


def source_flux(shape: Shape, light_height_mm: float, x: np.ndarray, y: np.ndarray
                ) -> np.ndarray:
    """Flux density (W per mm^2 of footprint, for 1 W/sr) of the light on the undisplaced top."""
    g = top_geometry(shape, x, y)
    D = g["S"] - np.array([0.0, 0.0, light_height_mm])
    N = np.cross(g["Sx"], g["Sy"])
    dist = np.linalg.norm(D, axis=-1)
    s = np.maximum(-np.einsum("...k,...k", D, N), 0.0) / dist**3
    return np.where(shape.contains(x, y), s, 0.0)


def _canvas_density(shape: Shape, extent_mm: tuple[float, float], t: np.ndarray,
                    floor: float, margin: float = 1.0, reach_mm: float = 0.0
                    ) -> tuple[np.ndarray, tuple[float, float]]:
    """The density the light should have on the plate, and the canvas's half extents (mm).

    The canvas is the extent, padded (at the image's pixel pitch) to the shape's lit
    rectangle where that is larger (``Shape.lit_half_extents``; for the hemisphere the lit
    disk's bounding square, with ``EMPTY`` beyond the lit disk, where no light can go).
    Over the extent the density is the target plus ``floor`` of its mean, scaled to a mean
    of 1; over the margin it is ``margin`` (1: the flat top's density, so the top's light
    over the margin stays in the margin and the rest forms the picture; below 1, some of the
    margin's light is sent into the picture, see ``auto.margin_density``): on the hemisphere
    the steep flanks, which steer light poorly, send theirs past the picture instead of onto
    its dark background (benchmarks/results-haze). A margin density above 1, sending a dark
    background's light there from the start, made the start's relief scatter it instead
    (text on the cube). ``reach_mm`` > 0: the margin's density is ``margin`` at the
    picture's edge and rises (a smoothstep) to 1 at ``reach_mm`` from it, so the light near
    the picture, which a modest relief can steer, is sent into it, and the light far from
    it, which no relief within the bounds can steer there, stays spread where it lands."""
    ex, ey = extent_mm
    H, W = t.shape
    top = t.max()
    t = t / top if top > 0 else np.ones_like(t)
    lx, ly = shape.lit_half_extents()
    pc = max(0, int(round((lx - ex / 2) * W / ex)))
    pr = max(0, int(round((ly - ey / 2) * H / ey)))
    inner = t + floor * t.mean()
    tau = np.pad(inner / inner.mean(), ((pr, pr), (pc, pc)), constant_values=margin)
    half = (ex / 2 * (W + 2 * pc) / W, ey / 2 * (H + 2 * pr) / H)
    if reach_mm > 0 and (pr or pc):  # the margin's density rises from ``margin`` to 1
        Hc, Wc = tau.shape
        rr, cc = np.mgrid[:Hc, :Wc]
        d = np.hypot(np.maximum(np.maximum(pr - rr, rr - (pr + H - 1)), 0) * ey / H,
                     np.maximum(np.maximum(pc - cc, cc - (pc + W - 1)), 0) * ex / W)
        ramp = np.clip(d / reach_mm, 0.0, 1.0)
        ramp = ramp * ramp * (3.0 - 2.0 * ramp)
        tau = np.where(d > 0, margin + (1.0 - margin) * ramp, tau)
    if shape.kind == "hemisphere" and (pr or pc):  # no light reaches beyond the lit disk
        Hc, Wc = tau.shape
        xs = -half[0] + (np.arange(Wc) + 0.5) * 2 * half[0] / Wc
        ys = half[1] - (np.arange(Hc) + 0.5) * 2 * half[1] / Hc
        margin = np.pad(np.zeros((H, W), bool), ((pr, pr), (pc, pc)), constant_values=True)
        tau = np.where(margin & (np.hypot(*np.meshgrid(xs, ys)) > lx), EMPTY, tau)
    return tau, half


def ot_transport_map(shape: Shape, light_height_mm: float, extent_mm: tuple[float, float],
                     target: np.ndarray, grid_hw: tuple[int, int], floor: float = 0.02,
                     passes: int = 4, steps: int = 16, margin: float | None = None,
                     reach_mm: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
    """Screen points (X, Y) in mm, each (ny, nx), where each heightmap vertex should send
    its light: onto the canvas of ``_canvas_density`` (the extent, and the margin between
    it and the walls where the shape leaves one, at density ``margin``; None takes
    ``auto.margin_density(target, shape.kind)``)."""
    ny, nx = grid_hw
    x, y = shape.grid_xy(ny, nx)
    hx, hy = shape.half_extents
    t = np.asarray(target, float)
    if t.ndim == 3:
        t = t[..., :3].mean(axis=-1)
    t = np.nan_to_num(np.maximum(t, 0.0))
    if margin is None:
        margin = margin_density(t, shape.kind)
    long_side = max(max(t.shape), 1)
    cap = max(64, max(ny, nx))
    if long_side > cap:
        from skimage.transform import resize

        H, W = (max(4, round(t.shape[0] * cap / long_side)),
                max(4, round(t.shape[1] * cap / long_side)))
        t = resize(t, (H, W), anti_aliasing=True)
    tau, (cx, cy) = _canvas_density(shape, extent_mm, t, floor, margin, reach_mm)
    H, W = tau.shape

    # the source, 2x supersampled over the vertex grid (cell-centred sub-points)
    xs = np.linspace(-hx, hx, 2 * nx) if nx > 1 else np.zeros(1)
    ys = np.linspace(hy, -hy, 2 * ny) if ny > 1 else np.zeros(1)
    X2, Y2 = np.meshgrid(xs, ys)
    m2 = source_flux(shape, light_height_mm, X2, Y2)

    def initial(px, py):
        if shape.kind == "hemisphere":  # the disk onto the canvas's lit disk
            lit = shape.lit_half_extents()[0]
            u, v = px / hx, py / hy
            rho = np.hypot(u, v)
            s = np.where(rho > 1, 1 / np.maximum(rho, 1e-12), 1.0)
            if min(cx, cy) >= 0.98 * lit:  # the canvas holds the lit disk
                return u * s * lit / cx, v * s * lit / cy
            return _disk_to_square(u * s, v * s)
        return px / hx, py / hy

    def to_pix(qx, qy):
        return (1 - qy) / 2 * H - 0.5, (qx + 1) / 2 * W - 0.5

    keep = m2 > 0
    r2, c2 = to_pix(*initial(X2[keep], Y2[keep]))
    rv, cv = to_pix(*initial(x.ravel(), y.ravel()))
    tau = tau * (m2.sum() / tau.sum())
    # follow the vertices with the sub-points: flow both sets together
    n2 = r2.size
    rr = np.concatenate([r2, rv])
    cc = np.concatenate([c2, cv])
    mm = np.concatenate([m2[keep], np.zeros(rv.size)])
    for _ in range(passes):
        rr, cc = _moser_pass(rr, cc, mm, tau, steps)
    rv, cv = rr[n2:], cc[n2:]
    X = -cx + (cv + 0.5) * 2 * cx / W
    Y = cy - (rv + 0.5) * 2 * cy / H
    return X.reshape(ny, nx), Y.reshape(ny, nx)


HELD_OUT_SETS = 1 << 20  # sample sets no optimisation call reaches (those count up from 0)


def ot_initial_heightmap(shape: Shape, light_height_mm: float, ior: float,
                         extent_mm: tuple[float, float], target: np.ndarray,
                         grid_hw: tuple[int, int], floor: float = 0.02,
                         fixed_point_passes: int = 2, max_abs_mm: float | None = None,
                         fit_iterations: int = 4, refine_steps: int = REFINE_STEPS,
                         margin: float | None = None, reach_mm: float = 0.0) -> np.ndarray:
    """(ny, nx) heights in mm on the contract's grid whose caustic approximates ``target``.

    The heights respect ``optimize.height_bounds`` with ``max_abs_mm`` (default
    ``min(25, 0.3 * height)``): a curved top never bulges past its rim and the top stays
    3 mm above the base. ``fit_iterations`` Gauss-Newton steps on the landing residual (curved
    tops only) and ``refine_steps`` Adam steps on the fast renderer's image loss follow the
    first-order solution; 0 switches either off. ``margin`` and ``reach_mm``: the canvas's
    density beside the picture (``_canvas_density``).
    """
    from .optimize import height_bounds

    TX, TY = ot_transport_map(shape, light_height_mm, extent_mm, target, grid_hw, floor,
                              margin=margin, reach_mm=reach_mm)
    limit = max_abs_mm if max_abs_mm is not None else min(25.0, 0.3 * shape.height_mm)
    lo, hi = height_bounds(shape, grid_hw, limit)
    # Low index contrast needs steep slopes: a full transport can need more displacement than
    # allowed. Then blend the map with the undisplaced top's own map (alpha < 1: a partial
    # morph of the flat caustic towards the target) instead of clipping a structureless
    # plateau.
    FX, FY = flat_landing(shape, light_height_mm, ior, grid_hw)
    inside = shape.contains(*shape.grid_xy(*grid_hw))
    if not shape.flat_top:
        # on a curved top the normal displacement also moves P sideways; the first-order
        # fixed point then overshoots (it diverged in tests), so take a single pass (the
        # Gauss-Newton fit below accounts for the sideways motion exactly)
        fixed_point_passes = 1
    alpha = 1.0
    for _ in range(4):
        h = heights_from_map(shape, light_height_mm, ior, FX + alpha * (TX - FX),
                             FY + alpha * (TY - FY), fixed_point_passes, max_abs_mm=1e9)
        big = float(np.percentile(np.abs(h[inside]), 99.5)) if inside.any() else 0.0
        if big <= limit * 1.02:
            break
        alpha *= 0.95 * limit / big
    h = np.clip(h, lo, hi)
    if not shape.flat_top and fit_iterations > 0:
        # the first-order conversion is poor on curved tops: fit the full transport map
        # through the contract's displaced surface, within the bounds
        # (on a grid of at most FIT_MAX_RES: the sparse solves dominate the cost, and the
        # image refinement below restores the finer detail)
        fit_hw = shape.grid_shape(min(FIT_MAX_RES, max(grid_hw)))
        if fit_hw != tuple(grid_hw):
            cTX, cTY, ch = (resample_heightmap(a, *fit_hw) for a in (TX, TY, h))
            clo, chi = height_bounds(shape, fit_hw, limit)
        else:
            cTX, cTY, ch, clo, chi = TX, TY, h, lo, hi
        w = source_flux(shape, light_height_mm, *shape.grid_xy(*fit_hw))
        h = fit_landing(shape, light_height_mm, ior, cTX, cTY, w, clo, chi, h0=ch,
                        iterations=fit_iterations)
        if fit_hw != tuple(grid_hw):
            h = np.clip(resample_heightmap(h, *grid_hw), lo, hi)
    if refine_steps > 0:
        h = refine_image(shape, light_height_mm, ior, extent_mm, target, h, lo, hi,
                         steps=refine_steps)
    return h


def flat_landing(shape: Shape, light_height_mm: float, ior: float, grid_hw: tuple[int, int]
                 ) -> tuple[np.ndarray, np.ndarray]:
    """Where the undisplaced top sends each vertex's light on z = 0 (X, Y), each (ny, nx)."""
    x, y = shape.grid_xy(*grid_hw)
    z0, n = shape.top(x, y)
    return _refract_to_plate(np.stack([x, y, z0], -1), n, light_height_mm, ior, 1e-9)


def _refract_to_plate(P: np.ndarray, N: np.ndarray, light_height_mm: float, ior: float,
                      min_down: float) -> tuple[np.ndarray, np.ndarray]:
    """(X, Y) on z = 0 of the light from (0, 0, light_height_mm) refracted (air to jelly,
    exact vector Snell) at points P (..., 3) with unit normals N; the downward component of
    the refracted direction is kept at least ``min_down`` so grazing rays stay finite."""
    d = P - np.array([0.0, 0.0, light_height_mm])
    d /= np.linalg.norm(d, axis=-1, keepdims=True)
    ci = np.clip(-(d * N).sum(-1), 0.0, 1.0)
    ct = np.sqrt(np.maximum(0.0, 1.0 - (1.0 - ci**2) / ior**2))
    t = d / ior + (ci / ior - ct)[..., None] * N
    s = -P[..., 2] / np.minimum(t[..., 2], -min_down)
    return P[..., 0] + s * t[..., 0], P[..., 1] + s * t[..., 1]


def heights_from_map(shape: Shape, light_height_mm: float, ior: float, TX: np.ndarray,
                     TY: np.ndarray, fixed_point_passes: int = 2,
                     max_abs_mm: float | None = None) -> np.ndarray:
    """Heights (ny, nx) whose refraction sends each vertex's light towards (TX, TY, 0)."""
    ny, nx = TX.shape
    x, y = shape.grid_xy(ny, nx)
    hx, hy = shape.half_extents
    dx = 2 * hx / (nx - 1)
    dy = 2 * hy / (ny - 1)
    g = top_geometry(shape, x, y)
    z0x, z0y = g["Sx"][..., 2], g["Sy"][..., 2]
    nz = g["n"][..., 2]
    fade = g["fade"]
    inside = shape.contains(x, y)
    # the prescribed slope change is tapered to zero before the fade band's outer half, where
    # the displacement cannot follow it: the height change is then constant there (= 0)
    ramp = np.clip((fade - 0.5) / 0.5, 0.0, 1.0)
    mask = np.where(inside, ramp * ramp * (3 - 2 * ramp), 0.0)
    rim = inside & (fade < 0.5)
    if not rim.any():
        rim = inside
    w = fade * nz
    L = np.array([0.0, 0.0, light_height_mm])
    Q = np.stack([TX, TY, np.zeros_like(TX)], -1)
    limit = max_abs_mm if max_abs_mm is not None else min(25.0, 0.3 * shape.height_mm)
    h = np.zeros((ny, nx))
    for _ in range(max(1, fixed_point_passes)):
        P = shape.displaced_top(x, y, h)
        din = P - L
        din /= np.linalg.norm(din, axis=-1, keepdims=True)
        dout = Q - P
        dout /= np.maximum(np.linalg.norm(dout, axis=-1, keepdims=True), 1e-12)
        nv = din - ior * dout
        nzv = np.maximum(nv[..., 2], 1e-6)
        gx = np.clip(-nv[..., 0] / nzv - z0x, -2.0, 2.0) * mask
        gy = np.clip(-nv[..., 1] / nzv - z0y, -2.0, 2.0) * mask
        # edge differences along columns (x) and rows (rows run towards -y)
        bx = 0.5 * (gx[:, 1:] + gx[:, :-1]) * dx
        by = -0.5 * (gy[1:, :] + gy[:-1, :]) * dy
        rhs = np.zeros((ny, nx))
        rhs[:, :-1] -= bx
        rhs[:, 1:] += bx
        rhs[:-1, :] -= by
        rhs[1:, :] += by
        dz = _poisson_neumann(rhs)
        dz -= np.median(dz[rim])
        h = np.clip(dz / np.maximum(w, 0.25), -limit, limit)
        # the Neumann fit leaves the rim free (its height varies along the rim where the map
        # has curl); taper the heights to zero across the fade band so they vanish there
        h = h * np.where(inside, fade, 0.0)
    return h


def _difference_ops(ny: int, nx: int, dx: float, dy: float):
    """Sparse d/dx, d/dy (central, one-sided at the ends; rows run towards -y) and the
    5-point Laplacian (Neumann, in grid units) on the flattened (ny, nx) grid."""
    from scipy import sparse

    def d1(n: int, step: float):
        d = sparse.diags([np.full(n - 1, -0.5), np.zeros(n), np.full(n - 1, 0.5)],
                         [-1, 0, 1], format="lil")
        d[0, 0], d[0, 1] = -1.0, 1.0
        d[n - 1, n - 2], d[n - 1, n - 1] = -1.0, 1.0
        return d.tocsr() / step

    def lap1(n: int):
        d = sparse.diags([np.ones(n - 1), np.full(n, -2.0), np.ones(n - 1)], [-1, 0, 1],
                         format="lil")
        d[0, 0] = d[n - 1, n - 1] = -1.0
        return d.tocsr()

    ix, iy = sparse.identity(nx, format="csr"), sparse.identity(ny, format="csr")
    return (sparse.kron(iy, d1(nx, dx), format="csr"),
            -sparse.kron(d1(ny, dy), ix, format="csr"),
            (sparse.kron(iy, lap1(nx)) + sparse.kron(lap1(ny), ix)).tocsr())


def _landing(g: dict, light_height_mm: float, ior: float, h, hdx, hdy):
    """Where the displaced top (heights h, slopes hdx, hdy at the points of ``g``, a flattened
    ``top_geometry``) sends the light on z = 0: (X, Y), exactly as the fast renderer does."""
    f, n = g["fade"], g["n"]
    fh = (f * h)[..., None]
    P = g["S"] + fh * n
    Fx = g["fade_x"] * h + f * hdx
    Fy = g["fade_y"] * h + f * hdy
    N = np.cross(g["Sx"] + Fx[..., None] * n + fh * g["nx"],
                 g["Sy"] + Fy[..., None] * n + fh * g["ny"])
    N /= np.maximum(np.linalg.norm(N, axis=-1, keepdims=True), 1e-20)
    return _refract_to_plate(P, N, light_height_mm, ior, 1e-3)


def fit_landing(shape: Shape, light_height_mm: float, ior: float, TX: np.ndarray,
                TY: np.ndarray, weight: np.ndarray, lo: np.ndarray, hi: np.ndarray,
                h0: np.ndarray | None = None, iterations: int = 4, smoothing: float = 0.1
                ) -> np.ndarray:
    """Heights in [lo, hi] whose displaced top sends each vertex's light closest to (TX, TY).

    Projected Levenberg-Marquardt on ``sum w |landing(h) - T|^2 + smoothing |L h|^2`` (L the
    5-point Laplacian in grid units, which also removes the checkerboard that central
    differences do not see). The landing is the fast renderer's (Catmull-Rom slopes at the
    vertices are central differences); its dependence on (h, h_x, h_y) per vertex is
    differentiated by forward differences, so the Jacobian is sparse.
    """
    from scipy import sparse
    from scipy.sparse.linalg import spsolve

    ny, nx = TX.shape
    hx, hy = shape.half_extents
    g = top_geometry(shape, *shape.grid_xy(ny, nx))
    g = {k: v.reshape((ny * nx,) + v.shape[2:]) for k, v in g.items()}
    Dx, Dy, lap = _difference_ops(ny, nx, 2 * hx / (nx - 1), 2 * hy / (ny - 1))
    reg = (lap.T @ lap) * smoothing
    tx, ty = TX.ravel(), TY.ravel()
    w = np.asarray(weight, float).ravel()
    w = w / max(float(w[w > 0].mean()) if (w > 0).any() else 1.0, 1e-300)
    lo, hi = np.ravel(lo), np.ravel(hi)
    h = np.zeros(ny * nx) if h0 is None else np.clip(np.ravel(h0), lo, hi)

    def cost(h):
        X, Y = _landing(g, light_height_mm, ior, h, Dx @ h, Dy @ h)
        c = 0.5 * float(np.sum(w * ((X - tx) ** 2 + (Y - ty) ** 2)) + h @ (reg @ h))
        return c, X, Y

    c, X, Y = cost(h)
    mu, eps = 1e-3, 1e-4
    for _ in range(iterations):
        hdx, hdy = Dx @ h, Dy @ h
        Xh, Yh = _landing(g, light_height_mm, ior, h + eps, hdx, hdy)
        Xa, Ya = _landing(g, light_height_mm, ior, h, hdx + eps, hdy)
        Xb, Yb = _landing(g, light_height_mm, ior, h, hdx, hdy + eps)
        JX = (sparse.diags((Xh - X) / eps) + sparse.diags((Xa - X) / eps) @ Dx
              + sparse.diags((Xb - X) / eps) @ Dy)
        JY = (sparse.diags((Yh - Y) / eps) + sparse.diags((Ya - Y) / eps) @ Dx
              + sparse.diags((Yb - Y) / eps) @ Dy)
        W = sparse.diags(w)
        A = (JX.T @ W @ JX + JY.T @ W @ JY + reg).tocsc()
        grad = JX.T @ (w * (X - tx)) + JY.T @ (w * (Y - ty)) + reg @ h
        diag = A.diagonal()
        while True:
            dh = spsolve(A + sparse.diags(mu * diag + 1e-9, format="csc"), -grad)
            hn = np.clip(h + dh, lo, hi)
            cn, Xn, Yn = cost(hn)
            if cn < c or mu > 1e3:
                break
            mu *= 10.0
        if not cn < c:
            break
        h, c, X, Y = hn, cn, Xn, Yn
        mu = max(mu / 3.0, 1e-6)
    return h.reshape(ny, nx)


def refine_image(shape: Shape, light_height_mm: float, ior: float,
                 extent_mm: tuple[float, float], target: np.ndarray, h: np.ndarray,
                 lo: np.ndarray, hi: np.ndarray, steps: int = 30, lr: float = 0.1,
                 spp: int = 4, image_max: int = 64) -> np.ndarray:
    """A few projected Adam steps on the fast renderer's image loss (the optimiser's, without
    smoothing: unit-mean squared error) against the target resampled to at most
    ``image_max`` px, heights kept in [lo, hi]."""
    from ..render.backend import init_mitsuba
    from ..render.fastrender import FastRenderer

    mi = init_mitsuba()
    import drjit as dr

    t = np.asarray(target, float)
    if t.ndim == 3:
        t = t[..., :3].mean(axis=-1)
    t = np.nan_to_num(np.maximum(t, 0.0))
    if t.mean() <= 0:
        return h
    H, W = t.shape
    if max(H, W) > image_max:
        from skimage.transform import resize

        s = image_max / max(H, W)
        t = resize(t, (max(4, round(H * s)), max(4, round(W * s))), anti_aliasing=True)
    renderer = FastRenderer(shape, light_height_mm, ior, extent_mm, t.shape, spp)
    t_unit = mi.TensorXf((t / t.mean()).astype(np.float32))
    lo_t = mi.TensorXf(np.asarray(lo, np.float32))
    hi_t = mi.TensorXf(np.asarray(hi, np.float32))
    def loss(ht, sample_set=None):
        img = renderer.render(ht, sample_set)
        diff = img / dr.maximum(dr.mean(img, axis=None), 1e-30) - t_unit
        return dr.mean(diff * diff, axis=None)

    def held_out(a):  # the loss over the same n_sets fixed sample sets, without gradients
        ht = mi.TensorXf(a.astype(np.float32))
        return sum(float(loss(ht, HELD_OUT_SETS + k).array[0]) for k in range(renderer.n_sets))

    h = np.clip(h, lo, hi)
    opt = mi.ad.Adam(lr=lr)
    opt["h"] = mi.TensorXf(h.astype(np.float32))
    for k in range(steps):
        # Adam's steps do not shrink with the (noisy) gradient: let the rate fall to zero so
        # that the sampling noise does not random-walk the heights
        opt.set_learning_rate(lr * (1.0 - k / steps))
        dr.backward(loss(opt["h"]))
        opt.step()
        opt["h"] = dr.clip(opt["h"], lo_t, hi_t)
    out = opt["h"].numpy().astype(np.float64)
    if not np.isfinite(out).all() or held_out(out) >= held_out(h):
        return h
    return out
