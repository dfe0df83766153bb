"""The starting shapes' names and sizes: what a user may give and what it resolves to.

The lowest module of the engine (the parameter model validates sizes with it, the shapes are
made from it); millimetres, as everywhere (see ``shapes``' coordinate contract).
"""

from __future__ import annotations

import math

SHAPES: tuple[str, ...] = ("hemisphere", "cube", "half_cylinder", "rectangular_prism")

# Defaults sized for the poster's batch: about 300 ml of jelly.
DEFAULT_SIZES_MM: dict[str, tuple[float, float, float]] = {
    "hemisphere": (104.0, 104.0, 52.0),  # 2/3 pi 52^3 = 294 ml
    "cube": (67.0, 67.0, 67.0),  # 301 ml
    "half_cylinder": (94.0, 90.0, 45.0),  # length 94 along x, radius 45: 299 ml
    "rectangular_prism": (100.0, 60.0, 50.0),  # 300 ml
}
MIN_SIZE_MM = 20.0
MAX_SIZE_MM = 250.0


def resolve_size(kind: str, size_mm: tuple[float, ...] | None) -> tuple[float, float, float]:
    """The full (width, depth, height) in mm of a shape from what a user gave.

    hemisphere: (diameter,) -- depth = diameter, height = radius.
    cube: (edge,).
    half_cylinder: (length, diameter) -- lying on its flat face, axis along x, height = radius.
    rectangular_prism: (width, depth, height).
    A full triple is accepted for every shape when it is consistent with the shape.
    """
    if kind not in SHAPES:
        raise ValueError(f"unknown shape {kind!r}; choose one of {', '.join(SHAPES)}")
    if size_mm is None or len(size_mm) == 0:
        return DEFAULT_SIZES_MM[kind]
    s = tuple(float(v) for v in size_mm)
    if any(not math.isfinite(v) for v in s):
        raise ValueError("size must be finite numbers of millimetres")
    if kind == "hemisphere":
        full = (s[0], s[0], s[0] / 2)
    elif kind == "cube":
        full = (s[0], s[0], s[0])
    elif kind == "half_cylinder":
        if len(s) == 1:
            raise ValueError("half_cylinder needs length x diameter, for example 94x90")
        full = (s[0], s[1], s[1] / 2)
    else:
        if len(s) != 3:
            raise ValueError("rectangular_prism needs width x depth x height, e.g. 100x60x50")
        full = (s[0], s[1], s[2])
    if len(s) == 3 and any(abs(a - b) > 1e-6 * max(1.0, abs(b)) for a, b in zip(s, full)):
        raise ValueError(
            f"size {s[0]:g}x{s[1]:g}x{s[2]:g} does not fit a {kind}; "
            f"it would be {full[0]:g}x{full[1]:g}x{full[2]:g}"
        )
    if len(s) > 3:
        raise ValueError("size takes at most three numbers (width x depth x height)")
    for name, v in zip(("width", "depth", "height"), full):
        lo = MIN_SIZE_MM / 2 if (name == "height" and kind in ("hemisphere", "half_cylinder")) \
            else MIN_SIZE_MM
        if not lo <= v <= MAX_SIZE_MM:
            raise ValueError(
                f"{kind} {name} {v:g} mm is out of range; it must be between "
                f"{lo:g} and {MAX_SIZE_MM:g} mm"
            )
    return full  # type: ignore[return-value]
