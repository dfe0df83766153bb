"""Lamp guidance: the blur formula, the figures the tolerance report measures, plain words."""

from __future__ import annotations

import numpy as np
import pytest

from worker.engine.checks.verify import lamp_range_mm, largest_lamp_mm
from worker.engine.fabrication.recipe import lamp_blur_mm, lamp_guidance, recipe, recipe_markdown


def test_blur_formula_gives_the_issues_figure_for_the_star_on_the_cube():
    # issue 16: the 67 mm cube under a 10 mm lamp at 300 mm blurs by about 2 mm
    assert lamp_blur_mm(10.0, 300.0, 67.0, 1.35) == pytest.approx(10 * 67 / (233 * 1.35))
    assert 1.9 < lamp_blur_mm(10.0, 300.0, 67.0, 1.35) < 2.3
    assert lamp_blur_mm(0.0, 300.0, 67.0, 1.35) == 0.0
    with pytest.raises(ValueError, match="above the jelly"):
        lamp_blur_mm(10.0, 50.0, 67.0, 1.35)


def test_largest_lamp_interpolates_where_the_correlation_falls_below():
    rows = [{"diameter_mm": d, "correlation": r}
            for d, r in ((0, 0.99), (3, 0.98), (5, 0.96), (10, 0.86), (20, 0.6))]
    assert largest_lamp_mm(rows) == pytest.approx(5 + 5 * 0.06 / 0.10, abs=0.05)  # 8 mm
    assert largest_lamp_mm([{**r, "correlation": 0.95} for r in rows]) == 20.0  # lower bound
    assert largest_lamp_mm([{**r, "correlation": 0.5} for r in rows]) is None
    assert lamp_range_mm(rows)[0] == 0.0  # a point design keeps it from a point up


def test_guidance_uses_the_measured_figures_and_says_how_high_a_larger_lamp_hangs():
    tol = {"largest_lamp_mm": 8.0, "keeps_correlation": 0.9,
           "cases": [{"case": "lamp 10% higher", "scale": 0.97, "shift_mm": [0, 0]},
                     {"case": "lamp 10% lower", "scale": 1.03, "shift_mm": [0, 0]},
                     {"case": "lamp 5 mm off axis", "scale": 1.0, "shift_mm": [-0.6, 0.8]}]}
    g = lamp_guidance(300.0, 60.0, 1.35, 0.0, tol)
    assert g["shift_mm_per_mm_off_axis"] == pytest.approx(0.2)  # 1 mm moved for 5 mm off
    assert g["shift_source"] == "measured" and g["scale_source"] == "measured"
    assert g["scale_percent_per_cm_of_height"] == pytest.approx(0.06 / 60 * 10 * 100)  # 1 %
    # keep the blur of the 8 mm lamp at 300 mm: z + (H - z) D / 8
    assert [h["diameter_mm"] for h in g["larger_lamps"]] == [10.0, 20.0, 30.0]
    assert g["larger_lamps"][1]["light_height_mm"] == pytest.approx(60 + 240 * 20 / 8, abs=5)
    text = " ".join(g["lines"])
    assert "at most 8 mm across" in text and "300 mm above the plate" in text
    assert "0.20 mm the other way" in text and "higher" in text
    # without measurements the formula stands in
    f = lamp_guidance(300.0, 60.0, 1.35, 10.0)
    assert f["shift_source"] == "formula"
    assert f["shift_mm_per_mm_off_axis"] == pytest.approx(60 / (240 * 1.35), abs=1e-3)
    assert f["blur_mm"] == pytest.approx(10 * 60 / (240 * 1.35), abs=0.01)
    assert "10 mm across" in " ".join(f["lines"])


def test_recipe_has_the_lamp_section_when_given():
    r = recipe(300.0, ior=1.35)
    g = lamp_guidance(300.0, 60.0, 1.35, 5.0)
    md = recipe_markdown(r, lamp=g)
    assert "## The lamp" in md
    assert all(f"- {line}" in md for line in g["lines"])
    assert "## The lamp" not in recipe_markdown(r)


def test_a_design_for_a_lamp_keeps_the_picture_over_a_range_of_lamps():
    # a design sharpened for a 10 mm lamp (benchmarks/results-lamp: the star on the cube)
    rows = [{"diameter_mm": d, "correlation": r}
            for d, r in ((0, 0.64), (3, 0.72), (5, 0.82), (10, 0.95), (20, 0.79))]
    lo, hi = lamp_range_mm(rows)
    assert lo == pytest.approx(5 + 5 * 0.08 / 0.13, abs=0.05)  # 8.1 mm
    assert hi == pytest.approx(10 + 10 * 0.05 / 0.16, abs=0.05)  # 13.1 mm
    g = lamp_guidance(300.0, 67.0, 1.35, 10.0, {"largest_lamp_mm": hi, "smallest_lamp_mm": lo})
    assert f"{lo:g} to {hi:g} mm across" in " ".join(g["lines"])


def test_a_perfect_jelly_bounds_the_lamp_by_the_pictures_detail():
    """The target blurred by the lamp's disk: fine lines tolerate a smaller lamp than a
    broad ring, and the estimate falls as the jelly grows taller (the blur grows with z)."""
    from worker.engine.fabrication.recipe import perfect_jelly_lamp_mm

    yy, xx = np.mgrid[0:128, 0:128]
    rr = np.hypot(xx - 63.5, yy - 63.5)
    thin = ((rr > 38) & (rr < 41)).astype(float)  # 3 px = 1.2 mm lines over 50 mm
    broad = ((rr > 30) & (rr < 50)).astype(float)  # 8 mm band
    a = perfect_jelly_lamp_mm(thin, (50.0, 50.0), 300.0, 60.0, 1.35)
    b = perfect_jelly_lamp_mm(broad, (50.0, 50.0), 300.0, 60.0, 1.35)
    assert 0.0 < a < b
    # the lines keep correlation 0.9 until the lamp's blur is about their own width (1.2 mm)
    assert 0.6 < lamp_blur_mm(a, 300.0, 60.0, 1.35) < 2.4
    assert perfect_jelly_lamp_mm(thin, (50.0, 50.0), 300.0, 90.0, 1.35) < a


def test_the_largest_lamp_tried_is_said_to_be_a_bound():
    sizes = [{"diameter_mm": d, "correlation": 0.95} for d in (0.0, 3.0, 5.0, 10.0, 20.0)]
    g = lamp_guidance(300.0, 52.0, 1.35, 0.0, {"largest_lamp_mm": 20.0, "smallest_lamp_mm": 0.0,
                                              "lamp_sizes": sizes})
    assert "Any lamp up to 20 mm or more across keeps correlation 0.9" in " ".join(g["lines"])
    g = lamp_guidance(300.0, 52.0, 1.35, 10.0, {"largest_lamp_mm": 20.0,
                                               "smallest_lamp_mm": 7.1, "lamp_sizes": sizes})
    assert "7.1 to 20 mm or more across" in " ".join(g["lines"])
