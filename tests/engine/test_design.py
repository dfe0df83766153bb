"""The engine end to end on the CPU: real Dr.Jit/Mitsuba renders at tiny settings."""

from __future__ import annotations

import json

import numpy as np
import pytest
import trimesh

from worker.engine.design import Cancelled, Progress, design, make_renderer, plan
from worker.engine.params import DesignParams
from worker.engine.pipeline import auto
from worker.engine.pipeline.optimize import State, laplacian_energy, level_resolutions, optimize


def ring_target(n: int = 64) -> np.ndarray:
    """A bright ring on black: simple line art with a known shape."""
    y, x = np.mgrid[0:n, 0:n] / (n - 1) - 0.5
    r = np.hypot(x, y)
    return np.clip(1.0 - np.abs(r - 0.28) / 0.07, 0.0, 1.0) * 0.95 + 0.05


def tiny(**kw) -> DesignParams:
    base = dict(shape="cube", render_res=48, heightmap_res=48, upsampling_steps=1,
                iterations=30, spp=4, mesh_res=64, verify_spp=16, preview_every=5,
                checkpoint_every=10, learning_rate=0.1)
    base.update(kw)
    return DesignParams.from_preset("draft", **base)


def run_optimizer(params: DesignParams, target: np.ndarray):
    p = plan(target, params)
    renderer = make_renderer(p)
    losses: list[float] = []
    st = optimize(renderer, p.target, p.shape, params,
                  State(np.zeros(level_resolutions(p.shape, params)[0])),
                  on_step=lambda s: losses.append(s.image_loss))
    return p, renderer, st, losses


def test_optimising_from_flat_lowers_the_loss_and_matches_the_target():
    # lambda pinned: the optimiser is under test here, not the hemisphere's line-art default
    # (1e8, which from flat needs more than these 60 iterations)
    params = tiny(init="flat", iterations=60, spp=16, shape="hemisphere", smoothing=3e7)
    p, _, st, losses = run_optimizer(params, ring_target())
    assert np.mean(losses[-5:]) < 0.75 * np.mean(losses[:5]), losses[:: max(1, len(losses) // 8)]
    # Judge the result with rays the optimiser never saw: a separate renderer, more rays.
    from worker.engine.render.fastrender import FastRenderer

    judge = FastRenderer(p.shape, params.light_height_mm, params.ior, p.extent_mm, p.image_hw,
                         32, seed=99)
    t = p.target / p.target.mean()

    def image_loss(h):
        img = judge.render(h.astype(np.float32), sample_set=0).numpy()
        return float(np.mean((img / img.mean() - t) ** 2)), img

    start, _ = image_loss(np.zeros(p.shape.grid_shape(params.heightmap_res)))
    final, img = image_loss(st.heightmap)
    assert final < 0.5 * start, (final, start)
    r = np.corrcoef(img.ravel(), p.target.ravel())[0, 1]
    assert r > 0.8, r


@pytest.mark.parametrize("facets", [False, True])
def test_frozen_iterations_are_the_traced_ones(monkeypatch, facets):
    """The optimiser replays each renderer's recorded kernels (``optimize.FREEZE``) after its
    first iteration: the same sample sets, losses and heights as tracing every iteration
    (float rounding aside), on the smooth surface and on the exported mesh's facets, and
    for a disk lamp, whose points come from each sample set's key."""
    import worker.engine.pipeline.optimize as optimize_module

    params = tiny(init="flat", iterations=12, spp=8, shape="hemisphere", smoothing=3e7,
                  lamp_diameter_mm=6.0, upsampling_steps=1)
    runs = []
    for freeze in (False, True):
        monkeypatch.setattr(optimize_module, "FREEZE", freeze)
        p = plan(ring_target(), params)
        renderer = make_renderer(p, facets=facets)
        losses: list[float] = []
        st = optimize(renderer, p.target, p.shape, params,
                      State(np.zeros(level_resolutions(p.shape, params)[0])),
                      on_step=lambda s, out=losses: out.append(s.loss))
        runs.append((np.array(losses), st.heightmap))
    (l0, h0), (l1, h1) = runs
    assert len(l0) == len(l1) == 12
    np.testing.assert_allclose(l1, l0, rtol=2e-4)
    assert np.abs(h1 - h0).max() < 1e-3 * max(1e-9, np.abs(h0).max())
    assert np.abs(h0).max() > 0.05  # the iterations did move the top


def test_smoothing_term_lowers_laplacian_energy():
    target = ring_target()
    _, _, rough, _ = run_optimizer(tiny(init="flat", smoothing=0.0), target)
    _, _, smooth, _ = run_optimizer(tiny(init="flat", smoothing=3e8), target)
    e_rough, e_smooth = laplacian_energy(rough.heightmap), laplacian_energy(smooth.heightmap)
    assert e_smooth < 0.7 * e_rough, (e_smooth, e_rough)


MOLD_WALL_MM = 6.0


@pytest.fixture(scope="module")
def finished(tmp_path_factory):
    out = tmp_path_factory.mktemp("design")
    events: list[Progress] = []
    # the verification's rays per pixel as standard's: the reported figures' convention;
    # mold walls other than build_mold's own default, so a design that drops its
    # mold_wall_mm (or fixes a wall) shows in the mold's size
    result = design(ring_target(), tiny(shape="hemisphere", verify_spp=64,
                                        mold_wall_mm=MOLD_WALL_MM), out,
                    on_progress=events.append)
    return out, result, events


def test_design_writes_every_file_and_figure(finished):
    out, result, events = finished
    for name in result["files"].values():
        assert (out / name).is_file(), name
    saved = json.loads((out / "result.json").read_text())
    assert saved["shape"]["kind"] == "hemisphere"
    assert saved["light_position_mm"] == [0.0, 0.0, 300.0]
    assert saved["iterations"] == 30 and saved["ior"] == 1.35
    for key in ("ssim", "correlation", "fraction_in_extent"):
        assert np.isfinite(saved["fidelity"][key])
    # the ring is line art: its stray light is the render's own, and the crease is recorded
    from worker.engine.checks.metrics import stray_light

    caustic = np.load(out / "caustic.npy").astype(np.float64)
    target = plan(ring_target(), tiny(shape="hemisphere")).target
    # SSIM and correlation of the verification render (caustic.npy, float32) with the
    # target, computed here from their definitions: the render blurred 1 px (scipy's
    # Gaussian: the figures' convention), skimage's SSIM of the two at unit mean, the caustic
    # clipped to the target's range; numpy's Pearson coefficient
    from scipy import ndimage
    from skimage.metrics import structural_similarity

    blurred = ndimage.gaussian_filter(caustic, 1.0)
    t, c = target / target.mean(), blurred / blurred.mean()
    ref_ssim = structural_similarity(np.clip(c, 0, t.max()), t, data_range=float(t.max()))
    assert saved["fidelity"]["ssim"] == pytest.approx(ref_ssim, abs=1e-3)
    assert saved["fidelity"]["ssim"] < 0.99  # a tiny design: far from a perfect picture
    ref_r = float(np.corrcoef(blurred.ravel(), target.ravel())[0, 1])
    assert saved["fidelity"]["correlation"] == pytest.approx(ref_r, abs=1e-3)
    assert saved["fidelity"]["stray_light"] == pytest.approx(stray_light(caustic, target),
                                                             abs=1e-4)
    assert 0.0 <= saved["fidelity"]["stray_light"] < 1.0
    assert saved["crease"] == auto.CREASE
    assert saved["haze_weight"] == auto.resolved_haze_weight(None, target, "hemisphere") > 0
    # the recipe makes the jelly's volume (with a margin) at the design's refractive index
    assert saved["recipe"]["ior"] == saved["ior"]
    assert saved["recipe"]["make_ml"] >= saved["jelly"]["volume_ml"]
    assert saved["print"]["printer"] == "fdm-0.1"
    assert (out / "master.stl").is_file() and (out / "pour_box.stl").is_file()
    stages = [e.stage for e in events]
    assert stages[0] == "start" and stages[-1] == "done" and "verify" in stages
    its = [e.iteration for e in events if e.stage == "optimize"]
    assert its == sorted(its) and its[-1] == 30
    assert any(e.preview_path is not None for e in events if e.stage == "optimize")
    assert all(0.0 <= e.fraction <= 1.0 for e in events)


def test_exported_jelly_and_mold_are_watertight_and_agree(finished):
    out, result, _ = finished
    jelly = trimesh.load(out / "jelly.stl", force="mesh")
    mold = trimesh.load(out / "mold.stl", force="mesh")
    for m in (jelly, mold):
        assert m.is_watertight and m.is_volume
        assert len(m.split(only_watertight=False)) == 1
    assert abs(jelly.bounds[0][2]) < 1e-6  # base on z = 0
    assert np.allclose(jelly.bounds.mean(axis=0)[:2], 0.0, atol=0.5)
    box = np.prod(mold.bounds[1] - mold.bounds[0])
    cavity = box - mold.volume
    assert cavity == pytest.approx(jelly.volume, rel=0.005)
    # result.json's reports (read_stl's own reading of the files) are trimesh's
    from worker.engine.geometry.mesh import mesh_report

    for m, key in ((jelly, "jelly"), (mold, "mold")):
        want, got = mesh_report(m), result[key]
        assert {k: got[k] for k in ("watertight", "is_volume", "bodies", "triangles")} == \
            {k: want[k] for k in ("watertight", "is_volume", "bodies", "triangles")}
        assert got["volume_ml"] == pytest.approx(want["volume_ml"], rel=1e-6)
        assert got["bbox_mm"] == pytest.approx(want["bbox_mm"], abs=1e-4)


def test_mold_walls_are_the_designs_mold_wall_mm(finished):
    """The mold's outer size is the jelly's footprint (about the centre) + two walls of the
    design's mold_wall_mm, and its height the jelly's + one wall, in whole 0.2 mm layers."""
    out, result, _ = finished
    assert result["params"]["mold_wall_mm"] == MOLD_WALL_MM
    jelly = trimesh.load(out / "jelly.stl", force="mesh")
    mold = trimesh.load(out / "mold.stl", force="mesh")
    lo, hi = jelly.bounds
    size = mold.bounds[1] - mold.bounds[0]
    for axis in (0, 1):
        half = max(abs(lo[axis]), abs(hi[axis]))
        assert size[axis] == pytest.approx(2 * half + 2 * MOLD_WALL_MM, abs=1e-3), axis
        # the jelly is centred, so that is its own width + 2 walls, within the centring
        assert size[axis] == pytest.approx(hi[axis] - lo[axis] + 2 * MOLD_WALL_MM, abs=1.0)
    height = hi[2] - lo[2] + MOLD_WALL_MM
    assert height - 1e-6 <= size[2] < height + 0.2 + 1e-6
    assert result["mold"]["bbox_mm"] == pytest.approx(list(size), abs=1e-3)


def test_caustic_of_the_exported_mesh_shows_the_target(finished):
    """The caustic that counts is jelly.stl's under full transport, not the optimiser's."""
    _, result, _ = finished
    assert result["fidelity"]["rendered_from"] == "jelly.stl"
    assert result["fidelity"]["correlation"] > 0.6, result["fidelity"]
    assert result["optimizer_vs_mesh"]["correlation"] > 0.6, result["optimizer_vs_mesh"]


def test_the_caustic_pictures_are_shown_as_the_figures_judge_them(finished, tmp_path):
    """caustic.png and preview.png are caustic.npy (the verification's render) blurred as the
    figures blur it (``metrics.judged``) and tone-mapped by ``images.save_caustic_png``: a
    raw render's ray noise is not shown as grain; the raw render tone-maps otherwise."""
    from PIL import Image

    from worker.engine import images
    from worker.engine.checks.metrics import judged

    out, _, _ = finished
    raw = np.load(out / "caustic.npy").astype(np.float64)
    images.save_caustic_png(judged(raw), tmp_path / "want.png")
    images.save_caustic_png(raw, tmp_path / "raw.png")
    want = np.asarray(Image.open(tmp_path / "want.png"), np.int16)
    for name in ("caustic.png", "preview.png"):
        shown = np.asarray(Image.open(out / name), np.int16)
        assert np.abs(shown - want).max() <= 1, name
    assert np.abs(np.asarray(Image.open(tmp_path / "raw.png"), np.int16) - want).max() > 8


def test_optimizer_vs_mesh_follows_the_figures_convention(finished):
    """The optimiser's picture against the exported mesh's is correlated as every figure
    is: both blurred 1 px (``metrics.judged``), not pixel by pixel through their noise."""
    from worker.engine.checks.metrics import judged, pearson

    out, result, _ = finished
    internal = np.load(out / "checkpoint.npz")["internal"]
    caustic = np.load(out / "caustic.npy")
    want = pearson(judged(internal), judged(caustic))
    assert result["optimizer_vs_mesh"]["correlation"] == pytest.approx(want, abs=1e-4)
    assert want - pearson(internal, caustic) > 0.005, "the noise the blur looks past"


def test_mesh_aware_last_level_fits_the_printed_facets(tmp_path):
    """A coarse mesh (24 vertices across) under a finer heightmap: optimised on the smooth
    surface, the printed facets' picture drifts from the optimiser's; optimised on the facets
    (the default), the two agree and the printed jelly is closer to the target. (On the
    ideal printer: a real one's last level renders its printed grid, which is made of the
    mesh's facets either way.)"""
    runs = {}
    for aware in (False, True):
        params = tiny(shape="hemisphere", mesh_res=24, mesh_aware=aware, iterations=40,
                      spp=8, verify_spp=64, printer="ideal")
        runs[aware] = design(ring_target(), params, tmp_path / str(aware))
    smooth, facets = runs[False], runs[True]
    assert facets["optimizer_vs_mesh"]["correlation"] > 0.97, facets["optimizer_vs_mesh"]
    # both pictures blurred 1 px, as every figure: the facets' disagreement (1 - r) is a
    # small part of the smooth surface's
    assert (1 - facets["optimizer_vs_mesh"]["correlation"]
            < 0.25 * (1 - smooth["optimizer_vs_mesh"]["correlation"]))
    assert facets["fidelity"]["correlation"] > smooth["fidelity"]["correlation"]


def test_cancel_then_resume_from_checkpoint(tmp_path):
    params = tiny(iterations=20, checkpoint_every=5)
    calls = {"n": 0}

    def cancel_after_12() -> bool:
        calls["n"] += 1
        return calls["n"] > 12

    with pytest.raises(Cancelled):
        design(ring_target(), params, tmp_path, should_cancel=cancel_after_12)
    assert (tmp_path / "checkpoint.npz").is_file()
    assert not (tmp_path / "result.json").exists()
    with np.load(tmp_path / "checkpoint.npz") as z:
        assert int(z["iteration"]) == 12
    result = design(ring_target(), params, tmp_path)
    assert result["resumed_from_iteration"] == 12
    assert result["iterations"] == 20


def test_height_bounds_keep_curved_tops_inside_their_rim():
    """Displacing a steep rim outward would make an undercut: the jelly could not be demoulded."""
    from worker.engine.geometry.shapes import Shape
    from worker.engine.pipeline.optimize import height_bounds

    for kind in ("hemisphere", "half_cylinder"):
        shape = Shape.make(kind)
        grid = shape.grid_shape(96)
        lo, hi = height_bounds(shape, grid, 12.0)
        x, y = shape.grid_xy(*grid)
        inside = shape.contains(x, y)
        p = shape.displaced_top(x, y, hi)
        r = np.hypot(p[..., 0], p[..., 1]) if kind == "hemisphere" else np.abs(p[..., 1])
        assert (r[inside] <= shape.radius_mm + 1e-6).all()
        assert (p[..., 2][inside] >= -1e-9).all()
        q = shape.displaced_top(x, y, lo)
        centre = inside & (shape.boundary_distance(x, y) > shape.fade_margin_mm)
        assert (q[..., 2][centre] >= 3.0 - 1e-6).all()


def test_last_level_learning_rate_settles_along_a_half_cosine():
    from worker.engine.pipeline.optimize import final_lr_factor

    f = [final_lr_factor(t, 0.1) for t in np.linspace(0.0, 1.0, 11)]
    assert f[0] == 1.0 and abs(f[-1] - 0.1) < 1e-12 and abs(f[5] - 0.55) < 1e-12
    assert all(a > b for a, b in zip(f, f[1:])), "falls all the way"
    assert final_lr_factor(0.7, 1.0) == 1.0, "1 keeps it constant (the paper preset)"
    assert DesignParams.from_preset("paper").final_lr_decay == 1.0
    with pytest.raises(ValueError):
        DesignParams(final_lr_decay=0.0)


def test_files_are_final_as_their_stage_ends_and_result_json_last(finished):
    """The export's files are offered while the checks go on: each progress report names
    the files final so far; result.json is final only at the end."""
    out, result, events = finished
    stages = [e.stage for e in events]
    assert [s for i, s in enumerate(stages) if i == 0 or s != stages[i - 1]] == [
        "start", "init", "optimize", "export", "verify", "dessert", "tolerance", "done"]
    after_export = next(e for e in events if e.stage == "verify")  # the check's start
    assert {"jelly", "mold", "master", "pour_box", "printer_config", "recipe",
            "heightmap_npy"} <= set(after_export.files)
    assert "caustic" not in after_export.files and "result" not in after_export.files
    assert all("result" not in e.files for e in events[:-1]) and "result" in events[-1].files
    # every file named final exists, and stays what it was (the later stages don't rewrite it)
    assert all((out / result["files"][k]).is_file() for k in after_export.files)
    # the figures arrive with their stage
    first_fid = next(e for e in events if "fidelity" in e.figures)
    assert first_fid.stage == "verify" and first_fid.figures["fidelity"] == result["fidelity"]
    assert events[-1].figures["tolerance"] == result["tolerance"]
    assert events[0].fraction == 0.0 and events[-1].fraction == 1.0
    fractions = [e.fraction for e in events]
    assert fractions == sorted(fractions), "the fraction done never goes back"
    # at the optimisation's end the ETA still counts the checks that follow
    end_opt = [e for e in events if e.stage == "optimize"][-1]
    assert end_opt.eta_s > 0.1 * (events[-1].elapsed_s - end_opt.elapsed_s), end_opt
    assert result["engine"]["variant"].endswith("_ad_rgb")
    assert set(result["cpu_seconds"]) >= {"optimize", "export", "verify", "total"}


def test_a_check_failing_after_the_export_fails_the_design_and_keeps_its_files(
        tmp_path, monkeypatch):
    """A failing dessert render (a stand-in for any check's failure) fails the design with a
    reason that names the files that are still good; result.json is not written."""
    from worker.engine.design import CheckFailed
    from worker.engine.render import dessert

    def broken(*_a, **_k):
        raise ValueError("the plate could not be rendered")

    monkeypatch.setattr(dessert, "render_dessert", broken)
    events: list[Progress] = []
    with pytest.raises(CheckFailed) as err:
        design(ring_target(), tiny(iterations=10), tmp_path, on_progress=events.append)
    assert err.value.stage == "dessert"
    assert "the plate could not be rendered" in str(err.value)
    assert "mold.stl" in str(err.value) and "jelly.stl" in str(err.value)
    assert not (tmp_path / "result.json").exists()
    assert (tmp_path / "mold.stl").is_file() and (tmp_path / "caustic.png").is_file()
    assert {"jelly", "mold", "recipe", "caustic"} <= set(events[-1].files)


def test_resume_after_the_optimisation_goes_straight_to_the_export(tmp_path):
    """Stopped once the optimisation has ended, a design resumes at the export: the
    checkpoint holds the optimiser's own picture, so the OT start and the optimisation are
    not run again, and the result is the same design."""
    params = tiny(iterations=12, checkpoint_every=5)
    ended = {"optimised": False}

    def note(e: Progress) -> None:
        if e.stage == "optimize" and e.iteration == params.iterations:
            ended["optimised"] = True

    with pytest.raises(Cancelled):
        design(ring_target(), params, tmp_path, on_progress=note,
               should_cancel=lambda: ended["optimised"])
    assert not (tmp_path / "jelly.stl").exists() and not (tmp_path / "result.json").exists()
    h = np.load(tmp_path / "heightmap.npy")
    events: list[Progress] = []
    result = design(ring_target(), params, tmp_path, on_progress=events.append)
    assert result["resumed_from_iteration"] == params.iterations
    assert "optimize" not in result["seconds"] and "init" not in result["seconds"]
    assert "optimize" not in {e.stage for e in events}
    assert np.array_equal(np.load(tmp_path / "heightmap.npy"), h)
    assert result["optimizer_vs_mesh"]["correlation"] > 0.5


def test_haze_term_pulls_the_background_light_toward_the_strokes():
    # the same design with and without the haze term, judged by stray light (the share far
    # from every stroke) on rays the optimiser never saw
    from worker.engine.checks.metrics import stray_light
    from worker.engine.render.fastrender import FastRenderer

    target = np.clip((ring_target() - 0.05) / 0.95, 0.0, 1.0)
    stray = {}
    for w in (0.0, 10.0):
        params = tiny(init="flat", iterations=60, spp=16, smoothing=3e7, dark_weight=0.0,
                      haze_weight=w)
        p, _, st, _ = run_optimizer(params, target)
        judge = FastRenderer(p.shape, params.light_height_mm, params.ior, p.extent_mm,
                             p.image_hw, 32, seed=99)
        img = judge.render(st.heightmap.astype(np.float32), sample_set=0).numpy()
        stray[w] = stray_light(img, p.target)
    assert stray[10.0] < 0.5 * stray[0.0], stray


def _independent_render(out, lamp_mm: float = 0.0, rpp: int = 256):
    """jelly.stl as read back, rendered with another seed and 4 times the design's rays."""
    from worker.engine.geometry.mesh import read_stl
    from worker.engine.render.mitsuba_render import render_mesh_caustic

    p = plan(ring_target(), tiny(shape="hemisphere"))
    v, f = read_stl(out / "jelly.stl")
    img = render_mesh_caustic(v, f, p.params.light_height_mm, p.params.ior, p.extent_mm,
                              p.image_hw, rpp, seed=90210, lamp_diameter_mm=lamp_mm).image
    return np.asarray(img, np.float64), p


def test_the_reported_figures_agree_with_an_independent_render(finished):
    """fidelity's figures (metrics' convention: blurred 1 px) lie within 0.03 of jelly.stl's
    picture by 4 times the rays and another seed, judged the same way by scipy's Gaussian;
    the ceiling is the target's own under that blur; the 3 mm lamp's tolerance row lies
    within 0.03 of an independent render under a 3 mm disk, aligned."""
    from scipy import ndimage

    from worker.engine.checks.align import aligned_figures
    from worker.engine.checks.metrics import fidelity

    out, result, _ = finished
    img, p = _independent_render(out)
    ref = fidelity(ndimage.gaussian_filter(img, 1.0), p.target)
    fid = result["fidelity"]
    assert abs(fid["correlation"] - ref["correlation"]) < 0.03, (fid, ref)
    assert abs(fid["ssim"] - ref["ssim"]) < 0.03, (fid, ref)
    perfect = fidelity(ndimage.gaussian_filter(p.target, 1.0), p.target)
    assert fid["ceiling"]["ssim"] == pytest.approx(perfect["ssim"], abs=1e-4)
    assert fid["ceiling"]["correlation"] == pytest.approx(perfect["correlation"], abs=1e-4)
    # (the design itself may score above that ceiling: its loss blurs the render as the
    # figures do, so it can draw a caustic sharper than the target, whose blur scores more)
    row = next(r for r in result["tolerance"]["lamp_sizes"] if r["diameter_mm"] == 3.0)
    disk, _ = _independent_render(out, lamp_mm=3.0)
    want = aligned_figures(disk, p.target, p.extent_mm)
    assert abs(row["correlation"] - want["correlation"]) < 0.03, (row, want)
    assert abs(row["ssim"] - want["ssim"]) < 0.03, (row, want)
    assert result["tolerance"]["ceiling"] == fid["ceiling"]


def test_result_reports_the_molds_own_walls(finished):
    """result.json's mold block carries mold.stl's wall thickness (walls.wall_thickness, as
    the file reads back), at least the default printer's 2 mm at its 1st percentile."""
    from worker.engine.fabrication.walls import wall_thickness
    from worker.engine.geometry.mesh import read_stl

    out, result, _ = finished
    mold = result["mold"]
    assert mold["min_feature_mm"] == 2.0 and mold["wall_mm_p1"] >= 2.0, mold
    again = wall_thickness(*read_stl(out / "mold.stl"), 2.0, seed=7)
    assert mold["wall_mm_p1"] == pytest.approx(again.p1_mm, rel=0.05)
    assert mold["thin_fraction"] == pytest.approx(again.thin_fraction, abs=2e-3)
    assert 0.0 <= mold["top_repair_mm"] and 0.0 <= mold["top_repair_fraction"] <= 1.0


def test_a_faint_tag_is_drawn_again_with_the_next_mask(tmp_path, monkeypatch):
    """A tag design whose code is too faint at the optimiser's check starts again with the
    next mask both readers read: result.json's code, params and target.png are the new
    mask's, its tag block says what the first mask left, and target.png is offered only once
    the optimisation has kept its code. A request that names its mask keeps it. (Every lit
    module is called faint here, FAINT_LIT above 1, so that the check fires at tiny
    settings.)"""
    from PIL import Image

    from worker.engine import tag

    monkeypatch.setattr(tag, "FAINT_LIT", 2.0)
    params = tiny(tag="EC-25", shape="hemisphere", render_res=160, heightmap_res=64,
                  dessert_px=0, verify_printed=False)
    first = tag.plan_tag(params).mask
    events: list[Progress] = []
    result = design(tag.design_target(None, params), params, tmp_path / "auto",
                    on_progress=events.append)
    t = result["tag"]
    second = tag.next_readable_mask("EC-25", t["error_correction"], t["version"], (first,),
                                    t["quiet_zone_modules"])
    assert second is not None and second != first
    assert (t["mask"], result["params"]["tag_mask"]) == (second, second)
    assert t["redrawn"]["mask"] == first and t["redrawn"]["faint_modules"] > 0
    assert t["summary"].startswith(f"Drawn with mask {second}: the first design, with mask "
                                   f"{first}")
    assert "exported" in t["reads"]  # read against the new mask's code (tiny: may not read)
    again = tag.design_target(None, params.model_copy(update={"tag_mask": second}))
    on_disk = np.asarray(Image.open(tmp_path / "auto" / "target.png").convert("L"), float)
    from worker.engine.images import resize_to

    assert np.abs(on_disk / 255 - resize_to(again, on_disk.shape)).max() < 0.02
    # the first mask's target.png is never offered: only the one drawn again
    assert all("tag_redrawn" in e.figures for e in events if "target" in e.files)
    assert "target" in events[-1].files
    assert any(e.figures.get("tag_redrawn", {}).get("mask") == first for e in events)
    named = params.model_copy(update={"tag_mask": first})
    kept = design(tag.design_target(None, named), named, tmp_path / "named")
    assert kept["tag"]["mask"] == first and "redrawn" not in kept["tag"]
