"""No undercut: every vertical line through the footprint crosses the jelly's top exactly once,
so the jelly is a heightfield above its base and releases from a rigid mold (issue 8).

Displacing a steep curved top along its normal folds it over wherever the displacement changes
quickly (hemisphere designs did, in a band 31-46 mm from the axis); the displacement is now
vertical. Checked on the exported STL as a slicer reads it, for every shape, for a rough
heightmap at the displacement bound and for real hemisphere designs of a photograph and text.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import trimesh

from worker.engine.geometry.mesh import build_jelly_mesh, write_stl
from worker.engine.geometry.shapes import DEFAULT_SIZES_MM, Shape

ROOT = Path(__file__).resolve().parents[3]


def rough(shape: Shape, res: int = 48, amp_mm: float = 20.0, seed: int = 1) -> np.ndarray:
    """Noise a cell or two wide at the displacement bound: far faster change than designs
    have (which is where displacing along the normal folded)."""
    from scipy import ndimage

    rng = np.random.default_rng(seed)
    h = ndimage.gaussian_filter(rng.normal(size=shape.grid_shape(res)), 1.0)
    return np.clip(h * amp_mm / (2.5 * h.std()), -amp_mm, amp_mm)


def crossings(mesh: trimesh.Trimesh, px: np.ndarray, py: np.ndarray) -> np.ndarray:
    """Number of faces that each vertical line (px[i], py[i]) passes through (not counting the
    base, z = 0); lines are placed off the mesh's vertices so none passes through an edge."""
    tri = mesh.triangles
    up = mesh.face_normals[:, 2] > -0.5  # every face but the base
    tri = tri[up]
    a, b, c = tri[:, 0, :2], tri[:, 1, :2], tri[:, 2, :2]
    counts = np.zeros(px.size, int)
    lo, hi = np.minimum(np.minimum(a, b), c), np.maximum(np.maximum(a, b), c)
    for i, (x, y) in enumerate(zip(px, py)):
        cand = (lo[:, 0] <= x) & (x <= hi[:, 0]) & (lo[:, 1] <= y) & (y <= hi[:, 1])
        A, B, C = a[cand], b[cand], c[cand]
        det = (B[:, 0] - A[:, 0]) * (C[:, 1] - A[:, 1]) - (C[:, 0] - A[:, 0]) * (B[:, 1] - A[:, 1])
        ok = np.abs(det) > 1e-12
        d = np.where(ok, det, 1.0)
        u = ((x - A[:, 0]) * (C[:, 1] - A[:, 1]) - (C[:, 0] - A[:, 0]) * (y - A[:, 1])) / d
        v = ((B[:, 0] - A[:, 0]) * (y - A[:, 1]) - (x - A[:, 0]) * (B[:, 1] - A[:, 1])) / d
        counts[i] = int(np.count_nonzero(ok & (u > 0) & (v > 0) & (u + v < 1)))
    return counts


def assert_heightfield(mesh: trimesh.Trimesh, shape: Shape, n_lines: int = 600) -> None:
    # 1. no face of the top looks down: a fold shows as faces whose normal has n_z < 0
    nz = mesh.face_normals[:, 2]
    base = nz < -0.999
    assert np.all(nz[~base] > -1e-9), (
        f"{np.count_nonzero(nz[~base] <= -1e-9)} faces of the top face downwards: an undercut")
    # 2. the top's faces cover the footprint exactly once: their areas seen from above add up
    #    to the base's (a fold covers part of it three times)
    e1 = mesh.triangles[:, 1, :2] - mesh.triangles[:, 0, :2]
    e2 = mesh.triangles[:, 2, :2] - mesh.triangles[:, 0, :2]
    area_xy = 0.5 * np.abs(e1[:, 0] * e2[:, 1] - e1[:, 1] * e2[:, 0])
    assert area_xy[~base].sum() == pytest.approx(area_xy[base].sum(), rel=1e-6)
    # 3. vertical lines through the footprint cross the top once
    rng = np.random.default_rng(7)
    hx, hy = shape.half_extents
    px, py = rng.uniform(-hx, hx, 4 * n_lines), rng.uniform(-hy, hy, 4 * n_lines)
    keep = shape.boundary_distance(px, py) > 0.5
    px, py = px[keep][:n_lines], py[keep][:n_lines]
    hits = crossings(mesh, px, py)
    bad = np.flatnonzero(hits != 1)
    assert bad.size == 0, (
        f"{bad.size} of {px.size} vertical lines cross the top {sorted(set(hits[bad]))} times, "
        f"e.g. at x = {px[bad[0]]:.1f}, y = {py[bad[0]]:.1f} mm" if bad.size else "")


@pytest.mark.parametrize("kind", list(DEFAULT_SIZES_MM))
def test_rough_heightmap_at_the_bound_gives_no_undercut(kind: str, tmp_path: Path) -> None:
    shape = Shape.make(kind)
    h = rough(shape)
    if shape.kind == "hemisphere" or shape.kind == "half_cylinder":
        # the top must keep 3 mm above the base (the optimiser's bounds do this): only raise
        # the thin rim band
        from worker.engine.pipeline.optimize import height_bounds

        lo, hi = height_bounds(shape, h.shape, 20.0, min_thickness_mm=5.0)
        h = np.clip(h, lo, hi)
    write_stl(build_jelly_mesh(shape, h, 96), tmp_path / "jelly.stl")
    mesh = trimesh.load(tmp_path / "jelly.stl", force="mesh")
    assert_heightfield(mesh, shape)


@pytest.mark.slow
@pytest.mark.parametrize("picture", ["photo", "text"])
def test_hemisphere_designs_have_no_undercut(picture: str, tmp_path: Path) -> None:
    from worker.engine.design import design
    from worker.engine.images import load_target
    from worker.engine.params import DesignParams

    params = DesignParams.from_preset("draft", shape="hemisphere", mesh_res=160)
    target = load_target((ROOT / "examples" / f"{picture}.png").read_bytes())
    res = design(target, params, tmp_path)
    assert max(abs(v) for v in res["heightmap_range_mm"]) > 3.0, "a real relief, not a flat top"
    mesh = trimesh.load(tmp_path / "jelly.stl", force="mesh")
    assert_heightfield(mesh, Shape.make("hemisphere"))
