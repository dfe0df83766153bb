"""One design, from a target image to a printable mold: the engine's entry point.

``design(target, params, out_dir, on_progress, should_cancel)`` knows nothing of HTTP or
Redis; it writes only into ``out_dir`` and imports Mitsuba lazily (inside the call), so a
forking worker stays safe.
"""

from __future__ import annotations

import io
import json
import math
import platform
import time
from collections.abc import Callable
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, TypeVar

import numpy as np

from . import images
from .checks.metrics import JUDGE_BLUR_PX, ceiling, judged, judged_figures, pearson, stray_light
from .fabrication.printers import changes_top
from .files import FILES, atomic_write
from .geometry.shapes import resample_heightmap
from .params import DesignParams
from .pipeline.auto import (
    line_art_share,
    margin_density,
    plate_reach_mm,
    resolved_crease,
    resolved_haze_weight,
    resolved_low_pass_weight,
    resolved_plate_weight,
    resolved_smoothing,
    start_refines_image,
)
from .pipeline.eta import Clock, optimise_part, stage_estimates
from .pipeline.optimize import Cancelled, State, Step, View, level_resolutions, optimize
from .pipeline.plan import MIN_LEVEL_RENDER, PRINTER_BED_MM, Plan, _image_hw, plan
from .pipeline.plate import plate_figures, window
from .tag import smoothing_weights

__all__ = ["design", "plan", "Plan", "Progress", "STAGES", "Cancelled", "PRINTER_BED_MM"]

RESULT_VERSION = 1

T = TypeVar("T")

CHECKPOINT = "checkpoint.npz"
OT_MAX_RES = 128
GRID_MIN_RAYS_PER_CELL = 0.25  # rays a cell, at least, for the grid model (_grid_model)


STAGES = ("start", "init", "optimize", "export", "verify", "verify_printed", "dessert",
          "tolerance", "done")


@dataclass
class Progress:
    """Progress of a design, for a terminal bar or a job's status. Reported at each stage's
    start and end (``stage`` is one of ``STAGES``) and after each optimisation step."""

    stage: str
    iteration: int
    iterations: int
    loss: float | None
    elapsed_s: float
    eta_s: float | None  # seconds left for every stage still to come (``eta.Clock``)
    preview_path: Path | None = None
    files: tuple[str, ...] = ()  # FILES keys of the files final so far
    fraction: float = 0.0  # 0..1 of the design's estimated work done
    figures: dict[str, Any] = field(default_factory=dict)  # result.json's blocks known so far


class CheckFailed(Exception):
    """A check after the export failed; the files made before it are complete and good.
    ``str()`` is one line for the user; ``stage`` names the check, ``files`` the FILES keys
    that are final."""

    def __init__(self, stage: str, files: tuple[str, ...], reason: str):
        names = ", ".join(FILES[k] for k in files if k in _GOOD_AFTER_EXPORT)
        super().__init__(f"The check '{stage}' failed after the jelly and its mold were made "
                         f"({reason}); these files are complete and good to use: {names}")
        self.stage, self.files, self.reason = stage, files, reason


_GOOD_AFTER_EXPORT = ("jelly", "mold", "master", "pour_box", "printer_config", "recipe",
                      "heightmap_png", "heightmap_npy")


def design(
    target: np.ndarray,
    params: DesignParams,
    out_dir: Path | str,
    on_progress: Callable[[Progress], None] | None = None,
    should_cancel: Callable[[], bool] | None = None,
) -> dict[str, Any]:
    """Design a jelly for ``target`` ((H, W) grayscale in [0, 1]) and write its files.

    Resumes from ``out_dir/checkpoint.npz`` when it belongs to the same request. Raises
    ValueError for requests that cannot be made (with a message for the user) and
    Cancelled when ``should_cancel()`` turns true (between iterations, and before each stage
    after the optimisation), and CheckFailed when a check fails once jelly.stl and mold.stl
    are written (the files made so far are complete and good). Returns the dict written to
    result.json, which is written only when every stage has succeeded.

    A tag's design whose code the optimiser draws faint early starts again with another mask
    (``_faint_check``, ``_redraw``): result.json's params and code are then the second's,
    and its tag block says what the first left. The percent done goes back when it does.
    """
    run = _Run(plan(target, params), Path(out_dir), on_progress, should_cancel)
    start = run.stage("start", _start)
    if start.optimised is not None:  # resumed after its optimisation had ended
        opt = start.optimised
    else:
        try:
            start, opt = _init_and_optimise(run, start)
        except _FaintCode as faint:  # the tag's code, drawn with the next readable mask
            start, opt = _redraw(run, target, faint)
    run.made_final("target")
    prm = run.p.params
    exported = run.stage("export", _export, opt)
    verified = run.stage("verify", _verify, exported)
    printed = (run.stage("verify_printed", _verify_printed, exported, verified)
               if prm.verify_printed else None)
    dessert = run.stage("dessert", _dessert, exported, verified) if prm.dessert_px else None
    tol = run.stage("tolerance", _tolerance, verified)
    return run.finish(_result(run, start, opt, exported, verified, printed, dessert, tol))


class _FaintCode(Exception):
    """The optimiser's picture leaves the tag's code too faint at its check (``_faint_check``)
    and another mask both readers read is left: ``mask`` left ``faint`` modules faint at
    ``iteration``, ``next_mask`` is the one to draw instead."""

    def __init__(self, mask: int, next_mask: int, faint: int, modules: int, iteration: int):
        super().__init__(f"mask {mask} left {faint} of {modules} modules faint")
        self.mask, self.next_mask, self.faint = mask, next_mask, faint
        self.modules, self.iteration = modules, iteration
        self.final: Future | None = None  # the last level's renderer, for the next attempt


def _checked_code(p: Plan) -> Any:
    """The tag's code (``tag.TagCode``) when this design may draw it again with another mask
    (``tag.checks_faint``), else None."""
    if not p.params.tag:
        return None
    from .tag import checks_faint, choose_code

    code = choose_code(p.params.tag, p.params, p.extent_mm)
    px_per_module = code.module_mm * p.image_hw[1] / p.extent_mm[0]
    return code if checks_faint(p.params, code, px_per_module, p.extent_mm) else None


def _may_redraw(p: Plan) -> bool:
    """Whether this design may draw its tag's code again with another mask."""
    return _checked_code(p) is not None


def _faint_check(p: Plan) -> Callable[[Step], None]:
    """What ``_optimise`` calls after each step: for a design that ``_may_redraw``, at
    ``tag.FAINT_CHECK`` of the way into the last level, it counts the code's faint modules in
    the optimiser's picture and raises _FaintCode when they are too many and another
    readable mask is left (else the design goes on, and its tag block warns)."""
    code = _checked_code(p)
    if code is None:
        return lambda _s: None
    from .pipeline.optimize import level_iterations
    from .tag import (
        FAINT_CHECK,
        FAINT_CHECK_SHARE,
        faint_modules,
        grid_modules,
        next_readable_mask,
        too_faint,
    )

    last = level_iterations(p.params.upsampling_steps, p.params)
    at = last.start + max(1, round(FAINT_CHECK * len(last)))

    def check(s: Step) -> None:
        if s.iteration != at:
            return
        faint = faint_modules(s.image(), p.extent_mm, code)
        if too_faint(faint, code, FAINT_CHECK_SHARE):
            nxt = next_readable_mask(code.text, code.error, code.version, (code.mask,),
                                     code.quiet)
            if nxt is not None:
                raise _FaintCode(code.mask, nxt, faint, grid_modules(code), s.iteration)

    return check


def _redraw(run: _Run, target: np.ndarray, faint: _FaintCode) -> tuple[Start, Optimised]:
    """Start the design again with the tag's code drawn with ``faint.next_mask`` (the same
    text, version and module size; the picture beside it kept): a new plan, its own
    target.png and checkpoints, the stages from the start."""
    from .tag import redraw_code

    p = run.p
    params = p.params.model_copy(update={"tag_mask": faint.next_mask})
    run.figures["tag_redrawn"] = {  # in the progress reports and the tag block from now on
        "mask": faint.mask, "faint_modules": faint.faint, "modules": faint.modules,
        "at_iteration": faint.iteration, "seconds": round(time.perf_counter() - run.t0, 3)}
    run.restart(plan(redraw_code(target, params, p.extent_mm), params))
    start = run.stage("start", _start)
    final, faint.final = faint.final, None
    return _init_and_optimise(run, start, final)


def _init_and_optimise(run: _Run, start: Start, final: Future | None = None
                       ) -> tuple[Start, Optimised]:
    """The stages init (the OT start, unless the request starts flat) and optimize, with the
    last level's renderer built in a thread meanwhile (or ``final``, an earlier attempt's:
    it depends on the plan's geometry, not on its target); it is freed on return, before the
    checks (its device arrays are a third of the design's peak memory), and Dr.Jit gives
    its memory back to the system rather than keeping it for reuse. A _FaintCode carries the
    renderer out for the attempt that follows."""
    import drjit as dr

    with ThreadPoolExecutor(1, thread_name_prefix="final-renderer") as pool:
        if final is None:
            final = pool.submit(_final_renderer, run.p)
        if run.p.params.init == "ot":
            start = run.stage("init", _ot_start, start)
        try:
            opt = run.stage("optimize", _optimise, start, final)
        except _FaintCode as faint:
            faint.final = final
            raise
    del final
    dr.flush_malloc_cache()
    return start, opt


class _Run:
    """One design under way: its plan, folder and clock, the stages' times, the files final
    so far (``FILES`` keys), the figures known so far, and the progress reports, cancel
    checks and failure handling around each stage."""

    def __init__(self, p: Plan, out: Path, on_progress: Callable[[Progress], None] | None,
                 should_cancel: Callable[[], bool] | None):
        self.p, self.out = p, out
        self.out.mkdir(parents=True, exist_ok=True)
        self.t0 = time.perf_counter()
        self.on_progress = on_progress or (lambda _p: None)
        self.should_cancel = should_cancel
        self.seconds: dict[str, float] = {}
        self.cpu_seconds: dict[str, float] = {}
        self.final: list[str] = []
        self.figures: dict[str, Any] = {}
        self.clock = Clock(stage_estimates(p))
        self.current = "start"
        self.iteration = 0
        self.loss: float | None = None
        self.mi: Any = None

    def restart(self, p: Plan) -> None:
        """Go on with another plan from its start (``_redraw``): its own stage estimates,
        the times and figures so far kept."""
        self.p = p
        self.clock = Clock(stage_estimates(p))
        self.iteration, self.loss = 0, None

    def path(self, key: str) -> Path:
        return self.out / FILES[key]

    def made_final(self, *keys: str) -> None:
        """Mark files as final: written for good, whatever the later stages do."""
        self.final.extend(k for k in keys if k not in self.final and self.path(k).is_file())

    def report(self, part: float = 0.0, preview: Path | None = None,
               eta_s: float | None = None) -> None:
        """Progress now, ``part`` (0..1) of the current stage done."""
        self.on_progress(Progress(
            self.current, self.iteration, self.p.params.iterations, self.loss,
            time.perf_counter() - self.t0, self.clock.eta_s(part) if eta_s is None else eta_s,
            preview, tuple(self.final), self.clock.fraction(part), dict(self.figures)))

    def check_cancel(self) -> None:
        if self.should_cancel is not None and self.should_cancel():
            raise Cancelled("the design was cancelled")

    def stage(self, name: str, fn: Callable[..., T], *args: Any) -> T:
        """Run one stage: progress at its start and at its end, its wall and CPU time.
        Stages after the optimisation (which checks every iteration) check for a cancel
        first; one that fails once the jelly and its mold are written raises CheckFailed."""
        if name not in ("start", "init", "optimize"):
            self.check_cancel()
        self.current = name
        self.clock.begin(name)
        self.report()
        t, c = time.perf_counter(), time.process_time()
        try:
            value = fn(self, *args)
        except (Cancelled, KeyboardInterrupt):
            raise
        except Exception as exc:
            if "mold" not in self.final:
                raise
            reason = (" ".join(str(exc).split())[:300] if isinstance(exc, ValueError)
                      else f"internal error: {type(exc).__name__}")
            raise CheckFailed(name, tuple(self.final), reason) from exc
        self.seconds[name] = time.perf_counter() - t
        self.cpu_seconds[name] = time.process_time() - c
        self.clock.end(name, self.seconds[name])
        self.report()
        return value

    def finish(self, result: dict[str, Any]) -> dict[str, Any]:
        self.check_cancel()
        result["seconds"] = {**{k: round(v, 3) for k, v in self.seconds.items()},
                             "total": round(time.perf_counter() - self.t0, 3)}
        result["cpu_seconds"] = {**{k: round(v, 3) for k, v in self.cpu_seconds.items()},
                                 "total": round(time.process_time(), 3)}
        result["files"] = {k: v for k, v in FILES.items()
                           if self.path(k).exists() or k == "result"}
        atomic_write(self.path("result"), json.dumps(result, indent=2, default=_json_default))
        self.made_final("result", "preview")
        self.current = "done"
        self.report(preview=self.path("caustic"), eta_s=0.0)
        return result


# --- the stages: each takes the run (its plan and folder) and what earlier stages made ----
@dataclass
class Start:
    """Where the optimisation starts: a checkpoint of this very request, or a new state
    (flat, or the optimal-transport start once ``_ot_start`` has run)."""

    levels: list[tuple[int, int]]
    state: State
    resumed_from: int | None  # the checkpoint's iteration, None for a fresh start
    detail: np.ndarray | None = None  # the OT start at the last level's grid, mm
    optimised: Optimised | None = None  # the checkpoint's, when its optimisation had ended


def _start(run: _Run) -> Start:
    """target.png, Mitsuba, and the checkpoint if it is this request's."""
    p = run.p
    images.save_gray_png(p.target, run.path("target"))
    if not _may_redraw(p):  # else final once the optimisation has kept its code
        run.made_final("target")
    from .render.backend import init_mitsuba

    run.mi = init_mitsuba()
    run.figures["engine"] = {"variant": run.mi.variant()}
    run.figures["print"] = p.print_block
    levels = level_resolutions(p.shape, p.params)
    saved = _load_checkpoint(run.out, p.fingerprint)
    if saved is None:
        return Start(levels, State(np.zeros(levels[0])), None)
    state, optimised = saved
    run.figures["resumed_from_iteration"] = state.iteration  # in the progress reports
    if optimised is not None:  # the optimisation had ended: its files again, then export
        run.iteration = state.iteration
        run.loss = state.losses[-1][1] if state.losses else None
        _write_optimised(run, state)
    return Start(levels, state, state.iteration, optimised=optimised)


def _ot_start(run: _Run, start: Start) -> Start:
    """The optimal-transport start (its image refinement only for a photograph,
    ``auto.start_refines_image``, and never for a code alone, ``tag.start_refines``). The
    transport map is smooth at the scale of the target's
    features; it is solved on a grid of at most OT_MAX_RES and resampled to the last level.
    A resumed design keeps its checkpoint's heights but needs the start's detail band."""
    from .pipeline.ot import REFINE_STEPS, ot_initial_heightmap
    from .tag import start_refines

    p, prm = run.p, run.p.params
    ot_grid = p.shape.grid_shape(min(OT_MAX_RES, max(start.levels[-1])))
    plate = prm.whole_plate and prm.renderer == "fast"
    h = ot_initial_heightmap(p.shape, prm.light_height_mm, prm.ior, p.extent_mm, p.target,
                             ot_grid, max_abs_mm=prm.max_displacement_mm,
                             margin=margin_density(p.target, p.shape.kind, plate),
                             reach_mm=plate_reach_mm(p.target) if plate else 0.0,
                             refine_steps=REFINE_STEPS if start_refines(prm, p.extent_mm)
                             and start_refines_image(p.target) else 0)
    detail = resample_heightmap(np.asarray(h, np.float64), *start.levels[-1])
    state = start.state if start.resumed_from is not None else State(detail)
    return Start(start.levels, state, start.resumed_from, detail)


@dataclass
class Optimised:
    state: State  # the final heightmap (mm) and the loss history
    internal: np.ndarray  # (H, W) the optimiser's own picture of the final heightmap
    sees: str  # what its last level rendered, in words


def _optimise(run: _Run, start: Start, final: Future) -> Optimised:
    """The optimisation; heightmap.png/.npy, loss.csv and loss.png are final after it.
    ``final`` is the last level's renderer (``_final_renderer``), being built in a thread:
    its set-up (1-2 s of numpy, one core) overlaps the optimal-transport start and the
    coarse levels, which need only the coarse views."""
    p, prm, out = run.p, run.p.params, run.out
    preview_path = run.path("preview")

    first = start.resumed_from or 0

    def on_step(s: Step) -> None:
        shown = None
        if s.iteration == 1 or s.iteration % prm.preview_every == 0 or s.iteration == s.iterations:
            images.save_caustic_png(judged(s.image()), preview_path)
            shown = preview_path
        run.iteration, run.loss = s.iteration, s.loss
        run.report(optimise_part(p, s.iteration, first), shown)
        faint_check(s)

    faint_check = _faint_check(p)

    views = _level_views(p, final.result, start.levels)
    state = optimize(final.result() if views is None else None, p.target, p.shape, prm,
                     start.state, on_step=on_step, should_cancel=run.should_cancel,
                     on_checkpoint=lambda st: _save_checkpoint(out, p.fingerprint, st),
                     detail=start.detail, views=views,
                     smoothing_weights=smoothing_weights(p))
    renderer = final.result()
    run.iteration = prm.iterations
    run.loss = state.losses[-1][1] if state.losses else None
    primary = renderer.renderers[0] if isinstance(renderer, _InTurn) else renderer
    internal = primary.render(run.mi.TensorXf(state.heightmap.astype(np.float32))).numpy()
    if prm.whole_plate and prm.renderer == "fast":
        internal = p.plate.crop(internal)
    done = Optimised(state, np.asarray(internal, np.float64), _sees(renderer))
    _write_optimised(run, state)
    _save_checkpoint(out, p.fingerprint, state, done)
    return done


def _write_optimised(run: _Run, state: State) -> None:
    """heightmap.png/.npy, loss.csv and loss.png of the final state: final from here on."""
    images.save_heightmap_png(state.heightmap, run.path("heightmap_png"))
    np.save(run.path("heightmap_npy"), state.heightmap.astype(np.float32))
    atomic_write(run.path("loss_csv"), "iteration,loss,image_loss\n" + "".join(
        f"{int(i)},{v:.8g},{iv:.8g}\n" for i, v, iv in state.losses))
    _loss_png(state.losses, run.path("loss_png"))
    run.made_final("heightmap_png", "heightmap_npy", "loss_csv", "loss_png")


@dataclass
class Exported:
    """The exported jelly as read back from ``jelly.stl``: what is printed is what is
    verified."""

    vertices: np.ndarray  # (n, 3) float, mm
    faces: np.ndarray  # (m, 3) int
    jelly: dict[str, Any]  # mesh.mesh_report of jelly.stl, as a slicer reads it
    mold: dict[str, Any]  # the same of mold.stl
    route: dict[str, Any]  # route.write_print_files' block
    recipe: dict[str, Any]


def _export(run: _Run, opt: Optimised) -> Exported:
    """jelly.stl, mold.stl, the print files (master, pour box, slicer profile) and recipe.md
    (scaled to the jelly's volume), all final after this stage. jelly.stl and mold.stl are
    read back once, as a slicer reads them, for their report and the checks; the mold's wall
    thickness (``walls.wall_thickness``) must reach the printer's ``min_feature_mm`` at its
    1st percentile. Where it does not, the top is made printable (``walls.printable_top``: no
    valley or ridge narrower than that width; heightmap.npy stays the optimiser's) and
    everything is exported again, so the verification renders what is printed; where even
    that mold is too thin the design stops with a ValueError before mold.stl is offered. A
    top whose mold is printable is exported as optimised: the repair would also level a
    photograph's fine relief."""
    from .fabrication.printers import get_printer
    from .fabrication.walls import printable_top

    p, prm = run.p, run.p.params
    profile = get_printer(prm.printer)
    out = _export_top(run, opt.state.heightmap, profile)
    repair = None
    if out.walls is not None and out.walls.p1_mm < profile.min_feature_mm:
        repair = printable_top(p.shape, opt.state.heightmap, profile.min_feature_mm)
        out = _export_top(run, repair.heightmap, profile)
    mold_info = out.mold
    if out.walls is not None:
        mold_info.update(out.walls.block(),
                         top_repair_mm=round(repair.changed_mm, 3) if repair else 0.0,
                         top_repair_fraction=round(repair.changed_fraction, 4) if repair
                         else 0.0)
        if out.walls.p1_mm < profile.min_feature_mm:
            run.path("mold").unlink(missing_ok=True)
            raise ValueError(
                f"the mold has walls under {profile.min_feature_mm:g} mm, the narrowest "
                f"{profile.name} prints (1st percentile {out.walls.p1_mm:.2f} mm) even after "
                "the top's repair; use a taller jelly, a smaller max displacement or a "
                "finer printer")
    from .fabrication.recipe import lamp_guidance, recipe, recipe_markdown

    rec = recipe(out.jelly["volume_ml"], ior=prm.ior)
    lamp = lamp_guidance(prm.light_height_mm, out.jelly["bbox_mm"][2], prm.ior,
                         prm.lamp_diameter_mm, target=p.target, extent_mm=p.extent_mm)
    atomic_write(run.path("recipe"), recipe_markdown(
        rec, silicone=out.route["silicone"], split_master="parts" in out.route["master"],
        lamp=lamp) + _tag_recipe(p, out.jelly["bbox_mm"][2]))
    run.made_final("jelly", "mold", "master", "pour_box", "printer_config", "recipe")
    return Exported(out.vertices, out.faces, out.jelly, mold_info, out.route, rec)


@dataclass
class _TopFiles:
    vertices: np.ndarray  # jelly.stl as read back
    faces: np.ndarray
    jelly: dict[str, Any]
    mold: dict[str, Any]
    route: dict[str, Any]
    walls: Any  # walls.Walls of mold.stl, None for a printer without a minimum feature


def _export_top(run: _Run, heightmap: np.ndarray, profile: Any) -> _TopFiles:
    """jelly.stl of ``heightmap``, mold.stl and the print files, read back and measured."""
    from .fabrication.mold import build_mold
    from .fabrication.route import write_print_files
    from .fabrication.walls import wall_thickness
    from .geometry.mesh import build_jelly_mesh, mesh_report_arrays, read_stl, write_stl

    p, prm = run.p, run.p.params
    jelly = build_jelly_mesh(p.shape, heightmap, prm.mesh_res)

    def mold() -> tuple[dict[str, Any], Any]:
        own = jelly.copy(include_cache=False)  # trimesh's lazy caches are not thread-safe
        write_stl(build_mold(own, wall_mm=prm.mold_wall_mm, bed_mm=PRINTER_BED_MM),
                  run.path("mold"))
        v, f = read_stl(run.path("mold"))  # the mold as the slicer reads it, checked
        walls = (wall_thickness(v, f, profile.min_feature_mm)
                 if profile.min_feature_mm > 0 else None)
        return mesh_report_arrays(v, f), walls

    write_stl(jelly, run.path("jelly"))  # checks that it is a closed solid first
    # the mold, the print files and the jelly's read-back are independent and mostly numpy
    # and manifold3d, which let go of the GIL: three threads keep both cores busy
    with ThreadPoolExecutor(2, thread_name_prefix="export") as pool:
        mold_done = pool.submit(mold)
        route_done = pool.submit(write_print_files, jelly, p.shape, profile, run.out)
        vertices, faces = read_stl(run.path("jelly"))
        jelly_info = mesh_report_arrays(vertices, faces)
        (mold_info, walls), route = mold_done.result(), route_done.result()
    _trim_heap()
    return _TopFiles(vertices, faces, jelly_info, mold_info, route, walls)


def _trim_heap() -> None:
    """Give the C heap's free memory back to the system (glibc's ``malloc_trim``; nothing
    elsewhere): what the export's threads freed in their own malloc arenas is otherwise kept
    through the checks (about 0.1 GB of the design's peak)."""
    import ctypes

    try:
        ctypes.CDLL("libc.so.6").malloc_trim(0)
    except (OSError, AttributeError):  # not glibc
        pass


@dataclass
class Verified:
    caustic: np.ndarray  # (H, W) flux per extent pixel of jelly.stl, full transport
    render: Any  # mitsuba_render's render of it (rays, fluxes)
    scene: Any  # the exported jelly's MeshScene, for the tolerance renders


def _verify(run: _Run, exported: Exported) -> Verified:
    """The caustic of jelly.stl by Mitsuba's full light transport: caustic.png and .npy
    (and, under a point lamp, the dessert's plate texture from the same light paths)."""
    from .render.dessert import plate_texture
    from .render.mitsuba_render import MeshScene

    p, prm = run.p, run.p.params
    scene = MeshScene(exported.vertices, exported.faces, prm.ior)
    # under a point lamp these light paths are the dessert's light pass too (its lamp is one)
    also = (plate_texture(exported.vertices) if prm.dessert_px and prm.lamp_diameter_mm == 0
            else None)
    win = p.plate  # the whole plate, with the picture's rays (verify_spp per its pixel)
    render = scene.render(prm.light_height_mm, win.extent_mm, win.image_hw,
                          prm.verify_spp * win.picture_pixels / np.prod(win.image_hw),
                          seed=prm.seed + 1, lamp_diameter_mm=prm.lamp_diameter_mm, also=also)
    plate_image = np.asarray(render.image, np.float64)
    caustic = win.crop(plate_image)
    # the pictures shown as the figures judge them (``metrics.judged``): a raw render's ray
    # noise is grain that the jelly's light does not have; caustic.npy keeps the render
    seen = judged(caustic)
    images.save_caustic_png(seen, run.path("caustic"))
    np.save(run.path("caustic_npy"), caustic.astype(np.float32))
    images.save_caustic_png(seen, run.path("preview"))
    images.save_caustic_png(judged(plate_image), run.path("plate"))
    run.made_final("caustic", "caustic_npy", "plate")
    run.figures["plate"] = plate_figures(plate_image, p.target, win, render.flux_on_plate)
    incident = float(render.incident_flux)
    run.figures["fidelity"] = {  # metrics' convention: the render blurred 1 px
        **judged_figures(caustic, p.target),
        "ceiling": ceiling(p.target),
        "blur_px": JUDGE_BLUR_PX,
        "fraction_in_extent": round(float(caustic.sum()) / incident, 4) if incident else 0,
        "fraction_on_plate": round(render.flux_on_plate / incident, 4) if incident else 0,
        "stray_light": round(stray_light(caustic, p.target), 4)
        if line_art_share(p.target) >= 0.5 else None,
        "rendered_from": FILES["jelly"],
    }
    _tag_read(run, "exported", caustic)
    return Verified(caustic, render, scene)


def _verify_printed(run: _Run, exported: Exported, verified: Verified) -> Any:
    """The top as printed raw and as printed and finished (``verify.verify_printed``):
    caustic_raw.png and caustic_finished.png."""
    from .checks.verify import verify_printed

    prm = run.p.params
    printed = verify_printed(exported.vertices, exported.faces, run.p, prm.verify_spp,
                             seed=prm.seed + 2, designed=verified.caustic,
                             scene=verified.scene.scene)
    images.save_caustic_png(judged(printed.raw), run.path("caustic_raw"))
    images.save_caustic_png(judged(printed.finished), run.path("caustic_finished"))
    run.made_final("caustic_raw", "caustic_finished")
    run.figures["printed"] = printed.figures
    _tag_read(run, "printed_finished", printed.finished)
    return printed


def _dessert(run: _Run, exported: Exported, verified: Verified) -> dict[str, Any]:
    """dessert.png: the jelly on its plate under the lamp, as a diner sees it (its light
    pass is the verification render's, or under a disk lamp its own in that scene)."""
    from .render.dessert import render_dessert

    prm = run.p.params
    w_px = prm.dessert_px
    dessert = render_dessert(exported.vertices, exported.faces, prm.light_height_mm, prm.ior,
                             run.path("dessert"), size_px=(w_px, w_px * 3 // 4),
                             seed=prm.seed, spp=16 if w_px >= 480 else 4,
                             scene=verified.scene,
                             bake=verified.render if verified.render.also is not None else None)
    run.made_final("dessert")
    run.figures["dessert"] = dessert
    return dessert


def _tolerance(run: _Run, verified: Verified) -> dict[str, Any]:
    """The picture with the lamp or the jelly off the design (``verify.tolerance``)."""
    from .checks.verify import tolerance

    prm = run.p.params
    from .fabrication.recipe import lamp_guidance

    tol = tolerance(verified.scene, run.p, verified.caustic, tolerance_rays_per_pixel(run.p),
                    seed=prm.seed + 3,
                    on_lamp=(lambda d, img: _tag_read(run, "lamp", img, lamp_mm=d))
                    if prm.tag else None)
    run.figures["tolerance"] = tol
    run.figures["lamp_guidance"] = lamp_guidance(  # recipe.md's, with the measured figures
        prm.light_height_mm, float(verified.scene.hi[2]), prm.ior, prm.lamp_diameter_mm, tol)
    return tol


def tolerance_rays_per_pixel(p: Plan) -> int:
    """The tolerance renders' rays per pixel: ``verify_spp`` for every pixel of the square
    of the picture's long side (4.2 M rays in the standard preset, whatever the picture's
    shape). A disk lamp's SSIM converges slowly: a 256 x 170 photograph's at 2.8 M rays
    read 0.07 under a 4.2 M-ray render's (benchmarks/results-figures)."""
    h, w = p.image_hw
    return max(1, math.ceil(p.params.verify_spp * max(h, w) ** 2 / (h * w)))


def _result(run: _Run, start: Start, opt: Optimised, exported: Exported, verified: Verified,
            printed: Any, dessert: dict[str, Any] | None, tol: dict[str, Any]
            ) -> dict[str, Any]:
    """result.json's figures (``_Run.finish`` adds the times and the files)."""
    p, prm = run.p, run.p.params
    state, caustic, internal = opt.state, verified.caustic, opt.internal
    seen = judged(internal)
    heights = (float(state.heightmap.min()), float(state.heightmap.max()))
    return {
        "version": RESULT_VERSION,
        "units": "millimetres, z up, light at (0, 0, light_height_mm), screen z = 0",
        "shape": {"kind": p.shape.kind, "size_mm": [p.shape.width_mm, p.shape.depth_mm,
                                                    p.shape.height_mm]},
        "light_position_mm": [0.0, 0.0, prm.light_height_mm],
        "lamp": {"diameter_mm": prm.lamp_diameter_mm},
        "ior": prm.ior,
        "extent_mm": list(p.extent_mm),
        "preset": prm.preset,
        "params": json.loads(prm.model_dump_json()),
        "resolutions": {"render": list(p.image_hw),
                        "heightmap_levels": [list(g) for g in start.levels],
                        "mesh": prm.mesh_res},
        "rays": {"optimizer_spp": prm.spp, "verify_rays_per_pixel": prm.verify_spp,
                 "verify_rays": int(verified.render.rays)},
        "lambda": resolved_smoothing(prm.smoothing, p.target, p.shape.kind),
        "crease": resolved_crease(prm.crease, p.shape.kind),
        "haze_weight": resolved_haze_weight(prm.haze_weight, p.target, p.shape.kind),
        "low_pass_weight": resolved_low_pass_weight(prm.low_pass_weight, p.target,
                                                    p.shape.kind),
        "plate_weight": resolved_plate_weight(prm.plate_weight, p.target)
        if prm.whole_plate else 0.0,
        "iterations": state.iteration,
        "resumed_from_iteration": start.resumed_from,
        "seconds_per_iteration": round(run.seconds.get("optimize", 0.0) / max(
            1, state.iteration - (start.resumed_from or 0)), 4),
        "final_loss": state.losses[-1][1] if state.losses else None,
        "final_image_loss": state.losses[-1][2] if state.losses else None,
        "fidelity": run.figures["fidelity"],
        "plate": run.figures["plate"],
        "print": p.print_block,
        "printed": printed.figures if printed is not None else None,
        "tolerance": tol,
        "dessert": dessert,
        "optimizer_vs_mesh": {
            # the figures' one convention: both pictures blurred as judged_figures blurs
            "correlation": round(pearson(seen, judged(caustic)), 4),
            "vs_printed_finished": round(pearson(seen, judged(printed.finished)), 4)
            if printed is not None else None,
            "optimizer_sees": opt.sees,
            "optimizer_fidelity": judged_figures(internal, p.target),
        },
        "heightmap_range_mm": list(heights),
        "jelly": exported.jelly,
        "mold": exported.mold,
        "recipe": exported.recipe,
        "lamp_guidance": run.figures["lamp_guidance"],
        "route": exported.route,
        "engine": {**run.figures["engine"], "python": platform.python_version()},
        "tag": run.figures.get("tag"),
    }


# --- an edible tag: its code read back from the checks' renders (tag.py) ------------------
def _tag_recipe(p: Plan, jelly_height_mm: float) -> str:
    """recipe.md's section on scanning the tag's code ('' without a tag)."""
    if not p.params.tag:
        return ""
    from .tag import choose_code, scan_markdown

    return scan_markdown(choose_code(p.params.tag, p.params, p.extent_mm), p.params,
                         jelly_height_mm)


def _tag_read(run: _Run, name: str, image: np.ndarray, lamp_mm: float | None = None) -> None:
    """Add the read of one render to the ``tag`` figures, when the design has a tag."""
    if run.p.params.tag:
        from .tag import add_read, note_redraw

        block = add_read(run.figures.get("tag"), run.p, name, image, lamp_mm)
        redrawn = run.figures.get("tag_redrawn")
        run.figures["tag"] = note_redraw(block, redrawn) if redrawn else block


# --- the optimiser's views ----------------------------------------------------------------
def make_renderer(p: Plan, image_hw: tuple[int, int] | None = None, spp: int | None = None,
                  seed_offset: int = 0, facets: bool = False, printed: bool = False,
                  plate: bool = False) -> Any:
    """See ``_make_renderer``; a fast renderer also renders the plan's lamp
    (``lamp_diameter_mm``: each sample sees its own point of the disk; benchmarks/lamp.py).
    ``plate``: a fast renderer's image is the plate window around the picture of
    ``image_hw`` (``plate.window``), with the picture's rays (``rays_hw``) and the light
    beyond the window held on its border."""
    hw = image_hw or p.image_hw
    fast = p.params.renderer == "fast"
    win = window(p.shape, p.extent_mm, hw) if plate and fast else None
    r = _make_renderer(p, win.extent_mm if win else p.extent_mm,
                       win.image_hw if win else hw, spp, seed_offset, facets, printed, hw)
    if fast:
        r.lamp_diameter_mm = p.params.lamp_diameter_mm
        if win is not None:
            r.rays_hw, r.hold_in_image = hw, True
    return r


def _make_renderer(p: Plan, extent_mm: tuple[float, float], hw: tuple[int, int],
                   spp: int | None = None, seed_offset: int = 0, facets: bool = False,
                   printed: bool = False, rays_hw: tuple[int, int] | None = None) -> Any:
    """The differentiable renderer the preset asks for, of an image of ``hw`` pixels over
    ``extent_mm`` at the preset's rays per pixel (or ``spp``); ``facets`` renders the
    exported mesh's flat facets, ``printed`` the top as the plan's printer lays and finishes
    it (fast renderer only): for standing layers exactly as the verification measures it
    (``PrintedGridRenderer``), for upright ones by the smooth surface's staircase model
    (``FastRenderer._printed``). ``rays_hw``: the image size whose pixels set the rays
    (default ``hw``)."""
    prm = p.params
    spp = spp or prm.spp
    if prm.renderer == "fast":
        block = p.print_block if printed else None
        if _grid_model(p, rays_hw or hw, spp, block):
            from .render.facetrender import PrintedGridRenderer

            return PrintedGridRenderer(p.shape, prm.light_height_mm, prm.ior, extent_mm, hw,
                                       spp, prm.mesh_res, block, seed=prm.seed + seed_offset)
        if facets:
            from .render.facetrender import FacetRenderer

            return FacetRenderer(p.shape, prm.light_height_mm, prm.ior, extent_mm, hw, spp,
                                 prm.mesh_res, seed=prm.seed + seed_offset, print_block=block)
        from .render.fastrender import FastRenderer

        return FastRenderer(p.shape, prm.light_height_mm, prm.ior, extent_mm, hw, spp,
                            seed=prm.seed + seed_offset, print_block=block)
    from .render.mitsuba_render import MitsubaRenderer

    return MitsubaRenderer(p.shape, prm.light_height_mm, prm.ior, extent_mm, hw, spp,
                           prm.mesh_res, seed=prm.seed + seed_offset)


def _grid_model(p: Plan, hw: tuple[int, int], spp: int, block: dict | None) -> bool:
    """Whether the printed view is the verification's own grid (``PrintedGridRenderer``):
    for standing layers (upright ones are not linear in the heights) when the view traces at
    least GRID_MIN_RAYS_PER_CELL rays for each of the grid's cells. Its chain from the mesh
    to the grid's heights runs through every cell whatever the rays, so a view of far fewer
    rays (the draft preset: 0.02 a cell on the hemisphere) would pay for the cells it does
    not sample; those keep the staircase model on the facets or the smooth surface. A
    picture beside a code on the hemisphere (standard: 0.61 a cell) is on the grid, whose
    picture is the printed render's (benchmarks/results-tags/after-grid)."""
    from .render.printed import grid_cells

    if block is None or block["layer_axis"] == "z" or not changes_top(block):
        return False
    return spp * hw[0] * hw[1] >= GRID_MIN_RAYS_PER_CELL * grid_cells(p.shape)


def _finish_smooths_facets(p: Plan) -> bool:
    """Whether the finish levels the exported mesh's facet creases (its Gaussian is at least
    half a facet wide), so that the last level should render the smooth surface blurred by the
    finish rather than the raw facets (whose crease speckle the finished jelly has not)."""
    prm = p.params
    if not (prm.print_aware and prm.renderer == "fast"):
        return False
    facet_mm = max(p.shape.width_mm, p.shape.depth_mm) / max(1, prm.mesh_res - 1)
    return p.print_block["finish"]["sigma_mm"] >= 0.5 * facet_mm


def _level_views(p: Plan, final: Callable[[], Any], levels: list[tuple[int, int]]) -> Any:
    """Per-level ``optimize.View`` for the fast renderer; None for the Mitsuba renderer.

    The last level renders with ``final()`` (the full-size image; the mesh's facets when the
    design is mesh-aware), asked for when that level begins. Coarser levels render the
    smooth heightmap at the level's own resolution (at least MIN_LEVEL_RENDER px) at the
    preset's rays per pixel: a coarse heightmap shapes only a coarse picture, and a
    sixteenth of the full image's rays draws it as well (commit 9d7c84e has the figures).
    With ``whole_plate`` each level's image is the plate window around its picture
    (``plate``), its target the picture in it, black beside it."""
    if p.params.renderer != "fast":
        return None
    prm = p.params
    last = len(levels) - 1
    cache: dict[int, View] = {}

    def make(renderer: Any, hw: tuple[int, int]) -> View:
        picture = p.target if hw == p.image_hw else images.resize_to(p.target, hw)
        if not prm.whole_plate:
            return View(renderer, picture, hw[0] * hw[1])
        win = window(p.shape, p.extent_mm, hw)
        return View(renderer, win.embed(picture), hw[0] * hw[1], win.distance_outside_px(),
                    win.crop)

    def view(level: int) -> View:
        if level == last:
            cache.clear()
            return make(final(), p.image_hw)
        if level not in cache:
            cache.clear()  # levels only go up: free the coarser level's rays
            long_side = min(prm.render_res, max(MIN_LEVEL_RENDER, max(levels[level])))
            hw = _image_hw(p.extent_mm, long_side)
            cache[level] = make(make_renderer(p, hw, prm.spp, seed_offset=101 * level,
                                              plate=prm.whole_plate), hw)
        return cache[level]

    return view


class _InTurn:
    """Renders with each of its renderers in turn (``renderers[0]`` is the primary view)."""

    def __init__(self, *renderers: Any):
        self.renderers = renderers
        self._k = 0

    def pick(self) -> Any:
        """The renderer of this call (each call the next in turn)."""
        r = self.renderers[self._k % len(self.renderers)]
        self._k += 1
        return r

    def render(self, h: Any) -> Any:
        return self.pick().render(h)

    def incident_flux(self) -> float:
        return self.renderers[0].incident_flux()


def _final_renderer(p: Plan) -> Any:
    """The last level's renderer. Print-aware (fast renderer, a printer that changes the
    top), it renders in turn the top as printed and finished and the top as exported: the
    finish is done by hand and levels more or less than the profile says, so the design is
    made for both ends of it, no finish and the profile's (commit a9316e7 has the trade). For
    standing layers the printed view is the verification's own 0.1 mm grid
    (``_grid_model``)."""
    prm = p.params
    final = make_renderer(p, facets=prm.mesh_aware and not _finish_smooths_facets(p),
                          printed=prm.print_aware, plate=prm.whole_plate)
    if prm.print_aware and prm.renderer == "fast" and changes_top(p.print_block):
        return _InTurn(final, make_renderer(p, facets=prm.mesh_aware, seed_offset=7,
                                            plate=prm.whole_plate))
    return final


def _sees(renderer: Any) -> str:
    """What the last level rendered, in words, for result.json."""
    if not isinstance(renderer, _InTurn):
        return "as designed"
    from .render.facetrender import PrintedGridRenderer

    grid = isinstance(renderer.renderers[0], PrintedGridRenderer)
    return ("printed and finished" + (" (the verification's 0.1 mm grid)" if grid else "")
            + ", and as exported, in turn")


def _save_checkpoint(out: Path, fingerprint: str, st: State,
                     done: Optimised | None = None) -> None:
    """checkpoint.npz: the state, and once the optimisation has ended (``done``) its own
    picture of the result, so that a resumed design goes straight on to the export."""
    buf = io.BytesIO()
    extra = {} if done is None else {"internal": done.internal, "sees": done.sees}
    np.savez(buf, heightmap=st.heightmap, iteration=st.iteration,
             losses=np.array(st.losses, np.float64).reshape(-1, 3),
             elapsed_s=st.elapsed_s, fingerprint=fingerprint, **extra)
    atomic_write(out / CHECKPOINT, buf.getvalue())


def _load_checkpoint(out: Path, fingerprint: str) -> tuple[State, Optimised | None] | None:
    """The checkpoint of this request (the optimisation's result too, once it ended)."""
    path = out / CHECKPOINT
    if not path.is_file():
        return None
    try:
        with np.load(path) as z:
            if str(z["fingerprint"]) != fingerprint:
                return None
            losses = [tuple(float(v) for v in row) for row in z["losses"]]
            st = State(np.array(z["heightmap"], np.float64), int(z["iteration"]),
                       losses, float(z["elapsed_s"]))  # type: ignore[arg-type]
            done = (Optimised(st, np.array(z["internal"], np.float64), str(z["sees"]))
                    if "internal" in z.files else None)
            return st, done
    except (OSError, KeyError, ValueError):
        return None


def _loss_png(losses: list[tuple[float, float, float]], path: Path) -> None:
    """A small loss-curve plot (log scale), drawn with Pillow."""
    from PIL import Image, ImageDraw

    w, h, m = 480, 240, 36
    img = Image.new("RGB", (w, h), "white")
    d = ImageDraw.Draw(img)
    d.rectangle([m, 8, w - 8, h - m], outline=(180, 180, 180))
    vals = [v for _, v, _ in losses if v > 0]
    if len(vals) >= 2:
        lo, hi = math.log10(min(vals)), math.log10(max(vals))
        hi = hi if hi > lo else lo + 1
        n = len(losses)

        def xy(i: int, v: float) -> tuple[float, float]:
            return (m + (w - 8 - m) * i / max(1, n - 1),
                    h - m - (h - m - 8) * (math.log10(max(v, 1e-30)) - lo) / (hi - lo))

        pts = [xy(i, v) for i, (_, v, _) in enumerate(losses)]
        d.line(pts, fill=(200, 60, 40), width=2)
        d.text((m + 4, 10), f"{max(vals):.3g}", fill="black")
        d.text((m + 4, h - m - 14), f"{min(vals):.3g}", fill="black")
    d.text((m, h - m + 6), "iteration", fill="black")
    d.text((4, 10), "loss", fill="black")
    images._atomic_save(img, path)


def _json_default(o: object) -> object:
    if isinstance(o, np.generic):
        return o.item()
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, Path):
        return str(o)
    raise TypeError(f"cannot serialise {type(o).__name__}")
