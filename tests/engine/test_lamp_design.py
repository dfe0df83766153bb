"""A design for a lamp of a size, from the command line: --lamp-diameter reaches the engine,
result.json records the lamp, judges the picture under it, and reports the tolerance after
the best shift and scale with lamp-size rows; the recipe and result.json say which lamp to
use."""

from __future__ import annotations

import json

import numpy as np
import pytest
from PIL import Image

pytest.importorskip("mitsuba")

from tests.engine.test_design import ring_target  # noqa: E402
from worker.cli import main  # noqa: E402

TINY = ["--preset", "draft", "--shape", "cube", "--render-res", "48", "--heightmap-res", "48",
        "--upsampling-steps", "1", "--iterations", "20", "--spp", "4", "--mesh-res", "64",
        "--verify-spp", "16", "--dessert-px", "0", "--no-verify-printed", "--quiet"]


@pytest.fixture(scope="module")
def lamp_design(tmp_path_factory):
    d = tmp_path_factory.mktemp("lamp")
    png = d / "ring.png"
    Image.fromarray((ring_target() * 255).astype(np.uint8)).save(png)
    out = d / "out"
    assert main(["design", str(png), "--out", str(out), "--lamp-diameter", "10", *TINY]) == 0
    return out, json.loads((out / "result.json").read_text())


def test_result_records_the_lamp_and_judges_the_picture_under_it(lamp_design):
    import trimesh

    from worker.engine.checks.metrics import pearson
    from worker.engine.design import plan
    from worker.engine.params import DesignParams
    from worker.engine.render.mitsuba_render import MeshScene

    out, result = lamp_design
    assert result["lamp"] == {"diameter_mm": 10.0}
    assert result["params"]["lamp_diameter_mm"] == 10.0
    prm = DesignParams(**result["params"])
    p = plan(np.asarray(Image.open(out / "target.png"), np.float64) / 255.0, prm)
    jelly = trimesh.load(out / "jelly.stl", force="mesh")
    scene = MeshScene(np.asarray(jelly.vertices), np.asarray(jelly.faces), prm.ior)
    # the verification renders the plate window with the picture's rays and keeps the
    # picture's pixels
    win = p.plate
    args = (prm.light_height_mm, win.extent_mm, win.image_hw,
            prm.verify_spp * win.picture_pixels / np.prod(win.image_hw))
    under = win.crop(scene.render(*args, seed=prm.seed + 1, lamp_diameter_mm=10.0).image)
    point = win.crop(scene.render(*args, seed=prm.seed + 1).image)
    # the design's verification is that render under the 10 mm lamp (the same rays), judged
    # as every figure is (blurred 1 px) ...
    from scipy import ndimage

    assert result["fidelity"]["correlation"] == pytest.approx(
        pearson(ndimage.gaussian_filter(under, 1.0), p.target), abs=2e-3)
    # ... and not the point lamp's: the verification's picture (caustic.npy) is that render,
    # which differs from the point lamp's (their correlations may differ by little)
    caustic = np.load(out / "caustic.npy")
    np.testing.assert_allclose(caustic, under, rtol=1e-5, atol=1e-6 * float(under.max()))
    assert np.abs(caustic - point).max() > 0.05 * float(point.max())


def test_tolerance_is_after_the_best_shift_and_scale_with_lamp_sizes(lamp_design):
    _, result = lamp_design
    tol = result["tolerance"]
    assert tol["lamp_diameter_mm"] == 10.0
    assert [r["diameter_mm"] for r in tol["lamp_sizes"]] == [0.0, 3.0, 5.0, 10.0, 20.0]
    assert all(len(row["shift_mm"]) == 2 for row in (*tol["cases"], *tol["lamp_sizes"]))
    # the lamp 5 mm off the axis moves the picture the other way (-x), by about
    # 5 z / ((H - z) n) mm: 5 * 67 / (233 * 1.35) = 1.1 mm for the 67 mm cube
    off = next(c for c in tol["cases"] if c["case"] == "lamp 5 mm off axis")
    assert -2.0 < off["shift_mm"][0] < -0.4 and abs(off["shift_mm"][1]) < 0.5
    # a 20 mm lamp blurs the picture more than a point (judged blurred 1 px, as every
    # figure is); the design is made for its 10 mm lamp and the judged blur, so the SSIM
    # it loses between the two is small
    rows = {r["diameter_mm"]: r for r in tol["lamp_sizes"]}
    assert rows[20.0]["ssim"] < rows[0.0]["ssim"] - 0.005
    assert rows[20.0]["correlation"] < rows[0.0]["correlation"] - 0.01
    largest = tol["largest_lamp_mm"]
    assert largest is None or 0.0 <= largest <= 20.0
    assert "shift and scale" in tol["summary"] and "20 mm" in tol["summary"]


def _aligned_correlation(image: np.ndarray, target: np.ndarray, extent_mm, shift_mm, scale
                         ) -> float:
    """An independent reference for a tolerance row's correlation: the picture blurred by
    1 px (scipy's Gaussian: the figures' convention), resampled by scipy's map_coordinates at
    the row's shift and scale (align's convention, image(s q + shift) ~ target(q), row 0 the
    +y edge), correlated by numpy's corrcoef."""
    from scipy import ndimage

    image = ndimage.gaussian_filter(np.asarray(image, np.float64), 1.0)
    H, W = target.shape
    rows, cols = np.mgrid[0:H, 0:W].astype(np.float64)
    src_r = (H - 1) / 2 + scale * (rows - (H - 1) / 2) - shift_mm[1] / (extent_mm[1] / H)
    src_c = (W - 1) / 2 + scale * (cols - (W - 1) / 2) + shift_mm[0] / (extent_mm[0] / W)
    warped = ndimage.map_coordinates(np.asarray(image, np.float64), [src_r, src_c], order=1,
                                     mode="constant", cval=0.0)
    return float(np.corrcoef(warped.ravel(), np.asarray(target, np.float64).ravel())[0, 1])


def test_tolerance_rows_are_the_correlation_at_their_shift_and_scale(lamp_design):
    """Each row's correlation is the picture's (blurred 1 px) at the shift and scale it
    reports (checked by an independent resampling), that scale is the best one near it, and
    aligning never scores below the picture as it is: for the design's own lamp (its
    verification render, caustic.npy) and for the lamp 5 mm off the axis (rendered here
    again, same rays)."""
    import trimesh
    from scipy import ndimage

    from worker.engine.design import plan
    from worker.engine.params import DesignParams
    from worker.engine.render.mitsuba_render import MeshScene

    out, result = lamp_design
    tol = result["tolerance"]
    prm = DesignParams(**result["params"])
    p = plan(np.asarray(Image.open(out / "target.png"), np.float64) / 255.0, prm)
    target = p.target
    own = next(r for r in tol["lamp_sizes"] if r["diameter_mm"] == 10.0)
    assert {k: v for k, v in own.items() if k != "diameter_mm"} == tol["designed"]
    jelly = trimesh.load(out / "jelly.stl", force="mesh")
    scene = MeshScene(np.asarray(jelly.vertices), np.asarray(jelly.faces), prm.ior)
    off = scene.render(prm.light_height_mm, p.extent_mm, p.image_hw, tol["rays_per_pixel"],
                       seed=prm.seed + 3, light_offset_mm=(5.0, 0.0),
                       lamp_diameter_mm=10.0).image
    case = next(c for c in tol["cases"] if c["case"] == "lamp 5 mm off axis")
    for row, image in ((own, np.load(out / "caustic.npy")), (case, np.asarray(off))):
        at = _aligned_correlation(image, target, p.extent_mm, row["shift_mm"], row["scale"])
        # the row's figures are rounded (shift to 0.01 mm, correlation to 1e-4)
        assert row["correlation"] == pytest.approx(at, abs=3e-3), (row, at)
        blurred = ndimage.gaussian_filter(np.asarray(image, np.float64), 1.0)
        plain = float(np.corrcoef(blurred.ravel(), target.ravel())[0, 1])
        assert row["correlation"] >= plain - 1e-3, (row, plain)
        for ds in (-0.05, 0.05):  # no better scale beside it (Nelder-Mead's tolerance 0.02)
            near = _aligned_correlation(image, target, p.extent_mm, row["shift_mm"],
                                        row["scale"] + ds)
            assert near <= at + 2e-3, (row, ds, near, at)


def test_recipe_and_result_carry_the_lamp_guidance(lamp_design):
    out, result = lamp_design
    g = result["lamp_guidance"]  # after the tolerance report: its measured figures
    assert g["lamp_diameter_mm"] == 10.0 and g["light_height_mm"] == 300.0
    assert g["shift_source"] == "measured" and g["lamp_source"] == "measured"
    # recipe.md is final at the export, before the checks: the same guidance from the
    # formula, the lamp named by the size the jelly was made for
    md = (out / "recipe.md").read_text()
    assert "## The lamp" in md and g["lines"][0] in md
    assert "Use a lamp about 10 mm across, the size the jelly was designed for" in md
    assert "mm the other way" in md


@pytest.mark.parametrize("value", ["-1", "500", "ten"])
def test_a_bad_lamp_diameter_is_refused_before_anything_is_written(tmp_path, capsys, value):
    png = tmp_path / "ring.png"
    Image.fromarray((ring_target() * 255).astype(np.uint8)).save(png)
    argv = ["design", str(png), "--out", str(tmp_path / "out"), "--lamp-diameter", value, *TINY]
    try:
        rc = main(argv)
    except SystemExit as exc:  # argparse refuses what is not a number
        rc = exc.code
    assert rc == 2
    assert "lamp" in capsys.readouterr().err
    assert not (tmp_path / "out").exists()
