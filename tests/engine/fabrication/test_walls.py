"""The mold's wall thickness and the top's repair (worker/engine/fabrication/walls.py)."""

from __future__ import annotations

import numpy as np
import pytest
import trimesh

from worker.engine.fabrication.walls import SHALLOW_MM, close_open, printable_top, wall_thickness
from worker.engine.geometry.shapes import Shape


def _block_with_fin(fin_mm: float) -> trimesh.Trimesh:
    """A 40 x 40 x 10 mm block with a fin ``fin_mm`` thick, 8 mm tall and 30 mm long on
    its top (a mold whose cavity's narrow valley left a blade of material)."""
    block = trimesh.creation.box((40.0, 40.0, 10.0))
    if fin_mm <= 0:
        return block
    fin = trimesh.creation.box((fin_mm, 30.0, 8.0 + 1.0))
    fin.apply_translation((0.0, 0.0, 5.0 + 4.0 - 0.5))
    return block.union(fin, engine="manifold")


def test_the_measure_finds_a_fin_and_passes_a_clean_mold():
    """A 0.4 mm fin (the issue's 0.2-0.5 mm) is found: rays across it read its thickness;
    the same block without it has no wall under 2 mm at the 1st percentile, and its walls
    read the block's own sizes."""
    clean = wall_thickness(*(lambda m: (m.vertices, m.faces))(_block_with_fin(0.0)), 2.0)
    assert clean.thin_count == 0 and clean.p1_mm >= 9.99
    assert clean.median_mm == pytest.approx(10.0, abs=1e-3)  # the top and bottom: 2/3 of it
    fin = _block_with_fin(0.4)
    walls = wall_thickness(fin.vertices, fin.faces, 2.0)
    # the fin's two sides are 2 x 30 x 8 mm of the surface: about 6 % of it
    share = 2 * 30.0 * 8.0 / fin.area
    assert walls.thin_fraction == pytest.approx(share, rel=0.15)
    assert walls.p1_mm == pytest.approx(0.4, abs=0.01)
    assert walls.min_mm == pytest.approx(0.4, abs=0.01)


def test_the_measure_refuses_a_mesh_with_no_area():
    with pytest.raises(ValueError, match="no surface"):
        wall_thickness(np.zeros((3, 3)), np.array([[0, 1, 2]]), 2.0)


def _grid(n: int = 201, size_mm: float = 40.0):
    y, x = np.mgrid[0:n, 0:n] * (size_mm / (n - 1)) - size_mm / 2
    return x, y, (size_mm / (n - 1), size_mm / (n - 1))


def test_the_repair_fills_a_narrow_valley_and_keeps_a_smooth_top():
    """A V groove 1 mm wide and 1 mm deep (the mold would have a fin in it) is filled by a
    2 mm disk up to its rims, but for its shallow edges (under SHALLOW_MM, a layer or two:
    no fin); a smooth top (bumps 10 mm wide) and a
    slope are left as they are, to a micrometre."""
    x, y, d = _grid()
    smooth = 1.5 * np.exp(-((x - 5) ** 2 + y ** 2) / (2 * 6.0 ** 2)) + 0.3 * x / 20.0
    assert np.abs(close_open(smooth, d, 2.0) - smooth).max() < 1e-3
    groove = smooth - np.clip(1.0 - np.abs(x + 8.0) / 0.5, 0.0, None)  # 1 mm wide at the top
    fixed = close_open(groove, d, 2.0)
    band = np.abs(x + 8.0) < 0.5
    assert (groove - smooth)[band].min() < -0.9  # the groove is there
    assert np.abs(fixed - smooth)[band].max() <= SHALLOW_MM + 0.01  # filled to its rims
    ridge = smooth + np.clip(1.0 - np.abs(x - 12.0) / 0.5, 0.0, None)  # a rib 1 mm wide
    assert np.abs(close_open(ridge, d, 2.0) - smooth).max() <= SHALLOW_MM + 0.01  # cut off
    # a groove as wide as the disk is no fin: most of its depth stays
    wide = smooth - np.clip(1.0 - np.abs(x + 8.0) / 3.0, 0.0, None)
    assert (close_open(wide, d, 2.0) - smooth)[np.abs(x + 8.0) < 0.2].min() < -0.8


def test_printable_top_mends_the_heightmap_where_the_mesh_is_built():
    """On a cube's heightmap (0.3 mm a cell) the groove is filled in the heights
    themselves; the smooth
    heightmap and a printer with no minimum come back unchanged."""
    shape = Shape.make("cube")
    n = 201
    xs = np.linspace(-shape.width_mm / 2, shape.width_mm / 2, n)
    x = np.broadcast_to(xs, (n, n))
    smooth = 0.5 * np.cos(x / 15.0)
    groove = smooth - np.clip(1.0 - np.abs(x) / 0.5, 0.0, None)
    r = printable_top(shape, groove, 2.0)
    gx, gy = shape.grid_xy(n, n)
    inner = shape.fade(gx, gy) == 1.0  # the rim's band keeps the shape's own top
    assert np.abs(r.heightmap - smooth)[inner].max() <= SHALLOW_MM + 0.01
    assert r.changed_mm > 0.75
    kept = printable_top(shape, smooth, 2.0)
    assert kept.changed_mm < 5e-3 and np.abs(kept.heightmap - smooth).max() < 0.01
    assert np.array_equal(printable_top(shape, groove, 0.0).heightmap, groove)
