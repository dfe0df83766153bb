"""Geometry of the exported jelly and its mold: closed, printable, the designed surface."""

from __future__ import annotations

import manifold3d
import numpy as np
import pytest
import trimesh

from worker.engine.fabrication.mold import (
    MOLD_LAYER_MM,
    _mold_boolean,
    build_mold,
    cavity_volume_mm3,
    check_fits_bed,
    mold_size_mm,
)
from worker.engine.fabrication.recipe import recipe, recipe_markdown
from worker.engine.geometry.mesh import build_jelly_mesh, mesh_report, write_stl
from worker.engine.geometry.shapes import SHAPES, Shape

RES = 40  # small top meshes keep the whole file well under the time budget
WALL = 4.0


def bumps(shape: Shape, res: int = 64, seed: int = 0, offset: float = 0.0) -> np.ndarray:
    """A smooth random heightmap: a few Gaussian bumps of +-5 mm, plus ``offset`` mm."""
    rng = np.random.default_rng(seed)
    ny, nx = shape.grid_shape(res)
    x, y = shape.grid_xy(ny, nx)
    hx, hy = shape.half_extents
    h = np.full((ny, nx), offset)
    for _ in range(4):
        cx, cy = rng.uniform(-0.5, 0.5) * hx, rng.uniform(-0.5, 0.5) * hy
        s = rng.uniform(0.15, 0.3) * min(hx, hy)
        h += rng.uniform(-5.0, 5.0) * np.exp(-((x - cx) ** 2 + (y - cy) ** 2) / (2 * s * s))
    return np.clip(h, -5.0 + offset, 5.0 + offset)


def flat(shape: Shape) -> np.ndarray:
    return np.zeros(shape.grid_shape(64))


def vertical_hits(mesh: trimesh.Trimesh, px: float, py: float) -> np.ndarray:
    """z of every crossing of the vertical line through (px, py) with the mesh, descending."""
    tri = mesh.triangles
    a, b, c = tri[:, 0], tri[:, 1], tri[:, 2]
    det = (b[:, 0] - a[:, 0]) * (c[:, 1] - a[:, 1]) - (c[:, 0] - a[:, 0]) * (b[:, 1] - a[:, 1])
    ok = np.abs(det) > 1e-12
    u = ((px - a[:, 0]) * (c[:, 1] - a[:, 1]) - (c[:, 0] - a[:, 0]) * (py - a[:, 1]))
    v = ((b[:, 0] - a[:, 0]) * (py - a[:, 1]) - (px - a[:, 0]) * (b[:, 1] - a[:, 1]))
    u, v = np.where(ok, u / np.where(ok, det, 1), -1), np.where(ok, v / np.where(ok, det, 1), -1)
    inside = ok & (u >= 0) & (v >= 0) & (u + v <= 1)
    z = a[inside, 2] + u[inside] * (b[inside, 2] - a[inside, 2]) + v[inside] * (
        c[inside, 2] - a[inside, 2])
    return np.sort(z)[::-1]


# --- the jelly -------------------------------------------------------------------------------
@pytest.mark.parametrize("kind", SHAPES)
def test_flat_jelly_is_the_closed_shape(kind: str) -> None:
    shape = Shape.make(kind)
    mesh = build_jelly_mesh(shape, flat(shape), RES)
    rep = mesh_report(mesh)
    assert rep["watertight"], "every edge must be shared by exactly two faces to print"
    assert rep["is_volume"], "consistent outward winding and a positive volume"
    assert rep["bodies"] == 1, "the jelly is one piece"
    assert mesh.bounds[0, 2] == 0.0, "the flat base must lie exactly on z = 0"
    base = mesh.vertices[:, 2] == 0.0
    assert base.sum() >= 3
    lo, hi = mesh.bounds
    assert np.allclose(lo[:2], -hi[:2], atol=1e-9), "the footprint must be centred at x = y = 0"
    assert np.allclose(hi[:2], shape.half_extents, atol=1e-9), "the footprint is the shape's"
    assert mesh.volume == pytest.approx(shape.volume_mm3(), rel=0.01), \
        "a flat heightmap gives the undisplaced shape's volume"
    assert rep["triangles"] < 2.6 * RES**2 + 40 * RES, "about 2 mesh_res^2 top triangles"
    assert np.all(mesh.area_faces > 1e-6), "no degenerate triangles"


def _top_faces_unfolded(shape: Shape, mesh: trimesh.Trimesh) -> np.ndarray:
    """Per top face, the dot of its normal with the direction the top is a graph over.

    Flat tops are height fields (graph over the xy plane), a hemisphere's top a radial graph
    about the origin and a half cylinder's about the x axis: with every face positive the
    displaced top is an embedded graph, so it cannot fold over or cut through itself.
    """
    cen = mesh.triangles_center
    nrm = mesh.face_normals
    hx, _ = shape.half_extents
    if shape.flat_top:
        top = (cen[:, 2] > 1e-6) & (shape.boundary_distance(cen[:, 0], cen[:, 1]) > 1e-6)
        return nrm[top, 2]
    if shape.kind == "hemisphere":
        top = cen[:, 2] > 1e-6
        d = cen[top] / np.linalg.norm(cen[top], axis=1, keepdims=True)
        return np.einsum("ij,ij->i", nrm[top], d)
    top = (cen[:, 2] > 1e-6) & (np.abs(cen[:, 0]) < hx - 1e-6)
    d = cen[top].copy()
    d[:, 0] = 0.0
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    return np.einsum("ij,ij->i", nrm[top], d)


@pytest.mark.parametrize("kind", SHAPES)
def test_bumpy_jelly_is_one_closed_embedded_solid(kind: str) -> None:
    shape = Shape.make(kind)
    mesh = build_jelly_mesh(shape, bumps(shape, seed=SHAPES.index(kind)), RES)
    assert mesh.is_watertight and mesh.is_volume, "displacement must not open or flip the mesh"
    assert mesh.body_count == 1
    assert mesh.bounds[0, 2] == 0.0, "the base stays on z = 0"
    m = manifold3d.Manifold(manifold3d.Mesh(
        vert_properties=np.asarray(mesh.vertices, np.float32),
        tri_verts=np.asarray(mesh.faces, np.uint32)))
    assert m.status() == manifold3d.Error.NoError, "manifold3d must accept it as a solid"
    assert m.volume() == pytest.approx(mesh.volume, rel=1e-4), "the same solid in manifold3d"
    dots = _top_faces_unfolded(shape, mesh)
    assert len(dots) > RES and np.all(dots > 0), "the top surface must not fold over itself"
    assert not np.isclose(mesh.volume, shape.volume_mm3(), rtol=1e-4), "the bumps are there"


@pytest.mark.parametrize("kind", SHAPES)
def test_displacement_vanishes_at_the_rim(kind: str) -> None:
    shape = Shape.make(kind)
    plain = build_jelly_mesh(shape, flat(shape), RES)
    # +3 mm everywhere, so the heights are far from zero at the rim too
    bumpy = build_jelly_mesh(shape, bumps(shape, offset=3.0), RES)
    assert plain.faces.shape == bumpy.faces.shape and np.array_equal(plain.faces, bumpy.faces)
    v0, v1 = plain.vertices, bumpy.vertices
    on_rim = np.abs(shape.boundary_distance(v0[:, 0], v0[:, 1])) < 1e-9
    z0 = shape.top(v0[:, 0], v0[:, 1])[0]
    top_rim = on_rim & (np.abs(v0[:, 2] - z0) < 1e-9)
    assert top_rim.sum() >= 4 * 6, "the top has a rim"
    assert np.array_equal(v1[top_rim], v0[top_rim]), "rim vertices lie on the undisplaced boundary"
    assert np.array_equal(v1[on_rim | (v0[:, 2] == 0)], v0[on_rim | (v0[:, 2] == 0)]), \
        "sides and base stay as the shape has them"
    moved = np.linalg.norm(v1 - v0, axis=1)
    assert moved.max() > 2.0, "the interior is displaced"


def test_bad_heightmaps_raise() -> None:
    shape = Shape.make("hemisphere")
    h = flat(shape)
    h[5, 7] = np.nan
    with pytest.raises(ValueError, match="NaN"):
        build_jelly_mesh(shape, h, RES)
    with pytest.raises(ValueError, match="2 mm"):
        build_jelly_mesh(shape, np.full_like(h, -51.0), RES)
    cube = Shape.make("cube")
    with pytest.raises(ValueError, match="2 mm"):
        build_jelly_mesh(cube, np.full((8, 8), -66.0), RES)


def test_stl_round_trip(tmp_path) -> None:
    shape = Shape.make("half_cylinder")
    mesh = build_jelly_mesh(shape, bumps(shape), RES)
    path = write_stl(mesh, tmp_path / "out" / "jelly.stl")
    assert path.exists() and not list(path.parent.glob("*.tmp")), "written by rename"
    with open(path, "rb") as f:
        head = f.read(84)
    assert int.from_bytes(head[80:84], "little") == len(mesh.faces), "binary STL"
    back = trimesh.load(path)
    assert back.is_watertight and back.is_volume, "STL (float32, unshared) reloads closed"
    assert back.volume == pytest.approx(mesh.volume, rel=1e-5)


# --- the mold --------------------------------------------------------------------------------
@pytest.fixture(scope="module", params=["hemisphere", "cube"])
def jelly_and_mold(request):
    shape = Shape.make(request.param)
    jelly = build_jelly_mesh(shape, bumps(shape, seed=7), RES)
    return shape, jelly, build_mold(jelly, wall_mm=WALL)


def test_mold_is_one_closed_solid_with_the_jelly_volume(jelly_and_mold) -> None:
    _, jelly, mold = jelly_and_mold
    rep = mesh_report(mold)
    assert rep["watertight"] and rep["is_volume"] and rep["bodies"] == 1, "printable: one body"
    assert cavity_volume_mm3(mold) == pytest.approx(jelly.volume, rel=0.005), \
        "the cavity holds exactly one jelly"


def test_mold_walls_floor_and_top_face(jelly_and_mold) -> None:
    shape, jelly, mold = jelly_and_mold
    jlo, jhi = jelly.bounds
    mlo, mhi = mold.bounds
    tol = 1e-4  # manifold3d works in float32
    assert mlo[2] == pytest.approx(0.0, abs=tol), "the mold stands on z = 0"
    assert np.allclose(mlo[:2], -mhi[:2], atol=tol), "centred at x = y = 0"
    assert np.all(mold.extents[:2] >= jelly.extents[:2] + 2 * WALL - tol), "side walls >= wall"
    height = jhi[2] - jlo[2]
    assert height + WALL - tol <= mhi[2] < height + WALL + MOLD_LAYER_MM, \
        "floor: at least the wall below the deepest point, plus under one layer of rounding"
    for layer in (0.2, 0.1, 0.05, 0.025):  # every profile's layers: planes at jelly z = k L
        n = mhi[2] / layer
        assert n == pytest.approx(round(n), abs=1e-4), f"a whole number of {layer} mm layers"
    # the opening in the top face is exactly the jelly's footprint (turned over in y)
    top = mold.vertices[np.abs(mold.vertices[:, 2] - mhi[2]) < tol]
    corner = np.all(np.isclose(np.abs(top[:, :2]), mhi[:2], atol=tol), axis=1)
    opening = top[~corner]
    assert len(opening) >= 4 and corner.sum() == 4
    assert np.allclose(shape.boundary_distance(opening[:, 0], -opening[:, 1]), 0.0, atol=1e-3)


def test_mold_cavity_is_open_from_above(jelly_and_mold) -> None:
    _, jelly, mold = jelly_and_mold
    px, py = 0.0123, 0.0171  # off any vertex or edge
    top_of_jelly = vertical_hits(jelly, px, -py)[0]  # the mold turns y over
    hits = vertical_hits(mold, px, py)
    assert len(hits) == 2, "down the centre: the cavity floor, then the block's bottom"
    floor = mold.bounds[1, 2] - top_of_jelly
    assert hits[0] == pytest.approx(floor, abs=1e-3), \
        "nothing between the open top and the floor: the caustic surface is the floor"
    assert hits[0] >= WALL - 1e-3 and hits[1] == pytest.approx(0.0, abs=1e-4)


def test_mold_without_boolean_is_the_boolean_mold(jelly_and_mold) -> None:
    """The direct construction is the manifold3d boolean block - jelly, surface for surface."""
    _, jelly, mold = jelly_and_mold
    v, f = np.asarray(jelly.vertices), np.asarray(jelly.faces)
    ref = _mold_boolean(v, f, float(v[:, 2].min()), mold_size_mm(jelly, WALL))
    assert mold.volume == pytest.approx(ref.volume, rel=1e-6)
    assert np.allclose(mold.bounds, ref.bounds, atol=1e-4)
    for px, py in ((0.0123, 0.0171), (11.3, -7.9), (-20.1, 15.2)):
        assert np.allclose(vertical_hits(mold, px, py), vertical_hits(ref, px, py), atol=1e-3)


def test_mold_layer_height_none_is_exact(jelly_and_mold) -> None:
    _, jelly, _ = jelly_and_mold
    mold = build_mold(jelly, wall_mm=WALL, layer_mm=None)
    assert mold.bounds[1, 2] == pytest.approx(jelly.extents[2] + WALL, abs=1e-9)
    with pytest.raises(ValueError, match="layer_mm"):
        build_mold(jelly, layer_mm=-0.1)


def test_mold_too_large_for_the_bed_raises() -> None:
    jelly = build_jelly_mesh(Shape.make("hemisphere", (200.0,)), np.zeros((16, 16)), 16)
    with pytest.raises(ValueError, match=r"bed of 220 x 220 x 250 mm.*smaller jelly"):
        build_mold(jelly, wall_mm=12.0)  # 224 mm across
    with pytest.raises(ValueError, match="bed"):
        build_mold(jelly, bed_mm=(180.0, 180.0, 180.0))
    check_fits_bed((200.0, 100.0, 100.0), (120.0, 220.0, 250.0))  # fits turned by 90 degrees
    with pytest.raises(ValueError, match="at least 3 mm"):
        build_mold(jelly, wall_mm=2.0)


# --- the recipe ------------------------------------------------------------------------------
def test_recipe_scales_the_posters_batch() -> None:
    r = recipe(300.0)
    assert (r["agar_g"], r["sugar_g"], r["water_ml"]) == (12.0, 45.0, 300.0), "the poster's batch"
    r2 = recipe(600.0)
    assert (r2["agar_g"], r2["sugar_g"], r2["water_ml"]) == (24.0, 90.0, 600.0), "linear"
    for v in (57.0, 123.4, 294.5, 911.0):
        r = recipe(v)
        assert r["agar_g"] == pytest.approx(0.04 * v, abs=0.05 + 1e-9)
        assert r["sugar_g"] == pytest.approx(0.15 * v, abs=0.5 + 1e-9)
        assert r["water_ml"] == pytest.approx(v, abs=2.5 + 1e-9)
        assert round(r["agar_g"] * 10, 6) % 1 == 0 and r["water_ml"] % 5 == 0
    for bad in (0.0, -5.0, float("nan"), float("inf")):
        with pytest.raises(ValueError):
            recipe(bad)


def test_recipe_markdown_has_the_steps() -> None:
    text = recipe_markdown(recipe(294.5)).lower()
    for needle in ("11.8 g agar", "44 g", "295 ml", "level", "brim", "set", "demould",
                   "plate", "30 cm", "lamp", "caustic"):
        assert needle in text, needle
