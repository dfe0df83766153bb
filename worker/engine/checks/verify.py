"""The verification stage: what the user gets, rendered by full light transport.

Three pictures of one design, each a Mitsuba light-tracing render (``mitsuba_render``):

* as designed: the exported ``jelly.stl`` as read back from disk;
* as printed raw and as printed and finished: that mesh's top measured on a fixed 0.1 mm
  grid, laid in the printer profile's layers and levelled by its finish (``printed``);

all under the design's lamp (a point, or a disk of ``lamp_diameter_mm``); and how much the
picture suffers, after the best whole-picture shift and scale, when the kitchen is not the
design's: the lamp 10 % higher or lower, 5 mm off the axis, a refractive index off by 0.01,
a lamp of another size (``tolerance``).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np

from ..pipeline.plan import Plan
from .metrics import ceiling, judged, judged_figures, pearson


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

    from ..fabrication.printers import changes_top
    from ..render.mitsuba_render import MeshScene
    from ..render.printed import GRID_MM, top_surface

    t0 = time.perf_counter()
    prm = p.params
    block = p.print_block
    if not changes_top(block) and designed is not None:
        raw = fin = designed
    else:
        top = measured_top(vertices, faces, p, scene)
        # normals up and out; the finished top is the raw one's triangles moved
        printed = MeshScene(*top_surface(top, top.raw), prm.ior, outward=True)

        def render() -> np.ndarray:
            return np.asarray(printed.render(
                prm.light_height_mm, p.extent_mm, p.image_hw, rays_per_pixel, seed=seed,
                lamp_diameter_mm=prm.lamp_diameter_mm).image, np.float64)

        raw = render()
        printed.move_vertices(top_surface(top, top.finished)[0])
        fin = render()
    figures = {"grid_mm": GRID_MM, "raw": judged_figures(raw, p.target),
               "finished": judged_figures(fin, p.target)}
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
    mm (tests/engine/fabrication/test_printing.py). ``scene``: a Mitsuba scene of the mesh to
    cast on (the verification's)."""
    from ..render.printed import (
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
LAMP_SIZES_MM: tuple[float, ...] = (0.0, 3.0, 5.0, 10.0, 20.0)
KEEPS_CORRELATION = 0.9  # the lamps the tolerance report names keep this correlation


def lamp_range_mm(rows: list[dict[str, Any]], keep: float = KEEPS_CORRELATION
                  ) -> tuple[float | None, float | None]:
    """(smallest, largest) lamp diameter (mm) whose picture keeps correlation ``keep``:
    from the best row down and up to where the correlation falls below ``keep`` (linear
    between the rows); the end row's diameter where it never falls (a bound); (None, None)
    when no row keeps it. A design for a point keeps it from 0 mm; one for a larger lamp
    may need a lamp of about its size (it is sharpened for that lamp's blur)."""
    rows = sorted(rows, key=lambda r: r["diameter_mm"])
    if not rows:
        return None, None
    best = max(range(len(rows)), key=lambda i: rows[i]["correlation"])
    if rows[best]["correlation"] < keep:
        return None, None

    def crossing(a: dict[str, Any], b: dict[str, Any]) -> float:
        t = (a["correlation"] - keep) / max(1e-12, a["correlation"] - b["correlation"])
        return round(a["diameter_mm"] + t * (b["diameter_mm"] - a["diameter_mm"]), 1)

    hi = float(rows[-1]["diameter_mm"])
    for i in range(best, len(rows) - 1):
        if rows[i + 1]["correlation"] < keep:
            hi = crossing(rows[i], rows[i + 1])
            break
    lo = float(rows[0]["diameter_mm"])
    for i in range(best, 0, -1):
        if rows[i - 1]["correlation"] < keep:
            lo = crossing(rows[i], rows[i - 1])
            break
    return lo, hi


def largest_lamp_mm(rows: list[dict[str, Any]], keep: float = KEEPS_CORRELATION
                    ) -> float | None:
    """The largest lamp diameter (mm) whose picture keeps correlation ``keep``
    (``lamp_range_mm``'s upper end)."""
    return lamp_range_mm(rows, keep)[1]


def tolerance(scene: Any, p: Plan, nominal: np.ndarray, rays_per_pixel: int,
              seed: int, on_lamp: Callable[[float, np.ndarray], None] | None = None
              ) -> dict[str, Any]:
    """How the exported jelly's picture holds up when the lamp or the jelly differ from the
    design, as a diner sees it: every figure is after the best whole-picture shift and scale
    (``align``), reported beside it (shift in mm, scale).

    ``cases``: the lamp (of the design's size) moved or the index changed; ``lamp_sizes``:
    the design's lamp replaced by one of each of ``LAMP_SIZES_MM`` (the design's own size is
    its verification render); ``largest_lamp_mm`` and ``smallest_lamp_mm``: the range of
    lamps that keep correlation ``KEEPS_CORRELATION`` at the design's height
    (``lamp_range_mm``); ``vs_designed``: a case's plain correlation with the picture as
    designed; ``ceiling``: what a perfect caustic scores (``metrics.ceiling``). Every figure
    follows ``metrics``' convention (blurred 1 px), and ``rays_per_pixel`` should give as
    many rays as a judge's render (``design.tolerance_rays_per_pixel``): a photograph's
    picture under a disk lamp at a quarter of the verification's rays reads 0.1 low
    (benchmarks/results-figures). ``scene`` is the exported jelly's
    ``mitsuba_render.MeshScene`` (built once for all the renders), ``nominal`` its picture
    as designed. ``on_lamp(diameter_mm, image)`` is shown each lamp size's render but the
    design's own (an edible tag reads them)."""
    from .align import aligned_figures

    prm = p.params
    lamp = prm.lamp_diameter_mm

    def render(light: float, offset: tuple[float, float], ior: float, diameter: float
               ) -> np.ndarray:
        return np.asarray(scene.render(light, p.extent_mm, p.image_hw, rays_per_pixel,
                                       seed=seed, light_offset_mm=offset, ior=ior,
                                       lamp_diameter_mm=diameter).image, np.float64)

    nominal_fig = aligned_figures(nominal, p.target, p.extent_mm)
    cases = []
    for name, kind, value in TOLERANCE_CASES:
        light = prm.light_height_mm * (value if kind == "light_scale" else 1.0)
        ior = prm.ior + (value if kind == "ior_delta" else 0.0)
        offset = (value if kind == "light_offset_mm" else 0.0, 0.0)
        img = render(light, offset, ior, lamp)
        cases.append({"case": name, **aligned_figures(img, p.target, p.extent_mm),
                      "vs_designed": round(pearson(judged(img), judged(nominal)), 4)})
    sizes = []
    for d in LAMP_SIZES_MM:  # the design's own lamp: its verification render (more rays)
        if d == lamp:
            fig = nominal_fig
        else:
            img = render(prm.light_height_mm, (0.0, 0.0), prm.ior, d)
            fig = aligned_figures(img, p.target, p.extent_mm)
            if on_lamp is not None:
                on_lamp(d, img)
        sizes.append({"diameter_mm": d, **fig})
    smallest, largest = lamp_range_mm(sizes)
    ceil = ceiling(p.target)
    worst = min(cases, key=lambda c: c["correlation"])
    lamp_words = f"a {lamp:g} mm lamp" if lamp > 0 else "a point lamp"
    if largest is None:
        keep = f"no lamp keeps correlation {KEEPS_CORRELATION:g}"
    else:
        top = (f"{largest:g} mm and more" if largest >= LAMP_SIZES_MM[-1]
               else f"{largest:g} mm")
        span = f"up to {top}" if smallest == 0 else f"from {smallest:g} mm to {top}"
        keep = f"lamps {span} keep correlation {KEEPS_CORRELATION:g}"
    summary = (
        f"Under {lamp_words} the picture correlates {nominal_fig['correlation']:.2f} with "
        f"the target (a perfect caustic: {ceil['correlation']:.2f}). After the best "
        "whole-picture shift and scale: "
        + "; ".join(f"{c['case']}: {c['correlation']:.2f} (moved "
                    f"{float(np.hypot(*c['shift_mm'])):.1f} mm, scaled {c['scale']:.3f})"
                    for c in cases)
        + f". Most sensitive to {worst['case']}. Lamp size: "
        + ", ".join(f"{r['diameter_mm']:g} mm: {r['correlation']:.2f}" for r in sizes)
        + f"; {keep} at {prm.light_height_mm:g} mm.")
    return {"summary": summary, "lamp_diameter_mm": lamp, "designed": nominal_fig,
            "ceiling": ceil,
            "cases": cases, "lamp_sizes": sizes, "largest_lamp_mm": largest,
            "smallest_lamp_mm": smallest,
            "keeps_correlation": KEEPS_CORRELATION, "rays_per_pixel": rays_per_pixel}
