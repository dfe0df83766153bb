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
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from . import images
from .auto import resolved_smoothing
from .files import FILES, atomic_write
from .metrics import fidelity, pearson
from .optimize import Cancelled, State, Step, level_resolutions, optimize
from .params import DesignParams
from .plan import PRINTER_BED_MM, Plan, _image_hw, plan
from .printers import changes_top
from .shapes import resample_heightmap

__all__ = ["design", "plan", "Plan", "Progress", "Cancelled", "PRINTER_BED_MM"]

RESULT_VERSION = 1

CHECKPOINT = "checkpoint.npz"
OT_MAX_RES = 128
MIN_LEVEL_RENDER = 64


@dataclass
class Progress:
    """Progress of a design, for a terminal bar or a job's status."""

    stage: str  # start | init | optimize | verify | export | done
    iteration: int
    iterations: int
    loss: float | None
    elapsed_s: float
    eta_s: float | None
    preview_path: Path | None = None

    @property
    def fraction(self) -> float:
        """0..1 overall, with the optimisation as the first 85 %."""
        if self.stage == "done":
            return 1.0
        opt = self.iteration / self.iterations if self.iterations else 1.0
        base = {"start": 0.0, "init": 0.02, "optimize": 0.05, "verify": 0.9, "export": 0.95}
        if self.stage == "optimize":
            return 0.05 + 0.85 * opt
        return base.get(self.stage, 0.0)


def make_renderer(p: Plan, image_hw: tuple[int, int] | None = None, spp: int | None = None,
                  seed_offset: int = 0, facets: bool = False, printed: bool = False) -> Any:
    """See ``_make_renderer``; a fast renderer also renders the plan's lamp
    (``lamp_diameter_mm``: each sample sees its own point of the disk)."""
    r = _make_renderer(p, image_hw, spp, seed_offset, facets, printed)
    if p.params.renderer == "fast":
        r.lamp_diameter_mm = p.params.lamp_diameter_mm
    return r


def _make_renderer(p: Plan, image_hw: tuple[int, int] | None = None, spp: int | None = None,
                   seed_offset: int = 0, facets: bool = False, printed: bool = False) -> Any:
    """The differentiable renderer the preset asks for (by default at the plan's image size
    and the preset's rays per pixel); ``facets`` renders the exported mesh's flat facets,
    ``printed`` the top as the plan's printer lays and finishes it (fast renderer only):
    for standing layers exactly as the verification measures it (``PrintedGridRenderer``),
    for upright ones by the smooth surface's staircase model (``FastRenderer._printed``)."""
    prm = p.params
    hw = image_hw or p.image_hw
    spp = spp or prm.spp
    if prm.renderer == "fast":
        block = p.print_block if printed else None
        if _grid_model(p, hw, spp, block):
            from .facetrender import PrintedGridRenderer

            return PrintedGridRenderer(p.shape, prm.light_height_mm, prm.ior, p.extent_mm, hw,
                                       spp, prm.mesh_res, block, seed=prm.seed + seed_offset)
        if facets:
            from .facetrender import FacetRenderer

            return FacetRenderer(p.shape, prm.light_height_mm, prm.ior, p.extent_mm, hw, spp,
                                 prm.mesh_res, seed=prm.seed + seed_offset, print_block=block)
        from .fastrender import FastRenderer

        return FastRenderer(p.shape, prm.light_height_mm, prm.ior, p.extent_mm, hw, spp,
                            seed=prm.seed + seed_offset, print_block=block)
    from .mitsuba_render import MitsubaRenderer

    return MitsubaRenderer(p.shape, prm.light_height_mm, prm.ior, p.extent_mm, hw, spp,
                           prm.mesh_res, seed=prm.seed + seed_offset)


def _grid_model(p: Plan, hw: tuple[int, int], spp: int, block: dict | None) -> bool:
    """Whether the printed view is the verification's own grid (``PrintedGridRenderer``):
    for standing layers (upright ones are not linear in the heights) when the view traces at
    least one ray for every two of the grid's cells. It samples every cell, so a view of
    fewer rays (the draft preset) would pay for the rays it did not ask for; those keep the
    smooth surface's model."""
    from .printed import grid_cells

    if block is None or block["layer_axis"] == "z" or not changes_top(block):
        return False
    return spp * hw[0] * hw[1] >= 0.5 * grid_cells(p.shape)


def _finish_smooths_facets(p: Plan) -> bool:
    """Whether the finish levels the exported mesh's facet creases (its Gaussian is at least
    half a facet wide), so that the last level should render the smooth surface blurred by the
    finish rather than the raw facets (whose crease speckle the finished jelly has not)."""
    prm = p.params
    if not (prm.print_aware and prm.renderer == "fast"):
        return False
    facet_mm = max(p.shape.width_mm, p.shape.depth_mm) / max(1, prm.mesh_res - 1)
    return p.print_block["finish"]["sigma_mm"] >= 0.5 * facet_mm


def _level_views(p: Plan, final: Any, levels: list[tuple[int, int]]) -> Any:
    """Per-level (renderer, target) for the fast renderer; None for the Mitsuba renderer.

    The last level renders with ``final`` (the full-size image; the mesh's facets when the
    design is mesh-aware). Coarser levels render the smooth heightmap at the level's own
    resolution (at least MIN_LEVEL_RENDER px) at the preset's rays per pixel. (They used to
    trace as many rays as the full-size image, for less noise; with a sixteenth of them at
    64 px the coarse levels cost 0.6 s instead of 4 s each and the standard designs came
    out as well: text on the cube, judge SSIM 0.659 -> 0.668, the camera photograph on the
    hemisphere, correlation 0.824 -> 0.822, the ring printed and finished 0.929 -> 0.937.)"""
    if p.params.renderer != "fast":
        return None
    prm = p.params
    last = len(levels) - 1
    cache: dict[int, tuple[Any, np.ndarray]] = {}

    def view(level: int) -> tuple[Any, np.ndarray]:
        if level == last:
            cache.clear()
            return final, p.target
        if level not in cache:
            cache.clear()  # levels only go up: free the coarser level's rays
            long_side = min(prm.render_res, max(MIN_LEVEL_RENDER, max(levels[level])))
            hw = _image_hw(p.extent_mm, long_side)
            cache[level] = (make_renderer(p, hw, prm.spp, seed_offset=101 * level),
                            images.resize_to(p.target, hw))
        return cache[level]

    return view


class _InTurn:
    """Renders with each of its renderers in turn (``renderers[0]`` is the primary view)."""

    def __init__(self, *renderers: Any):
        self.renderers = renderers
        self._k = 0

    def render(self, h: Any) -> Any:
        r = self.renderers[self._k % len(self.renderers)]
        self._k += 1
        return r.render(h)

    def incident_flux(self) -> float:
        return self.renderers[0].incident_flux()


def _final_renderer(p: Plan) -> Any:
    """The last level's renderer. Print-aware (fast renderer, a printer that changes the
    top), it renders in turn the top as printed and finished and the top as exported: the
    finish is done by hand and levels more or less than the profile says, so the design is
    made for both ends of it, no finish and the profile's. (Standard, against rendering only
    the finished top: the exported mesh's picture of a photograph on the prism r 0.90 ->
    0.95, on the half-cylinder 0.90 -> 0.97, of text on the cube SSIM 0.65 -> 0.62 and r
    0.91 -> 0.96; the printed and finished star on the cube r 0.956 -> 0.932, text on the
    cube 0.959 -> 0.938, the ring on the hemisphere 0.939 -> 0.934.) For standing layers the
    printed view is the verification's own 0.1 mm grid (``_grid_model``)."""
    prm = p.params
    final = make_renderer(p, facets=prm.mesh_aware and not _finish_smooths_facets(p),
                          printed=prm.print_aware)
    if prm.print_aware and prm.renderer == "fast" and changes_top(p.print_block):
        return _InTurn(final, make_renderer(p, facets=prm.mesh_aware, seed_offset=7))
    return final


def _sees(renderer: Any) -> str:
    """What the last level rendered, in words, for result.json."""
    if not isinstance(renderer, _InTurn):
        return "as designed"
    from .facetrender import PrintedGridRenderer

    grid = isinstance(renderer.renderers[0], PrintedGridRenderer)
    return ("printed and finished" + (" (the verification's 0.1 mm grid)" if grid else "")
            + ", and as exported, in turn")


def _save_checkpoint(out: Path, fingerprint: str, st: State) -> None:
    buf = io.BytesIO()
    np.savez(buf, heightmap=st.heightmap, iteration=st.iteration,
             losses=np.array(st.losses, np.float64).reshape(-1, 3),
             elapsed_s=st.elapsed_s, fingerprint=fingerprint)
    atomic_write(out / CHECKPOINT, buf.getvalue())


def _load_checkpoint(out: Path, fingerprint: str) -> State | None:
    path = out / CHECKPOINT
    if not path.is_file():
        return None
    try:
        with np.load(path) as z:
            if str(z["fingerprint"]) != fingerprint:
                return None
            losses = [tuple(float(v) for v in row) for row in z["losses"]]
            return State(np.array(z["heightmap"], np.float64), int(z["iteration"]),
                         losses, float(z["elapsed_s"]))  # type: ignore[arg-type]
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
    Cancelled when ``should_cancel()`` turns true between iterations.
    Returns the dict written to result.json.
    """
    p = plan(target, params)
    prm = p.params
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    report = on_progress or (lambda _p: None)

    def progress(stage: str, it: int, loss: float | None, eta: float | None,
                 preview: Path | None = None) -> None:
        report(Progress(stage, it, prm.iterations, loss, time.perf_counter() - t0, eta, preview))

    def check_cancel() -> None:  # between the late stages (optimize checks every iteration)
        if should_cancel is not None and should_cancel():
            raise Cancelled("the design was cancelled")

    progress("start", 0, None, None)
    images.save_gray_png(p.target, out / FILES["target"])
    from .backend import init_mitsuba

    mi = init_mitsuba()
    seconds: dict[str, float] = {}

    # --- start: a checkpoint of this very request, the optimal-transport start, or flat ----
    levels = level_resolutions(p.shape, prm)
    state = _load_checkpoint(out, p.fingerprint)
    resumed_from = state.iteration if state is not None else None
    detail = None
    t = time.perf_counter()
    if prm.init == "ot":
        progress("init", 0, None, None)
        from .ot import ot_initial_heightmap

        # The transport map is smooth at the scale of the target's features; solving it on a
        # grid of at most OT_MAX_RES and resampling costs a fraction of the full-size solve.
        ot_grid = p.shape.grid_shape(min(OT_MAX_RES, max(levels[-1])))
        start = ot_initial_heightmap(p.shape, prm.light_height_mm, prm.ior, p.extent_mm,
                                     p.target, ot_grid, max_abs_mm=prm.max_displacement_mm)
        detail = resample_heightmap(np.asarray(start, np.float64), *levels[-1])
    if state is None:
        state = State(detail if detail is not None else np.zeros(levels[0]))
    seconds["init"] = time.perf_counter() - t

    # --- optimise ----------------------------------------------------------------------
    renderer = _final_renderer(p)
    t_opt = time.perf_counter()
    preview_path = out / FILES["preview"]

    def on_step(s: Step) -> None:
        done = s.iteration - (resumed_from or 0)
        per_it = (time.perf_counter() - t_opt) / max(1, done)
        eta = per_it * (s.iterations - s.iteration) + 0.1 * per_it * s.iterations
        shown = None
        if s.iteration == 1 or s.iteration % prm.preview_every == 0 or s.iteration == s.iterations:
            img = s.image()
            images.save_caustic_png(img, preview_path)
            shown = preview_path
        progress("optimize", s.iteration, s.loss, eta, shown)

    state = optimize(renderer, p.target, p.shape, prm, state, on_step=on_step,
                     should_cancel=should_cancel,
                     on_checkpoint=lambda st: _save_checkpoint(out, p.fingerprint, st),
                     detail=detail, views=_level_views(p, renderer, levels))
    seconds["optimize"] = time.perf_counter() - t_opt
    _save_checkpoint(out, p.fingerprint, state)
    check_cancel()
    heightmap = state.heightmap

    # --- the optimiser's own view of the final heightmap --------------------------------
    primary = renderer.renderers[0] if isinstance(renderer, _InTurn) else renderer
    internal = primary.render(mi.TensorXf(heightmap.astype(np.float32))).numpy()
    internal = np.asarray(internal, np.float64)

    # --- export the jelly and read it back: what is printed is what we verify -------------
    progress("export", prm.iterations, state.losses[-1][1] if state.losses else None, None)
    t = time.perf_counter()
    import trimesh

    from .mesh import build_jelly_mesh, mesh_report, write_stl
    from .mold import build_mold
    from .recipe import lamp_guidance, recipe, recipe_markdown

    jelly = build_jelly_mesh(p.shape, heightmap, prm.mesh_res)
    write_stl(jelly, out / FILES["jelly"])
    mold = build_mold(jelly, wall_mm=prm.mold_wall_mm, bed_mm=PRINTER_BED_MM)
    write_stl(mold, out / FILES["mold"])
    from .printers import get_printer
    from .route import write_print_files

    route = write_print_files(jelly, p.shape, get_printer(prm.printer), out)
    seconds["export"] = time.perf_counter() - t

    progress("verify", prm.iterations, None, None)
    t = time.perf_counter()
    from .mitsuba_render import MeshScene

    printed = trimesh.load(out / FILES["jelly"], force="mesh")
    printed_mold = trimesh.load(out / FILES["mold"], force="mesh")
    scene = MeshScene(np.asarray(printed.vertices), np.asarray(printed.faces), prm.ior)
    verify = scene.render(prm.light_height_mm, p.extent_mm, p.image_hw, prm.verify_spp,
                          seed=prm.seed + 1, lamp_diameter_mm=prm.lamp_diameter_mm)
    caustic = np.asarray(verify.image, np.float64)
    images.save_caustic_png(caustic, out / FILES["caustic"])
    np.save(out / FILES["caustic_npy"], caustic.astype(np.float32))
    images.save_caustic_png(caustic, preview_path)
    seconds["verify"] = time.perf_counter() - t
    check_cancel()

    # --- what the user gets: the top as printed and finished; the kitchen's tolerance ------
    from .verify import tolerance, verify_printed

    t = time.perf_counter()
    pv, pf = np.asarray(printed.vertices), np.asarray(printed.faces)
    as_printed = None
    if prm.verify_printed:
        as_printed = verify_printed(pv, pf, p, prm.verify_spp, seed=prm.seed + 2,
                                    designed=caustic)
        images.save_caustic_png(as_printed.raw, out / FILES["caustic_raw"])
        images.save_caustic_png(as_printed.finished, out / FILES["caustic_finished"])
        seconds["verify_printed"] = time.perf_counter() - t
    check_cancel()
    dessert = None
    if prm.dessert_px:
        from .dessert import render_dessert

        t = time.perf_counter()
        w_px = prm.dessert_px
        dessert = render_dessert(pv, pf, prm.light_height_mm, prm.ior, out / FILES["dessert"],
                                 size_px=(w_px, w_px * 3 // 4), seed=prm.seed,
                                 spp=16 if w_px >= 480 else 4)
        seconds["dessert"] = time.perf_counter() - t
        check_cancel()
    t = time.perf_counter()
    tol = tolerance(scene, p, caustic, max(4, prm.verify_spp // 4), seed=prm.seed + 3)
    seconds["tolerance"] = time.perf_counter() - t
    check_cancel()

    # --- the rest of the files ----------------------------------------------------------
    lo, hi = images.save_heightmap_png(heightmap, out / FILES["heightmap_png"])
    np.save(out / FILES["heightmap_npy"], heightmap.astype(np.float32))
    atomic_write(out / FILES["loss_csv"], "iteration,loss,image_loss\n" + "".join(
        f"{int(i)},{v:.8g},{iv:.8g}\n" for i, v, iv in state.losses))
    _loss_png(state.losses, out / FILES["loss_png"])
    jelly_info = mesh_report(printed)  # the files as a slicer reads them
    mold_info = mesh_report(printed_mold)
    rec = recipe(jelly_info["volume_ml"], ior=prm.ior)
    lamp = lamp_guidance(prm.light_height_mm, jelly_info["bbox_mm"][2], prm.ior,
                         prm.lamp_diameter_mm, tol)
    atomic_write(out / FILES["recipe"], recipe_markdown(
        rec, silicone=route["silicone"], split_master="parts" in route["master"], lamp=lamp))

    fid = fidelity(caustic, p.target)
    fid_blur = fidelity(caustic, p.target, blur_px=1.0)
    incident = float(verify.incident_flux)
    result: dict[str, Any] = {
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
        "resolutions": {"render": list(p.image_hw), "heightmap_levels": [list(g) for g in levels],
                        "mesh": prm.mesh_res},
        "rays": {"optimizer_spp": prm.spp, "verify_rays_per_pixel": prm.verify_spp,
                 "verify_rays": int(verify.rays)},
        "lambda": resolved_smoothing(prm.smoothing, p.target, p.shape.kind),
        "iterations": state.iteration,
        "resumed_from_iteration": resumed_from,
        "seconds": {**{k: round(v, 3) for k, v in seconds.items()},
                    "total": round(time.perf_counter() - t0, 3)},
        "seconds_per_iteration": round(seconds["optimize"] / max(1, state.iteration
                                                                  - (resumed_from or 0)), 4),
        "final_loss": state.losses[-1][1] if state.losses else None,
        "final_image_loss": state.losses[-1][2] if state.losses else None,
        "fidelity": {
            "ssim": round(fid["ssim"], 4),
            "correlation": round(fid["correlation"], 4),
            "ssim_blur1px": round(fid_blur["ssim"], 4),
            "correlation_blur1px": round(fid_blur["correlation"], 4),
            "fraction_in_extent": round(verify.flux_in_extent / incident, 4) if incident else 0,
            "fraction_on_plate": round(verify.flux_on_plate / incident, 4) if incident else 0,
            "rendered_from": FILES["jelly"],
        },
        "print": p.print_block,
        "printed": as_printed.figures if as_printed is not None else None,
        "tolerance": tol,
        "dessert": dessert,
        "optimizer_vs_mesh": {
            "correlation": round(pearson(internal, caustic), 4),
            "vs_printed_finished": round(pearson(internal, as_printed.finished), 4)
            if as_printed is not None else None,
            "optimizer_sees": _sees(renderer),
            "optimizer_fidelity": {k: round(v, 4) for k, v in fidelity(internal, p.target).items()},
        },
        "heightmap_range_mm": [lo, hi],
        "jelly": jelly_info,
        "mold": mold_info,
        "recipe": rec,
        "lamp_guidance": lamp,
        "route": route,
        "files": {k: v for k, v in FILES.items() if (out / v).exists() or k == "result"},
        "engine": {"variant": mi.variant(), "python": platform.python_version()},
    }
    atomic_write(out / FILES["result"], json.dumps(result, indent=2, default=_json_default))
    progress("done", prm.iterations, result["final_loss"], 0.0, out / FILES["caustic"])
    return result


def _json_default(o: object) -> object:
    if isinstance(o, np.generic):
        return o.item()
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, Path):
        return str(o)
    raise TypeError(f"cannot serialise {type(o).__name__}")
