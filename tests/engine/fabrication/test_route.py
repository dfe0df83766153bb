"""The route's print files: closed solids in print orientation, the master is the jelly, whole
layers, the silicone clearance, and Debian's PrusaSlicer slices every file headless."""

from __future__ import annotations

import shutil
import subprocess
import time
from pathlib import Path

import numpy as np
import pytest
import trimesh

from worker.engine.fabrication.mold import BED_MM, build_mold
from worker.engine.fabrication.printers import PRINTERS, get_printer
from worker.engine.fabrication.route import (
    SILICONE_CLEARANCE_MM,
    layer_count,
    master_mesh,
    pour_box_mesh,
    pour_box_size_mm,
    prusaslicer_ini,
    write_print_files,
)
from worker.engine.geometry.mesh import build_jelly_mesh, write_stl
from worker.engine.geometry.shapes import SHAPES, Shape

RES = 48
SLICE_TIMEOUT_S = 120  # per file; a 30 mm jelly's files slice in 1-4 s on 2 cores


def bumpy(shape: Shape, seed: int = 3) -> np.ndarray:
    rng = np.random.default_rng(seed)
    ny, nx = shape.grid_shape(32)
    x, y = shape.grid_xy(ny, nx)
    hx, hy = shape.half_extents
    h = np.zeros((ny, nx))
    for _ in range(3):
        cx, cy = rng.uniform(-0.4, 0.4) * hx, rng.uniform(-0.4, 0.4) * hy
        s = 0.25 * min(hx, hy)
        h += rng.uniform(-2.0, 2.0) * np.exp(-((x - cx) ** 2 + (y - cy) ** 2) / (2 * s * s))
    return h


def jelly_of(kind: str, size: tuple[float, ...] | None = None) -> tuple[Shape, trimesh.Trimesh]:
    shape = Shape.make(kind, size)
    return shape, build_jelly_mesh(shape, bumpy(shape), RES)


def check_print_file(path: Path) -> trimesh.Trimesh:
    """The file as a slicer reads it: one closed solid on the bed, inside the bed."""
    mesh = trimesh.load(path, force="mesh")
    assert mesh.is_watertight and mesh.is_volume, f"{path.name}: a closed solid"
    assert mesh.body_count == 1, f"{path.name}: one piece"
    lo, hi = mesh.bounds
    assert lo[2] == pytest.approx(0.0, abs=1e-5), f"{path.name} lies on the bed (z = 0)"
    assert np.allclose(lo[:2], -hi[:2], atol=1e-3), f"{path.name} is centred on x = y = 0"
    bx, by, bz = BED_MM
    assert hi[2] <= bz and ((mesh.extents[0] <= bx and mesh.extents[1] <= by)
                            or (mesh.extents[0] <= by and mesh.extents[1] <= bx))
    return mesh


def vertical_crossings(mesh: trimesh.Trimesh, px: float, py: float) -> np.ndarray:
    """z of every crossing of the vertical line through (px, py) with the mesh, descending."""
    tri = mesh.triangles
    a, b, c = tri[:, 0], tri[:, 1], tri[:, 2]
    det = (b[:, 0] - a[:, 0]) * (c[:, 1] - a[:, 1]) - (c[:, 0] - a[:, 0]) * (b[:, 1] - a[:, 1])
    ok = np.abs(det) > 1e-12
    d = np.where(ok, det, 1.0)
    u = ((px - a[:, 0]) * (c[:, 1] - a[:, 1]) - (c[:, 0] - a[:, 0]) * (py - a[:, 1])) / d
    v = ((b[:, 0] - a[:, 0]) * (py - a[:, 1]) - (px - a[:, 0]) * (b[:, 1] - a[:, 1])) / d
    inside = ok & (u >= 0) & (v >= 0) & (u + v <= 1)
    z = a[inside, 2] + u[inside] * (b[inside, 2] - a[inside, 2]) + v[inside] * (
        c[inside, 2] - a[inside, 2])
    return np.sort(z)[::-1]


# --- the master ------------------------------------------------------------------------------
@pytest.mark.parametrize("kind", SHAPES)
@pytest.mark.parametrize("printer", ["fdm-0.1", "fdm-0.2", "resin-0.05"])
def test_master_is_the_jelly_turned_onto_its_build_axis(kind: str, printer: str) -> None:
    shape, jelly = jelly_of(kind)
    prof = get_printer(printer)
    master, info = master_mesh(jelly, shape, prof)
    if "parts" in info:  # the standing hemisphere: see the split test
        assert kind == "hemisphere" and prof.standing
        return
    rot = np.asarray(info["rotation"])
    t = np.asarray(info["translation_mm"])
    assert np.allclose(rot @ rot.T, np.eye(3)) and np.linalg.det(rot) == pytest.approx(1.0), \
        "a rotation, never a mirror (a mirrored jelly throws a mirrored picture)"
    n = len(jelly.vertices)
    back = (np.asarray(master.vertices[:n]) - t) @ rot  # R^T (p - t)
    assert np.allclose(back, jelly.vertices, atol=1e-9), "rotating back gives the jelly"
    axis = prof.layer_axis(shape)
    assert info["build_axis"] == axis
    k = "xyz".index(axis)
    # the build axis is print z, and the face the profile names lies on the bed
    assert np.allclose(master.vertices[:n, 2], jelly.vertices[:, k] - prof.layer_origin_mm(shape))
    assert master.is_watertight and master.is_volume
    pad = info["end_pad_mm"]
    assert master.volume == pytest.approx(jelly.volume, rel=1e-9, abs=1e-6) or pad > 0
    L = prof.layer_mm
    if axis == "x":  # standing: a whole number of layers
        assert master.bounds[1, 2] / L == pytest.approx(info["layers"], abs=1e-6)
    else:
        assert info["layers"] == layer_count(master.bounds[1, 2], L)


@pytest.mark.parametrize("printer", ["fdm-0.1", "fdm-0.2"])
def test_standing_hemisphere_master_is_two_halves_lying_on_their_cut(printer: str) -> None:
    """The hemisphere has no flat face to stand on but its base, so a standing profile prints
    it in two halves cut at x = 0, each on its cut face: together they are the jelly, each
    rotated (never mirrored) so that jelly +-x is print z, and the layers run from the cut,
    where the print block puts their boundaries (x = k L)."""
    shape, jelly = jelly_of("hemisphere")
    prof = get_printer(printer)
    assert prof.layer_axis(shape) == "x" and prof.layer_origin_mm(shape) == 0.0
    master, info = master_mesh(jelly, shape, prof)
    assert master.is_watertight and master.is_volume
    assert master.volume == pytest.approx(jelly.volume, rel=1e-6)
    assert master.bounds[0, 2] == 0.0
    bodies = master.split(only_watertight=True)
    assert len(bodies) == 2 and len(info["parts"]) == 2
    for part in info["parts"]:
        rot, t = np.asarray(part["rotation"]), np.asarray(part["translation_mm"])
        assert np.allclose(rot @ rot.T, np.eye(3)) and np.linalg.det(rot) == pytest.approx(1.0)
        sign = 1.0 if part["side"] == "x >= 0" else -1.0
        assert np.allclose(rot[2], [sign, 0.0, 0.0]), "print z is jelly +-x: layers x = k L"
        # the body that rotates back into this half of the jelly
        backs = [(np.asarray(b.vertices) - t) @ rot for b in bodies]
        back = [b for b in backs if np.all(sign * b[:, 0] >= -1e-4) and b[:, 2].min() > -1e-4]
        assert len(back) == 1, "one body is this half of the jelly"
        back = back[0]
        assert np.abs(back[:, 0]).min() < 1e-4, "its cut face is the plane x = 0"
        assert back[:, 2].min() == pytest.approx(0.0, abs=1e-4), "the jelly's base"
        assert np.abs(back[:, 0]).max() == pytest.approx(shape.width_mm / 2, abs=0.2)
    assert sum(p["volume_ml"] for p in info["parts"]) == pytest.approx(jelly.volume / 1000.0,
                                                                        rel=1e-6)
    assert info["layers"] == layer_count(shape.width_mm / 2, prof.layer_mm)


def test_master_pads_its_end_to_whole_layers_and_keeps_the_origin() -> None:
    shape, jelly = jelly_of("cube", (30.05,))  # 300.5 layers of 0.1 mm
    prof = get_printer("fdm-0.1")
    master, info = master_mesh(jelly, shape, prof)
    assert info["layers"] == 301 and info["end_pad_mm"] == pytest.approx(0.05, abs=1e-9)
    assert master.bounds[1, 2] == pytest.approx(30.1, abs=1e-9), "whole layers"
    assert master.bounds[0, 2] == 0.0, "it still stands on x = -w/2: the origin is kept"
    assert master.is_watertight and master.is_volume
    # the pad is the end face pushed out: the +x end face's area times the pad
    end_area = shape.depth_mm * shape.height_mm
    assert master.volume - jelly.volume == pytest.approx(end_area * 0.05, rel=1e-3)
    assert np.allclose(master.vertices[:len(jelly.vertices), 2],
                       jelly.vertices[:, 0] + shape.width_mm / 2), "the jelly itself unmoved"


def test_ideal_and_bad_inputs(tmp_path: Path) -> None:
    shape, jelly = jelly_of("cube", (30.0,))
    res = write_print_files(jelly, shape, get_printer("ideal"), tmp_path)
    assert res["printer"] == "fdm-0.1" and res["designed_for"] == "ideal", \
        "an ideal design is printed with the default profile"
    assert "layer_height = 0.1\n" in (tmp_path / "prusaslicer.ini").read_text()
    with pytest.raises(ValueError, match="no layers"):
        master_mesh(jelly, shape, get_printer("ideal"))
    with pytest.raises(ValueError, match="material"):
        write_print_files(jelly, shape, get_printer("fdm-0.1"), "/nonexistent", material="ABS")
    moved = jelly.copy()
    moved.apply_translation((1.0, 0.0, 0.0))
    with pytest.raises(ValueError, match="face"):
        master_mesh(moved, shape, get_printer("fdm-0.1"))


# --- the pour box ----------------------------------------------------------------------------
@pytest.mark.parametrize("kind", SHAPES)
def test_pour_box_leaves_the_silicone_clearance(kind: str) -> None:
    shape, jelly = jelly_of(kind)
    box, info = pour_box_mesh(jelly, shape)
    c = SILICONE_CLEARANCE_MM
    assert box.is_watertight and box.is_volume and box.body_count == 1
    top_z = float(jelly.vertices[:, 2].max())
    assert np.allclose(box.extents, pour_box_size_mm(shape, top_z), atol=1e-4), "size known early"
    floor = info["floor_mm"]
    top = float(jelly.vertices[:, 2].max())
    assert info["fill_line_mm"] == pytest.approx(floor + top + c), "c above the master's top"
    assert box.bounds[1, 2] > info["fill_line_mm"], "the wall rises above the fill line"
    # the box's walls at mid height, sampled along every cut segment: the inner wall is at
    # least c from the master's outline (the master stands centred on the floor)
    z = floor + 0.5 * top
    seg = trimesh.intersections.mesh_plane(box, [0.0, 0.0, 1.0], [0.0, 0.0, z])
    t = np.linspace(0.0, 1.0, 11)[None, :, None]
    pts = (seg[:, :1, :2] * (1 - t) + seg[:, 1:, :2] * t).reshape(-1, 2)
    hx, hy = shape.half_extents
    if shape.kind == "hemisphere":
        gap = np.hypot(pts[:, 0], pts[:, 1]) - hx
    else:
        gap = np.hypot(np.maximum(np.abs(pts[:, 0]) - hx, 0), np.maximum(np.abs(pts[:, 1]) - hy, 0))
    assert len(pts) > 0 and gap.min() >= c - 1e-6, "silicone clearance on every side"
    assert gap.min() == pytest.approx(c, abs=0.05), "and no more than needed at the flats"
    # nothing inside from the fill line down to the floor, along the axis
    hits = vertical_crossings(box, 0.0123, 0.0171)
    assert hits[0] == pytest.approx(floor, abs=1e-6) and len(hits) == 2
    # silicone: the inside up to the fill line less the master
    assert info["silicone_ml"] > 0
    assert info["silicone_ml"] < (box.extents[0] * box.extents[1] * info["fill_line_mm"]
                                  - jelly.volume) / 1000.0


# --- the files and the slicer ----------------------------------------------------------------
def slice_with(ini: Path, stl: Path, out: Path, sla: bool = False) -> float:
    """Slice ``stl`` headless with ``ini``; return the seconds it took."""
    exe = shutil.which("prusa-slicer")
    if exe is None:
        pytest.skip("Debian's prusa-slicer is not installed (scripts/setup.sh --test)")
    cmd = [exe, "--loglevel", "1", "--export-sla" if sla else "--export-gcode",
           "--load", str(ini)]
    if sla:  # a coarse display: the test checks the config slices, not the raster
        cmd += ["--display-pixels-x", "384", "--display-pixels-y", "240"]
    cmd += ["--output", str(out), str(stl)]
    t = time.perf_counter()
    run = subprocess.run(cmd, capture_output=True, text=True, timeout=SLICE_TIMEOUT_S)
    seconds = time.perf_counter() - t
    assert run.returncode == 0, f"{stl.name}: {run.stderr[-2000:]}"
    assert out.exists() and out.stat().st_size > 1000, f"{out.name} is empty"
    return seconds


def test_print_files_slice_in_prusaslicer(tmp_path: Path) -> None:
    """fdm-0.1: master, pour box and the rigid mold slice; the layers are the profile's."""
    shape, jelly = jelly_of("cube", (30.0,))
    prof = get_printer("fdm-0.1")
    res = write_print_files(jelly, shape, prof, tmp_path)
    write_stl(build_mold(jelly), tmp_path / "mold.stl")
    ini = tmp_path / res["files"]["printer_config"]
    text = ini.read_text()
    assert "layer_height = 0.1\n" in text and "first_layer_height = 0.1\n" in text
    assert "support_material = 0" in text and "nozzle_diameter = 0.4" in text
    for name in (res["files"]["master"], res["files"]["pour_box"], "mold.stl"):
        check_print_file(tmp_path / name)
        gcode = tmp_path / (name[:-4] + ".gcode")
        slice_with(ini, tmp_path / name, gcode)
        z = [float(line[3:]) for line in gcode.read_text().splitlines()
             if line.startswith(";Z:")]
        steps = np.diff(z)
        assert z[0] == pytest.approx(0.1) and np.allclose(steps, 0.1, atol=1e-6), \
            "every layer 0.1 mm from the bed: the boundaries are at k * 0.1 mm"
        if name == res["files"]["master"]:
            assert len(z) == res["master"]["layers"] == 300, "a 30 mm master: 300 layers"
    assert res["master"]["build_axis"] == "x" and res["silicone"]["mix_g"] > 0


def test_split_hemisphere_master_slices_in_prusaslicer(tmp_path: Path) -> None:
    """fdm-0.1 on the hemisphere: the master's two halves, each lying on its cut face, slice
    as one plate, every layer 0.1 mm from the cut (the print block's planes x = k * 0.1)."""
    shape, jelly = jelly_of("hemisphere", (30.0,))
    res = write_print_files(jelly, shape, get_printer("fdm-0.1"), tmp_path)
    stl = tmp_path / res["files"]["master"]
    mesh = trimesh.load(stl, force="mesh")
    assert mesh.is_watertight and mesh.is_volume and mesh.body_count == 2
    assert mesh.bounds[0, 2] == 0.0 and mesh.bounds[1, 2] == pytest.approx(15.0, abs=0.05)
    assert any("Glue the master's two halves" in step for step in res["steps"])
    gcode = tmp_path / "master.gcode"
    slice_with(tmp_path / res["files"]["printer_config"], stl, gcode)
    z = [float(line[3:]) for line in gcode.read_text().splitlines() if line.startswith(";Z:")]
    assert z[0] == pytest.approx(0.1) and np.allclose(np.diff(z), 0.1, atol=1e-6)
    assert len(z) == res["master"]["layers"] == 150


def test_resin_files_slice_in_prusaslicer(tmp_path: Path) -> None:
    """resin-0.05: the SLA config slices the upright master; the pour box, printed on any
    FDM printer, slices with an FDM profile's config."""
    shape, jelly = jelly_of("hemisphere", (30.0,))
    res = write_print_files(jelly, shape, get_printer("resin-0.05"), tmp_path)
    ini = tmp_path / res["files"]["printer_config"]
    text = ini.read_text()
    assert "printer_technology = SLA" in text and "initial_layer_height = 0.05" in text
    check_print_file(tmp_path / res["files"]["master"])
    master, _ = master_mesh(jelly, shape, get_printer("resin-0.05"))
    assert np.allclose(master.vertices, jelly.vertices), "upright, as it is"
    slice_with(ini, tmp_path / res["files"]["master"], tmp_path / "master.sl1", sla=True)
    check_print_file(tmp_path / res["files"]["pour_box"])
    fdm = tmp_path / "fdm.ini"
    fdm.write_text(prusaslicer_ini(get_printer("fdm-0.2"), "PETG"))
    assert "temperature = 240" in fdm.read_text()
    slice_with(fdm, tmp_path / res["files"]["pour_box"], tmp_path / "box.gcode")


def test_every_profile_writes_a_config() -> None:
    for name, prof in PRINTERS.items():
        if prof.technology == "ideal":
            with pytest.raises(ValueError):
                prusaslicer_ini(prof)
            continue
        text = prusaslicer_ini(prof)
        assert f"layer_height = {prof.layer_mm:g}\n" in text, name
