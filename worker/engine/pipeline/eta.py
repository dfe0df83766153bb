"""How long each stage of a design takes, estimated from its plan, and the ETA across them.

``stage_estimates(plan)`` gives each stage's seconds on an idle 2-core machine from what its
time grows with: rays traced (the optimisation's per iteration, each check's), triangles of
the Mitsuba scenes built, pixels of the dessert (the constants below say what they are
fitted to). ``Clock`` turns them
into a fraction done and an ETA: a running design rescales the stages still to come by how
fast the stages so far went against their estimates, so a busy machine's ETA grows with it.
"""

from __future__ import annotations

import time

from .plan import MIN_LEVEL_RENDER, Plan

# seconds per unit on an idle 2-core machine, fitted to the stage times of whole CLI designs
# on this machine with nothing else running (benchmarks/admission.py, 2026-12-24:
# benchmarks/results-security/admission-idle-2026-12-24.json: draft, standard, fine and the
# four extreme forms); Clock rescales them by the speed a running design measures
START_S = 0.15  # Mitsuba's initialisation, target.png
OT_S = 0.25  # the optimal-transport start's fixed part (its grids, the solver's set-up)
OT_S_PER_CELL = 1.3e-5  # ... per cell of its grid (at most 128^2)
OPT_S_PER_RAY = 1.45e-8  # one ray of one coarse iteration (forward and backward, frozen)
OPT_LAST_LEVEL_RAY_FACTOR = 2.0  # the last level's rays: the printed grid and the facets, traced
OPT_S_PER_ITERATION = 1.6e-3  # an iteration's fixed part (kernel launches, Adam, Python)
OPT_S_PER_CELL = 3.2e-8  # one heightmap cell of one iteration (Adam, bounds, smoothing): a
# 2048^2 heightmap, 0.14 s an iteration
OPT_S_PER_MESH_VERTEX = 1.2e-6  # the fast renderer's facets and printed grid at mesh_res,
# built once a design
GRID_MODEL_S = 0.3  # the printed grid's build (cached on disk, built beside the OT start)
EXPORT_S_PER_VERTEX = 5.8e-6  # jelly, mold, master, pour box and their files, per mesh vertex
EXPORT_VERTICES = 512**2  # ... at standard's mesh; beyond it the export grows faster,
EXPORT_GROWTH = 0.26  # as vertices^1.26 (mesh_res 1024 against 512: 5.7x the time)
EXPORT_S_PER_PIXEL = 8.8e-7  # the pictures written beside the meshes, per pixel of the render
VERIFY_S_PER_RAY = 1.1e-7  # a Mitsuba light path through the jelly
VERIFY_S_PER_RENDER = 0.02  # a Mitsuba render's fixed part (its kernels compiled already)
BVH_S_PER_TRIANGLE = 4.6e-7  # Embree's build
DESSERT_S = 0.08  # the dessert's scene and its picture's files
DESSERT_S_PER_SAMPLE = 1.58e-7  # one camera sample of the dessert's path tracer (depth 8)
MITSUBA_FACTOR = 15.0  # the paper preset's differentiable Mitsuba renderer, per ray (6 s an
# iteration at 256^2 and 256 rays)


def stage_estimates(p: Plan) -> dict[str, float]:
    """Seconds per stage (``design.STAGES`` that this plan runs, ``done`` excluded)."""
    from ..render.printed import grid_cells

    prm = p.params
    px = p.image_hw[0] * p.image_hw[1]
    est = {"start": START_S}
    if prm.init == "ot":
        n = min(128, prm.heightmap_res)
        est["init"] = OT_S + OT_S_PER_CELL * n * n
    opt = sum(len(its) * cost for its, cost in _level_costs(p))
    if prm.renderer == "fast":
        opt += OPT_S_PER_MESH_VERTEX * prm.mesh_res**2
        if prm.print_aware:
            opt += GRID_MODEL_S
    est["optimize"] = opt
    mesh_vertices = prm.mesh_res**2
    est["export"] = EXPORT_S_PER_VERTEX * mesh_vertices * max(
        1.0, mesh_vertices / EXPORT_VERTICES) ** EXPORT_GROWTH + EXPORT_S_PER_PIXEL * px
    jelly_tris = 2.2 * mesh_vertices
    def render(rays_per_pixel: float, pixels: float = px) -> float:
        return VERIFY_S_PER_RENDER + VERIFY_S_PER_RAY * rays_per_pixel * pixels

    est["verify"] = BVH_S_PER_TRIANGLE * jelly_tris + render(prm.verify_spp)
    if prm.verify_printed:
        est["verify_printed"] = 2 * (BVH_S_PER_TRIANGLE * 2 * grid_cells(p.shape)
                                     + render(prm.verify_spp))
    if prm.dessert_px:
        w = prm.dessert_px
        spp = 16 if w >= 480 else 4  # as design._dessert asks
        # its light pass is the verification render's under a point lamp (design._verify)
        light_pass = render(8, 512**2) if prm.lamp_diameter_mm > 0 else 0.0
        est["dessert"] = (DESSERT_S + BVH_S_PER_TRIANGLE * jelly_tris + light_pass
                          + DESSERT_S_PER_SAMPLE * w * (w * 3 // 4) * spp)
    from ..checks.verify import LAMP_SIZES_MM, TOLERANCE_CASES

    renders = len(TOLERANCE_CASES) + len(LAMP_SIZES_MM) - (prm.lamp_diameter_mm in LAMP_SIZES_MM)
    # design.tolerance_rays_per_pixel: verify_spp over the square of the long side
    est["tolerance"] = renders * render(prm.verify_spp, float(max(p.image_hw)) ** 2)
    return est


def _level_costs(p: Plan) -> list[tuple[range, float]]:
    """(iterations, estimated seconds per iteration) of each coarse-to-fine level."""
    from .optimize import level_iterations, level_resolutions

    prm = p.params
    px = p.image_hw[0] * p.image_hw[1]
    levels = level_resolutions(p.shape, prm)
    out = []
    for k in range(len(levels)):
        # a coarse level renders its own smaller image at the same rays per pixel
        long_side = prm.render_res if k == len(levels) - 1 else min(
            prm.render_res, max(MIN_LEVEL_RENDER, max(levels[k])))
        rays = prm.spp * px * (long_side / prm.render_res) ** 2
        last = k == len(levels) - 1 and prm.renderer == "fast"
        cost = OPT_S_PER_ITERATION + OPT_S_PER_CELL * levels[k][0] * levels[k][1] + \
            OPT_S_PER_RAY * rays * (OPT_LAST_LEVEL_RAY_FACTOR if last else 1.0)
        out.append((level_iterations(k, prm), cost * (MITSUBA_FACTOR if prm.renderer != "fast"
                                                      else 1.0)))
    return out


def optimise_part(p: Plan, iteration: int, first: int = 0) -> float:
    """0..1: the estimated share of the optimisation's work from iteration ``first`` (a
    resumed design's) that is done at ``iteration``."""
    costs = _level_costs(p)

    def work(a: int, b: int) -> float:
        return sum(max(0, min(b, its.stop) - max(a, its.start)) * c for its, c in costs)

    total = work(first, p.params.iterations)
    return work(first, iteration) / total if total > 0 else 1.0


class Clock:
    """The fraction done and the seconds left of a design, from its stages' estimates and
    the times of the stages so far (an unbiased speed: the measured over the estimated)."""

    def __init__(self, estimates: dict[str, float]):
        self.est = dict(estimates)
        self.total = sum(self.est.values()) or 1.0
        self.done_est = 0.0  # estimated seconds of the stages ended
        self.done_s = 0.0  # their measured seconds
        self.stage: str | None = None
        self.t_stage = time.perf_counter()

    def begin(self, stage: str) -> None:
        self.stage, self.t_stage = stage, time.perf_counter()

    def end(self, stage: str, seconds: float) -> None:
        self.done_est += self.est.get(stage, 0.0)
        self.done_s += seconds
        self.stage = None

    def _speed(self, part: float) -> float:
        """Measured over estimated seconds so far (1 before anything is measured), with the
        current stage's ``part`` (0..1) done counted in."""
        est = self.done_est
        meas = self.done_s
        if self.stage is not None and part > 0:
            est += part * self.est.get(self.stage, 0.0)
            meas += time.perf_counter() - self.t_stage
        if est < 0.05 * self.total or meas <= 0:
            return 1.0
        return min(20.0, max(0.05, meas / est))

    def fraction(self, part: float = 0.0) -> float:
        """0..1 of the design's estimated work done, ``part`` of the current stage."""
        cur = self.est.get(self.stage, 0.0) * min(1.0, max(0.0, part)) if self.stage else 0.0
        return min(1.0, (self.done_est + cur) / self.total)

    def eta_s(self, part: float = 0.0) -> float:
        """Seconds left: the estimated work left, at the speed measured so far."""
        left = self.total - self.done_est
        if self.stage is not None:
            left -= self.est.get(self.stage, 0.0) * min(1.0, max(0.0, part))
        return max(0.0, left) * self._speed(part)

