"""Printer profiles: how the master is printed and finished, as data.

The route from a design to a jelly is: print the jelly's positive master, level its optical
top with a finish, cast food-grade platinum silicone around it in a printed pour box, and cast
the agar in the silicone. The silicone copies the finished master, so the jelly's top is the
master's top *as printed and finished*; this module says what that surface is.

A profile names the layer height, how the master lies on the bed (which axis of the jelly's
coordinates is the print's build axis), the printer's in-plane resolution and the finish it
assumes. A slicer prints each layer as the model's cross-section at the layer's mid-plane, so
in the jelly's coordinates the layer boundaries are the planes ``axis = origin + k * layer``.

The finish is modelled as how far it levels the printed steps: a Gaussian of ``sigma_mm`` on
the printed heights (over the plate's x, y). That is the thin-film levelling of a brushed coat
in its simplest form: surface tension flattens a ripple of wavelength w at a rate that grows
as w^-4 (Orchard, "On surface levelling in viscous liquids and gels", Appl. Sci. Res. A11,
1962), so steps that repeat every tenth of a millimetre vanish while the design's millimetre
relief stays. This is also why the profiles print the box shapes *standing*: standing layers
repeat every layer height across the optical surface, whatever its slope, so a coat of about
one layer's width levels them; horizontal layers on a gently sloping top leave terraces
millimetres wide, which no thin coat levels.
"""

from __future__ import annotations

import math
from typing import Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from ..geometry.shapes import Shape
from ..params import PrinterName

Axis = Literal["x", "y", "z"]


class Finish(BaseModel):
    """What levels the printed master's steps, and how far (``sigma_mm``)."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    kind: str = Field(description="levelling-coat | resin-wipe | none")
    sigma_mm: float = Field(ge=0.0, le=2.0, description="Levelling width: a Gaussian of this "
                            "standard deviation on the printed heights, in mm.")
    how: str = Field(description="What to do, in one sentence.")


def changes_top(print_block: dict) -> bool:
    """Whether a ``print`` block's layers or finish change the top at all (not ``ideal``)."""
    return print_block["layer_mm"] > 0 or print_block["finish"]["sigma_mm"] > 0


def split_master(shape: Shape, profile: PrinterProfile) -> bool:
    """Whether the master prints in two halves cut at x = 0 (the standing hemisphere)."""
    return bool(profile.standing) and shape.kind == "hemisphere"


class PrinterProfile(BaseModel):
    """One printer and process. Lengths in mm."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    name: str
    technology: Literal["fdm", "resin", "ideal"]
    layer_mm: float = Field(ge=0.0, le=1.0, description="0 for the ideal surface.")
    xy_mm: float = Field(ge=0.0, le=1.0, description="Nozzle width (FDM) or pixel (resin).")
    material: str
    finish: Finish
    min_feature_mm: float = Field(
        ge=0.0, le=5.0, description="The narrowest rib, fin or valley the printer makes "
        "whole: the jelly's top keeps none narrower (``walls.printable_top``), so neither its "
        "mold nor its master has a wall under it. About five nozzle widths for FDM (a 0.4 mm "
        "nozzle lays no wall under about 1 mm and tears a fin from the silicone).")
    standing: bool = Field(
        description="The master prints standing (build axis x), so its optical top is made "
        "of layer walls: box shapes and the half-cylinder on their x = -w/2 end face; the "
        "hemisphere, which has no flat face but its base, in two halves cut at x = 0, each "
        "lying on its cut face, glued after printing. Otherwise upright (build axis z).")
    summary: str

    def layer_axis(self, shape: Shape) -> Axis:
        """The jelly axis that is the print's build axis for this shape."""
        return "x" if self.standing else "z"

    def layer_origin_mm(self, shape: Shape) -> float:
        """Where the first layer starts, in jelly coordinates along ``layer_axis``: the face
        the master stands on (its flat base for upright prints, the x = -w/2 end face for
        standing ones, the cut x = 0 for the standing hemisphere's two halves, whose layers
        run from it both ways)."""
        if self.layer_axis(shape) == "z":
            return 0.0
        return 0.0 if split_master(shape, self) else -shape.width_mm / 2.0

    def print_block(self, shape: Shape) -> dict:
        """The ``print`` block of result.json."""
        return {
            "printer": self.name,
            "layer_mm": self.layer_mm,
            "layer_axis": self.layer_axis(shape),
            "layer_origin_mm": self.layer_origin_mm(shape),
            "finish": {"kind": self.finish.kind, "sigma_mm": self.finish.sigma_mm},
        }


_COAT = Finish(
    kind="levelling-coat", sigma_mm=0.1,
    how="Brush one thin, even coat of a self-levelling 3D-print coating resin (for example "
    "XTC-3D) over the master's top, leave it level to cure, and do not sand the optical top.")
_COAT_THICK = Finish(
    kind="levelling-coat", sigma_mm=0.2,
    how="Brush two thin coats of a self-levelling 3D-print coating resin (for example XTC-3D) "
    "over the master's top, each left level to cure; do not sand the optical top.")
_WIPE = Finish(
    kind="resin-wipe", sigma_mm=0.05,
    how="After washing, wipe a thin film of the printer's own resin over the top, let it "
    "level for a minute, then post-cure under UV.")

PRINTERS: dict[str, PrinterProfile] = {p.name: p for p in (
    PrinterProfile(
        name="fdm-0.1", technology="fdm", layer_mm=0.1, xy_mm=0.4, material="PLA or PETG",
        min_feature_mm=2.0, finish=_COAT, standing=True,
        summary="Home FDM printer, 0.4 mm nozzle, 0.1 mm layers, one levelling coat: "
        "the best jelly from a home FDM printer."),
    PrinterProfile(
        name="fdm-0.2", technology="fdm", layer_mm=0.2, xy_mm=0.4, material="PLA or PETG",
        min_feature_mm=2.0, finish=_COAT_THICK, standing=True,
        summary="Home FDM printer at its usual 0.2 mm layers, two levelling coats; "
        "half the print time of fdm-0.1."),
    PrinterProfile(
        name="resin-0.05", technology="resin", layer_mm=0.05, xy_mm=0.05,
        material="standard photopolymer resin", min_feature_mm=0.5, finish=_WIPE, standing=False,
        summary="MSLA resin printer, 0.05 mm layers, upright, a resin wipe."),
    PrinterProfile(
        name="resin-0.025", technology="resin", layer_mm=0.025, xy_mm=0.035,
        material="standard photopolymer resin", min_feature_mm=0.5, finish=_WIPE, standing=False,
        summary="MSLA resin printer, 0.025 mm layers, upright, a resin wipe."),
    PrinterProfile(
        name="ideal", technology="ideal", layer_mm=0.0, xy_mm=0.0, material="-",
        min_feature_mm=0.0,
        finish=Finish(kind="none", sigma_mm=0.0, how="None: the surface is exact."),
        standing=False,
        summary="A perfect surface, for comparison: the jelly exactly as designed."),
)}
DEFAULT_PRINTER: PrinterName = "fdm-0.1"
if set(PRINTERS) != set(PrinterName.__args__):  # the one list of names, kept in step
    raise ImportError("printers.PRINTERS and params.PrinterName disagree")


def get_printer(name: str) -> PrinterProfile:
    if name not in PRINTERS:
        raise ValueError(f"unknown printer {name!r}; choose one of {', '.join(PRINTERS)}")
    return PRINTERS[name]


# --- the printed surface, as a slicer makes it ---------------------------------------------
def layer_points(x: np.ndarray, y: np.ndarray, axis: Axis, layer_mm: float,
                 origin_mm: float) -> tuple[np.ndarray, np.ndarray]:
    """Where a standing layer (axis x or y) takes the model's cross-section for the points
    (x, y): the same point moved to its layer's mid-plane. A point on a layer boundary
    belongs to the layer above it (not to rounding noise)."""
    c = x if axis == "x" else y
    mid = origin_mm + (np.floor((c - origin_mm) / layer_mm + 1e-9) + 0.5) * layer_mm
    return (mid, y) if axis == "x" else (x, mid)


def layered_heights(z: np.ndarray, x: np.ndarray, y: np.ndarray, sample_z,
                    axis: Axis, layer_mm: float, origin_mm: float) -> np.ndarray:
    """Printed top heights on a grid: each layer is the model's cross-section at its mid-plane.

    ``z`` (ny, nx): the top's heights at the grid points ``x``, ``y`` (each (ny, nx), mm);
    ``sample_z(x, y)`` the same top at arbitrary points (for standing layers, whose
    cross-sections lie at other x or y than the grid's). ``layer_mm`` 0 returns ``z``.

    Upright (axis z): a column is solid in layer k when the layer's mid-plane lies below the
    top, so the printed top is ``origin + L * ceil((z - origin) / L - 1/2)``.
    Standing (axis x or y): within layer k the top is the cross-section at the mid-plane,
    ``z(layer_points(x, y))``.
    """
    if layer_mm <= 0:
        return np.asarray(z, float)
    if axis == "z":
        return origin_mm + layer_mm * np.ceil((np.asarray(z, float) - origin_mm) / layer_mm - 0.5)
    return sample_z(*layer_points(x, y, axis, layer_mm, origin_mm))


def finish_taps(sigma_cells: float) -> np.ndarray:
    """The finish's Gaussian of ``sigma_cells`` grid cells as the taps (2 r + 1, summing to
    1) that ``finished_heights`` applies along each axis: the sampled Gaussian out to four
    widths, as ``scipy.ndimage.gaussian_filter`` makes it."""
    r = int(4.0 * sigma_cells + 0.5)
    k = np.arange(-r, r + 1, dtype=np.float64)
    w = np.exp(-0.5 * (k / sigma_cells) ** 2)
    return w / w.sum()


def finished_heights(zp: np.ndarray, spacing_mm: tuple[float, float], sigma_mm: float
                     ) -> np.ndarray:
    """The finish: the printed heights (ny, nx) levelled by a Gaussian of ``sigma_mm``
    (grid spacing (dy, dx) in mm; the taps of ``finish_taps``); the grid's border is held
    (each edge value repeated outwards)."""
    from scipy import ndimage

    out = np.asarray(zp, float)
    if sigma_mm <= 0:
        return out
    for axis, d in ((0, spacing_mm[0]), (1, spacing_mm[1])):
        out = ndimage.correlate1d(out, finish_taps(sigma_mm / d), axis=axis, mode="nearest")
    return out


TAU_MIN = 0.05  # the smallest levelling width, in layers, that the optimiser's model resolves


def harmonics_needed(tau_min: float, tol: float = 1e-3) -> int:
    """Fourier terms of the levelled staircase that matter down to relative size ``tol`` when
    the levelling width in layers is at least ``tau_min`` (see ``fastrender`` print model)."""
    tau = max(tau_min, 1e-3)
    return max(1, min(64, math.ceil(math.sqrt(-math.log(tol) / (2 * math.pi**2)) / tau)))
