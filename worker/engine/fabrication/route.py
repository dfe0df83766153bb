"""The print files of the route: the positive master, its pour box and a PrusaSlicer config.

The route (see :mod:`worker.engine.fabrication.printers`): print the jelly's positive master,
level its optical top with the profile's finish, glue it base-down on the floor of the printed
pour box, cast food-grade platinum silicone over it, demould, turn the silicone over (its cavity
is the jelly) and pour hot agar, whose free surface forms the jelly's flat base.

Every file is in print orientation on the bed: millimetres, z up, lying in z >= 0 from
z = 0, centred at x = y = 0.

``master.stl``
    The jelly turned by a rotation (never a mirror) so that the profile's build axis is the
    print's z, standing on the face the profile names (``PrinterProfile.layer_axis`` and
    ``layer_origin_mm``), so the slicer's layer planes z = k L are the jelly's
    ``axis = origin + k L``, the planes the print model uses. Standing (axis x): print
    (x, y, z) = (zc - z_j, y_j, x_j - origin) with zc centring it, a rotation of -90 degrees
    about y. Upright (axis z): the jelly as it is.
    A standing master is made a whole number of layers long: when the jelly's length along
    x is not, its +x end face (the top of the print, a vertical side of the jelly, never the
    optical top) is pushed out by the remainder t < L. The slicer would print that last
    partial layer whole anyway (PrusaSlicer 2.5 prints a 10.05 mm block to z = 10.1 at
    0.1 mm layers), so the file is what gets printed, and the origin (the face it stands on)
    is untouched. An upright master's build-axis end is its dome's apex, which no pad may
    change; its layers still lie at z = k L from the bed (first layer = L), and the count
    reported is the slicer's (layers whose mid-plane is below the apex, the model's rule).
``pour_box.stl``
    An open-top box with a floor, its inside the jelly's footprint grown by the silicone
    clearance (an octagon round the hemisphere, a rectangle round the others: at least the
    clearance everywhere, straight walls that slice fast), as high as the master plus
    the clearance plus a freeboard. Four short grooves engraved in the floor, 1 mm outside
    the footprint on the x and y axes, show where to glue the master.
``prusaslicer.ini``
    A config that PrusaSlicer loads with ``--load``: FDM (the profile's layer height for the
    first layer too, so every boundary is at k L; no supports) for fdm profiles; SLA (the
    profile's layer and pixel size, no supports, no pad, no hollowing) for resin profiles,
    whose master goes on the resin printer while the pour box, which needs no precision,
    goes on any FDM printer at its usual settings.
"""

from __future__ import annotations

import math
import os
from pathlib import Path
from typing import Literal

import manifold3d
import numpy as np
import trimesh

from ..files import FILES, atomic_write
from ..geometry.mesh import closed_oriented, signed_volume_mm3, write_stl
from ..geometry.shapes import Shape
from .mold import BED_MM, check_fits_bed
from .printers import DEFAULT_PRINTER, PRINTERS, PrinterProfile, split_master

SILICONE_CLEARANCE_MM = 10.0  # silicone on every side of and above the master
BOX_WALL_MM = 2.4  # six 0.4 mm perimeters
BOX_FLOOR_MM = 2.0
BOX_FREEBOARD_MM = 5.0  # box wall above the silicone's fill line
MARK_DEPTH_MM = 0.6
# A widely sold food-safe platinum-cure silicone: Smooth-On Smooth-Sil 940 (Shore 40A), mixed
# 10 A : 1 B by weight, specific gravity 1.22 (Smooth-On technical bulletin); Smooth-On
# lists it among its silicones compliant with 21 CFR 177.2600 for repeated food contact.
SILICONE = {"product": "Smooth-On Smooth-Sil 940 (food-grade platinum-cure silicone, 40A)",
            "mix_ratio_by_weight": "10A:1B", "density_g_per_ml": 1.22, "waste_margin": 0.10}
# Where an SLA config's display is not the profile's: a 192 x 120 mm MSLA display (the common
# 8.9-inch 4K class); its pixel count follows the profile's pixel size.
SLA_DISPLAY_MM = (192.0, 120.0)
SLA_MAX_HEIGHT_MM = 200.0
Material = Literal["PLA", "PETG"]
_TEMPS = {  # nozzle, first-layer nozzle, bed, first-layer bed (C), fan min/max (%)
    "PLA": (210, 215, 60, 60, 100, 100),
    "PETG": (240, 240, 80, 80, 30, 50),
}


# --- the master ------------------------------------------------------------------------------
def _extrude_plane_faces(v: np.ndarray, f: np.ndarray, axis: int, depth: float
                         ) -> tuple[np.ndarray, np.ndarray]:
    """The solid with its faces on the plane ``axis = max`` pushed out by ``depth``.

    Those faces move onto copies of their vertices, and every edge of their outline gets a
    wall quad: the solid grows by the face region extruded along +axis. The original
    vertices keep their indices and positions.
    """
    c = v[:, axis]
    top = float(c.max())
    on = np.abs(c - top) <= 1e-9 * max(1.0, float(np.ptp(c)))
    sel = on[f].all(axis=1)
    if not sel.any():
        raise ValueError("the jelly has no flat face at its end to pad")
    fs = f[sel]
    ids = np.unique(fs)
    copy = np.full(len(v), -1, dtype=np.int64)
    copy[ids] = len(v) + np.arange(len(ids))
    moved = v[ids].copy()
    moved[:, axis] = top + depth
    edges = np.concatenate([fs[:, [0, 1]], fs[:, [1, 2]], fs[:, [2, 0]]])
    n = len(v)
    outline = edges[~np.isin(edges[:, 0] * n + edges[:, 1], edges[:, 1] * n + edges[:, 0])]
    a, b = outline[:, 0], outline[:, 1]
    walls = np.concatenate([np.stack([a, b, copy[b]], 1), np.stack([a, copy[b], copy[a]], 1)])
    return np.concatenate([v, moved]), np.concatenate([f[~sel], copy[fs], walls])


def layer_count(extent_mm: float, layer_mm: float) -> int:
    """Layers the slicer prints over ``extent_mm`` from the bed: those whose mid-plane lies
    below the top (PrusaSlicer's rule, and ``printers.layered_heights``')."""
    return max(1, math.ceil(extent_mm / layer_mm - 0.5 - 1e-9))


def master_mesh(jelly: trimesh.Trimesh, shape: Shape, profile: PrinterProfile
                ) -> tuple[trimesh.Trimesh, dict]:
    """The positive master in print orientation and how it lies: (mesh, info).

    ``info``: build axis and origin in jelly coordinates, ``rotation`` (3 x 3) and
    ``translation_mm`` with print = R @ jelly + t for the jelly's own vertices (the first
    ``len(jelly.vertices)`` of the master), layers, end pad, bounding box.
    """
    L = float(profile.layer_mm)
    if L <= 0:
        raise ValueError(f"printer {profile.name!r} has no layers to print; choose a real one")
    if split_master(shape, profile):
        return _split_master_mesh(jelly, shape, profile)
    v = np.asarray(jelly.vertices, dtype=float)
    f = np.asarray(jelly.faces, dtype=np.int64)
    axis = profile.layer_axis(shape)
    origin = float(profile.layer_origin_mm(shape))
    k = "xyz".index(axis)
    lo, hi = v.min(axis=0), v.max(axis=0)
    if abs(lo[k] - origin) > 1e-6 * max(1.0, abs(origin)):
        raise ValueError(f"the jelly's lowest {axis} is {lo[k]:.4f} mm, not the face "
                         f"{axis} = {origin:g} mm the profile stands it on")
    pad = 0.0
    if axis == "x":
        n_layers = math.ceil((hi[0] - origin) / L - 1e-6)
        pad = n_layers * L - (hi[0] - origin)
        if pad > 1e-6:
            v, f = _extrude_plane_faces(v, f, 0, pad)
        else:
            pad = 0.0
        zc = 0.5 * (lo[2] + hi[2])
        rot = np.array([[0.0, 0.0, -1.0], [0.0, 1.0, 0.0], [1.0, 0.0, 0.0]])
        t = np.array([zc, -0.5 * (lo[1] + hi[1]), -origin])
    else:
        n_layers = layer_count(hi[2] - origin, L)
        rot = np.eye(3)
        t = np.array([-0.5 * (lo[0] + hi[0]), -0.5 * (lo[1] + hi[1]), -origin])
    verts = v @ rot.T + t
    verts[np.abs(verts[:, 2]) < 1e-12, 2] = 0.0
    master = trimesh.Trimesh(verts, f, process=False, validate=False)
    mlo, mhi = verts.min(axis=0), verts.max(axis=0)
    info = {
        "build_axis": axis,
        "layer_origin_mm": origin,
        "stands_on": f"the jelly's {axis} = {origin:g} mm face"
        + (" (an end face)" if axis == "x" else " (its flat base)"),
        "rotation": rot.tolist(),
        "translation_mm": t.tolist(),
        "layer_mm": L,
        "layers": int(n_layers),
        "whole_layers": bool(axis == "x"),
        "end_pad_mm": round(pad, 6),
        "height_mm": float(mhi[2]),
        "bbox_mm": [[float(a) for a in mlo], [float(b) for b in mhi]],
        "volume_ml": signed_volume_mm3(verts, f) / 1000.0,
    }
    return master, info


# The two halves of a split master lie this far apart on the bed.
SPLIT_GAP_MM = 10.0
# print = R @ jelly + t per half: the half x >= 0 with jelly x up (print z = x), the half
# x <= 0 with jelly -x up; both rotations, never mirrors.
_HALF_ROTATIONS = {"x >= 0": np.array([[0.0, 0.0, -1.0], [0.0, 1.0, 0.0], [1.0, 0.0, 0.0]]),
                   "x <= 0": np.array([[0.0, 0.0, 1.0], [0.0, 1.0, 0.0], [-1.0, 0.0, 0.0]])}


def _split_master_mesh(jelly: trimesh.Trimesh, shape: Shape, profile: PrinterProfile
                       ) -> tuple[trimesh.Trimesh, dict]:
    """The standing hemisphere's master: the jelly cut at x = 0 (manifold3d's exact plane
    split, which closes both halves) and each half laid on its cut face, side by side. The
    layers run from the cut both ways, so their boundaries are the planes x = k L of the
    print block (origin 0). One STL of two solids; ``info["parts"]`` says how each lies."""
    L = float(profile.layer_mm)
    v = np.asarray(jelly.vertices, dtype=np.float64)
    f = np.asarray(jelly.faces, dtype=np.int64)
    solid = manifold3d.Manifold(manifold3d.Mesh(
        vert_properties=np.ascontiguousarray(v, np.float32),
        tri_verts=np.ascontiguousarray(f, np.uint32)))
    if solid.status() != manifold3d.Error.NoError:
        raise ValueError(f"the jelly is not a closed solid ({solid.status()}); cannot cut it")
    halves = dict(zip(("x >= 0", "x <= 0"), solid.split_by_plane((1.0, 0.0, 0.0), 0.0)))
    verts, faces, parts, offset, x_at = [], [], [], 0, 0.0
    for side, half in halves.items():
        m = half.to_mesh()
        hv = np.asarray(m.vert_properties, np.float64)[:, :3]
        hf = np.asarray(m.tri_verts, np.int64)
        rot = _HALF_ROTATIONS[side]
        p = hv @ rot.T
        lo, hi = p.min(axis=0), p.max(axis=0)
        t = np.array([x_at - lo[0], -0.5 * (lo[1] + hi[1]), -lo[2]])
        p = p + t
        p[np.abs(p[:, 2]) < 1e-9, 2] = 0.0  # the cut face on the bed
        x_at = float(p[:, 0].max()) + SPLIT_GAP_MM
        verts.append(p)
        faces.append(hf + offset)
        offset += len(p)
        parts.append({"side": side, "rotation": rot.tolist(), "translation_mm": t.tolist(),
                      "layers": layer_count(float(p[:, 2].max()), L),
                      "volume_ml": signed_volume_mm3(p, hf) / 1000.0})
    verts_all = np.concatenate(verts)
    # centre the pair on the bed
    c = 0.5 * (verts_all.min(axis=0) + verts_all.max(axis=0))
    shift = np.array([-c[0], -c[1], 0.0])
    verts_all = verts_all + shift
    for part in parts:
        part["translation_mm"] = (np.asarray(part["translation_mm"]) + shift).tolist()
    f_all = np.concatenate(faces)
    master = trimesh.Trimesh(verts_all, f_all, process=False, validate=False)
    mlo, mhi = verts_all.min(axis=0), verts_all.max(axis=0)
    info = {
        "build_axis": "x",
        "layer_origin_mm": 0.0,
        "stands_on": "two halves cut at x = 0, each lying on its cut face; glue them at the "
                     "cut before the finish",
        "parts": parts,
        "layer_mm": L,
        "layers": max(p["layers"] for p in parts),
        "whole_layers": False,
        "end_pad_mm": 0.0,
        "height_mm": float(mhi[2]),
        "bbox_mm": [[float(a) for a in mlo], [float(b) for b in mhi]],
        "volume_ml": signed_volume_mm3(verts_all, f_all) / 1000.0,
    }
    return master, info


# --- the pour box ----------------------------------------------------------------------------
def _footprint(shape: Shape, grow_mm: float) -> manifold3d.CrossSection:
    """The footprint grown by ``grow_mm``, in straight walls: a regular octagon round the
    hemisphere's circle (flats on the axes, ``grow_mm`` from the circle at its flats and
    more at its corners; 5% more area than the circle, 17% less than a square), the
    rectangle with square corners round the others. Straight walls slice in seconds;
    round ones took PrusaSlicer 2.5 ten times longer."""
    hx, hy = shape.half_extents
    if shape.kind == "hemisphere":
        r = (hx + grow_mm) / math.cos(math.pi / 8)
        t = math.pi / 8 + math.pi / 4 * np.arange(8)
        return manifold3d.CrossSection([np.stack([r * np.cos(t), r * np.sin(t)], 1)])
    return manifold3d.CrossSection.square((2 * (hx + grow_mm), 2 * (hy + grow_mm)), True)


def pour_box_size_mm(shape: Shape, top_mm: float, clearance_mm: float = SILICONE_CLEARANCE_MM,
                     wall_mm: float = BOX_WALL_MM, floor_mm: float = BOX_FLOOR_MM,
                     freeboard_mm: float = BOX_FREEBOARD_MM) -> tuple[float, float, float]:
    """(x, y, z) outer size of the pour box for a jelly whose top reaches ``top_mm``, without
    building it (for an early bed check: ``mold.check_fits_bed``). The hemisphere's octagon
    is given by its bounding square."""
    hx, hy = shape.half_extents
    g = clearance_mm + wall_mm
    if shape.kind == "hemisphere":
        hx = hy = hx + g  # the octagon's flats; its bounding square is the same
    else:
        hx, hy = hx + g, hy + g
    return 2 * hx, 2 * hy, floor_mm + top_mm + clearance_mm + freeboard_mm


def pour_box_mesh(jelly: trimesh.Trimesh, shape: Shape,
                  clearance_mm: float = SILICONE_CLEARANCE_MM, wall_mm: float = BOX_WALL_MM,
                  floor_mm: float = BOX_FLOOR_MM, freeboard_mm: float = BOX_FREEBOARD_MM
                  ) -> tuple[trimesh.Trimesh, dict]:
    """The open-top pour box (mesh, info), upright, floor on z = 0, centred at x = y = 0.

    The master stands base-down on the floor (its top at ``floor_mm + jelly height``); the
    inside holds the footprint grown by ``clearance_mm``, the silicone fills to
    ``clearance_mm`` above the master's top, and the wall rises ``freeboard_mm`` higher.
    """
    if not (clearance_mm >= 3.0 and wall_mm >= 1.2 and floor_mm >= 1.0 and freeboard_mm >= 0):
        raise ValueError("pour box: clearance >= 3 mm, wall >= 1.2 mm, floor >= 1 mm needed")
    inner = _footprint(shape, clearance_mm)
    outer = _footprint(shape, clearance_mm + wall_mm)
    top_mm = float(np.asarray(jelly.vertices)[:, 2].max())
    fill_mm = top_mm + clearance_mm  # silicone depth above the floor
    height = floor_mm + fill_mm + freeboard_mm
    box = manifold3d.Manifold.extrude(outer, height)
    box = box - manifold3d.Manifold.extrude(inner, height).translate((0.0, 0.0, floor_mm))
    # locating grooves in the floor, on the axes, from 1 mm to 7 mm outside the footprint
    hx, hy = shape.half_extents
    marks = []
    for cx, cy, sx, sy in ((hx + 4.0, 0.0, 6.0, 1.0), (-hx - 4.0, 0.0, 6.0, 1.0),
                           (0.0, hy + 4.0, 1.0, 6.0), (0.0, -hy - 4.0, 1.0, 6.0)):
        marks.append(manifold3d.Manifold.cube((sx, sy, MARK_DEPTH_MM + 1.0), True)
                     .translate((cx, cy, floor_mm + 0.5)))
    box = box - manifold3d.Manifold.batch_boolean(marks, manifold3d.OpType.Add)
    out = box.to_mesh()
    mesh = trimesh.Trimesh(np.asarray(out.vert_properties[:, :3], np.float64),
                           np.asarray(out.tri_verts, np.int64), process=False, validate=False)
    if not (box.status() == manifold3d.Error.NoError
            and closed_oriented(mesh.faces, len(mesh.vertices))):
        raise ValueError("the pour box is not one closed solid")
    inner_area = inner.area()
    master_ml = signed_volume_mm3(jelly.vertices, jelly.faces) / 1000.0
    silicone_ml = inner_area * fill_mm / 1000.0 - master_ml
    lo, hi = mesh.bounds
    info = {
        "clearance_mm": clearance_mm,
        "wall_mm": wall_mm,
        "floor_mm": floor_mm,
        "inside": "octagon" if shape.kind == "hemisphere" else "rectangle",
        "inside_mm": [float(2 * (hx + clearance_mm)), float(2 * (hy + clearance_mm))],
        "fill_line_mm": floor_mm + fill_mm,
        "height_mm": float(hi[2]),
        "bbox_mm": [[float(a) for a in lo], [float(b) for b in hi]],
        "silicone_ml": round(silicone_ml, 1),
    }
    return mesh, info


def silicone_amounts(silicone_ml: float) -> dict:
    """How much silicone to mix for ``silicone_ml`` of mold, with the waste margin."""
    s = SILICONE
    total_g = silicone_ml * s["density_g_per_ml"] * (1.0 + s["waste_margin"])
    a_parts, b_parts = (float(x) for x in s["mix_ratio_by_weight"].rstrip("B").split("A:"))
    return {
        **s,
        "volume_ml": round(silicone_ml, 1),
        "mass_g": round(silicone_ml * s["density_g_per_ml"], 0),
        "mix_g": round(total_g, 0),
        "part_a_g": round(total_g * a_parts / (a_parts + b_parts), 0),
        "part_b_g": round(total_g * b_parts / (a_parts + b_parts), 0),
    }


# --- the slicer config -----------------------------------------------------------------------
def prusaslicer_ini(profile: PrinterProfile, material: Material = "PLA",
                    bed_mm: tuple[float, float, float] = BED_MM) -> str:
    """A PrusaSlicer 2.5 config (``--load``) for the profile: FDM or SLA."""
    L = float(profile.layer_mm)
    if L <= 0:
        raise ValueError(f"printer {profile.name!r} has no layers to print; choose a real one")
    head = [
        f"# Edible Caustics: PrusaSlicer config for printer profile {profile.name}",
        f"# {profile.summary}",
        f"# Finish: {profile.finish.how}",
        "# Layer boundaries must lie where the design assumes: first_layer_height equals",
        "# layer_height, no variable layer height, no supports, the files as they are placed.",
    ]
    if profile.technology == "resin":
        w, d = SLA_DISPLAY_MM
        px = profile.xy_mm
        keys = {
            "printer_technology": "SLA",
            "bed_shape": f"0x0,{w:g}x0,{w:g}x{d:g},0x{d:g}",
            "display_width": f"{w:g}", "display_height": f"{d:g}",
            "display_pixels_x": str(round(w / px)), "display_pixels_y": str(round(d / px)),
            "display_orientation": "landscape",
            "max_print_height": f"{SLA_MAX_HEIGHT_MM:g}",
            "layer_height": f"{L:g}", "initial_layer_height": f"{L:g}",
            "supports_enable": "0", "pad_enable": "0", "hollowing_enable": "0",
            "exposure_time": "2.5", "initial_exposure_time": "30", "faded_layers": "5",
            "elefant_foot_compensation": "0.2",
        }
        head += ["# SLA: the master only, upright on its flat base. Print pour_box.stl on any",
                 "# FDM printer (0.2-0.3 mm layers, PLA, 15% infill) or use a container of",
                 "# the same inside size; it needs no precision."]
    else:
        t, t1, b, b1, fmin, fmax = _TEMPS[material]
        bx, by, bz = bed_mm
        keys = {
            "printer_technology": "FFF",
            "bed_shape": f"0x0,{bx:g}x0,{bx:g}x{by:g},0x{by:g}",
            "max_print_height": f"{bz:g}",
            "gcode_flavor": "marlin2",
            "nozzle_diameter": f"{profile.xy_mm:g}",
            "filament_diameter": "1.75",
            "filament_type": material,
            "layer_height": f"{L:g}", "first_layer_height": f"{L:g}",
            "min_layer_height": f"{min(0.07, L):g}",
            "perimeters": "4", "top_solid_layers": "6", "bottom_solid_layers": "4",
            "fill_density": "15%", "fill_pattern": "gyroid",
            "support_material": "0", "support_material_auto": "0",
            "seam_position": "rear", "perimeter_generator": "classic",
            "skirts": "1", "brim_width": "5",
            "temperature": str(t), "first_layer_temperature": str(t1),
            "bed_temperature": str(b), "first_layer_bed_temperature": str(b1),
            "min_fan_speed": str(fmin), "max_fan_speed": str(fmax),
        }
        head += [f"# Material {material}: nozzle {t} C, bed {b} C. The pour box needs no",
                 "# precision: reslice it at 0.2-0.3 mm layers to save time if you like."]
    return "\n".join(head + [f"{k} = {val}" for k, val in keys.items()]) + "\n"


# --- the entry point -------------------------------------------------------------------------
def write_print_files(jelly: trimesh.Trimesh, shape: Shape, profile: PrinterProfile,
                      out_dir: str | os.PathLike[str], *, material: Material = "PLA",
                      clearance_mm: float = SILICONE_CLEARANCE_MM,
                      bed_mm: tuple[float, float, float] = BED_MM) -> dict:
    """Write master.stl, pour_box.stl and prusaslicer.ini into ``out_dir``; return the
    ``route`` block for result.json (JSON-able).

    ``jelly``: the exported jelly (mm, base on z = 0, centred), as ``mesh.build_jelly_mesh``
    makes it. The ``ideal`` profile has no print; its files are the default profile's.
    Raises ValueError when a file would not fit the bed (or, for resin, the resin printer).
    """
    if material not in _TEMPS:
        raise ValueError(f"material must be one of {', '.join(_TEMPS)}, got {material!r}")
    used = PRINTERS[DEFAULT_PRINTER] if profile.technology == "ideal" else profile
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    master, m_info = master_mesh(jelly, shape, used)
    m_size = tuple(float(x) for x in master.extents)
    if used.technology == "resin":
        check_fits_bed(m_size, (*SLA_DISPLAY_MM, SLA_MAX_HEIGHT_MM))
    else:
        check_fits_bed(m_size, bed_mm)
    box, b_info = pour_box_mesh(jelly, shape, clearance_mm)
    check_fits_bed(tuple(float(x) for x in box.extents), bed_mm)
    write_stl(master, out / FILES["master"])
    write_stl(box, out / FILES["pour_box"])
    atomic_write(out / FILES["printer_config"], prusaslicer_ini(used, material, bed_mm))
    return {
        "printer": used.name,
        "designed_for": profile.name,
        "technology": used.technology,
        "material": material if used.technology == "fdm" else used.material,
        "files": {k: FILES[k] for k in ("master", "pour_box", "printer_config")},
        "master": m_info,
        "pour_box": b_info,
        "silicone": silicone_amounts(b_info["silicone_ml"]),
        "finish": {"kind": used.finish.kind, "sigma_mm": used.finish.sigma_mm,
                   "how": used.finish.how},
        "steps": [
            "Print master.stl and pour_box.stl with prusaslicer.ini.",
            *(["Glue the master's two halves at their cut faces with a thin film of "
               "cyanoacrylate, pressed flush so that no step is left at the seam."]
              if "parts" in m_info else []),
            used.finish.how,
            "Glue the master base-down on the box floor between the four marks.",
            f"Mix and pour the silicone to the fill line ({b_info['fill_line_mm']:.0f} mm).",
            "Demould after the cure, turn the silicone over: its cavity is the jelly.",
        ],
    }
