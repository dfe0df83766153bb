"""The verification stage: what the user gets, rendered by full light transport.

Three pictures of one design, each a Mitsuba light-tracing render (``mitsuba_render``):

* as designed: the exported ``jelly.stl`` as read back from disk;
* as printed raw and as printed and finished: that mesh's top measured on a fixed 0.1 mm
  grid, laid in the printer profile's layers and levelled by its finish (``printed``);

and how much the picture suffers when the kitchen is not the design's: the lamp 10 % higher
or lower, 5 mm off the axis, a refractive index off by 0.01 (``tolerance``).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from .metrics import fidelity, pearson
from .plan import Plan


def _figures(image: np.ndarray, target: np.ndarray) -> dict[str, float]:
    f = fidelity(image, target)
    return {"ssim": round(f["ssim"], 4), "correlation": round(f["correlation"], 4)}


@dataclass
class PrintedRenders:
    raw: np.ndarray  # (H, W) flux per extent pixel
    finished: np.ndarray
    figures: dict[str, Any]  # the ``printed`` block of result.json
    seconds: float


def verify_printed(vertices: np.ndarray, faces: np.ndarray, p: Plan, rays_per_pixel: int,
                   seed: int, designed: np.ndarray | None = None,
                   scene: Any = None) -> PrintedRenders:
    """Render the exported jelly's top as printed raw and as printed and finished.

    ``designed`` (the as-designed render) stands in for both when the printer is ``ideal``
    (its layers and finish change nothing); ``scene`` a Mitsuba scene of the mesh, if built
    already (``measured_top``)."""
    import time

    from .mitsuba_render import render_mesh_caustic
    from .printed import GRID_MM, top_surface
    from .printers import changes_top

    t0 = time.perf_counter()
    prm = p.params
    block = p.print_block
    if not changes_top(block) and designed is not None:
        raw = fin = designed
    else:
        top = measured_top(vertices, faces, p, scene)
        out = []
        for z in (top.raw, top.finished):
            v, f = top_surface(top, z)
            out.append(np.asarray(render_mesh_caustic(
                v, f, prm.light_height_mm, prm.ior, p.extent_mm, p.image_hw, rays_per_pixel,
                seed=seed).image, np.float64))
        raw, fin = out
    figures = {"grid_mm": GRID_MM, "raw": _figures(raw, p.target),
               "finished": _figures(fin, p.target)}
    return PrintedRenders(raw, fin, figures, time.perf_counter() - t0)


def measured_top(vertices: np.ndarray, faces: np.ndarray, p: Plan,
                 scene: Any = None) -> Any:
    """The exported jelly's top on the fixed grid, printed raw and finished
    (``printed.PrintedTop``). For standing layers through the grid model
    (``printed.printed_grid``, which the optimiser has built already) from the exported
    vertices' own heights, the rim's points (where a curved top stands vertical and a
    micrometre moves the height by tenths of a millimetre) cast onto the mesh as
    ``printed_top`` casts them; else (upright layers, or a mesh not of the plan's
    ``mesh_res``) every point by casting (``printed.printed_top``). The two agree to 2e-3
    mm (tests/engine/test_printing.py). ``scene``: a Mitsuba scene of the mesh to cast on
    (the verification's)."""
    from .printed import (
        GRID_MM,
        MeshHeights,
        PrintedTop,
        onto_top,
        printed_grid,
        printed_top,
        top_vertex_heights,
    )

    block = p.print_block
    zv = None
    if block["layer_axis"] != "z" or float(block["layer_mm"]) <= 0:
        zv = top_vertex_heights(vertices, p.shape, p.params.mesh_res)
    if zv is None:
        top = printed_top(vertices, faces, p.shape, block, GRID_MM)
    else:
        g = printed_grid(p.shape, p.params.mesh_res, block, GRID_MM)
        raw, fin = g.heights(zv, finish=False), g.heights(zv)
        rim = g.rim.reshape(g.x.shape)
        if rim.any():
            z = MeshHeights(vertices, faces, scene)(*onto_top(p.shape, g.x[rim], g.y[rim]))
            raw[rim] = fin[rim] = z
        top = PrintedTop(g.x, g.y, None, raw, fin, g.tris, g.spacing_mm)
    return top


TOLERANCE_CASES: tuple[tuple[str, str, float], ...] = (
    ("lamp 10% higher", "light_scale", 1.1),
    ("lamp 10% lower", "light_scale", 0.9),
    ("lamp 5 mm off axis", "light_offset_mm", 5.0),
    ("ior +0.01", "ior_delta", 0.01),
    ("ior -0.01", "ior_delta", -0.01),
)


def tolerance(scene: Any, p: Plan, nominal: np.ndarray, rays_per_pixel: int,
              seed: int) -> dict[str, Any]:
    """How the exported jelly's picture holds up when the lamp or the jelly differ from the
    design: for each case its fidelity against the target and its correlation with the
    picture as designed (``nominal``), and a one-line summary. ``scene`` is the exported
    jelly's ``mitsuba_render.MeshScene`` (built once for all the cases)."""
    prm = p.params
    nominal_fig = _figures(nominal, p.target)
    cases = []
    for name, kind, value in TOLERANCE_CASES:
        light = prm.light_height_mm * (value if kind == "light_scale" else 1.0)
        ior = prm.ior + (value if kind == "ior_delta" else 0.0)
        offset = (value if kind == "light_offset_mm" else 0.0, 0.0)
        img = np.asarray(scene.render(light, p.extent_mm, p.image_hw, rays_per_pixel,
                                      seed=seed, light_offset_mm=offset, ior=ior).image,
                         np.float64)
        cases.append({"case": name, **_figures(img, p.target),
                      "vs_designed": round(pearson(img, nominal), 4)})
    worst = min(cases, key=lambda c: c["correlation"])
    summary = (f"As designed the picture correlates {nominal_fig['correlation']:.2f} with the "
               "target; " + "; ".join(f"{c['case']}: {c['correlation']:.2f}" for c in cases)
               + f". Most sensitive to {worst['case']}.")
    return {"summary": summary, "designed": nominal_fig, "cases": cases,
            "rays_per_pixel": rays_per_pixel}
