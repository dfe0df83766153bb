"""The design parameters: one typed model, presets are instances of it.

Units: millimetres for every length, the lamp is centred at (0, 0, light_height_mm)
above the screen z = 0 (the jelly's base): a point, or a horizontal disk of
``lamp_diameter_mm``. Heights of the heightmap are millimetres of
vertical displacement of the jelly's top surface (it stays a heightfield: no undercut).
"""

from __future__ import annotations

from typing import ClassVar, Literal

from pydantic import BaseModel, ConfigDict, Field, model_validator

from .geometry.sizes import SHAPES, resolve_size  # noqa: F401 (SHAPES: re-exported)

ShapeKind = Literal["hemisphere", "cube", "half_cylinder", "rectangular_prism"]
RendererKind = Literal["fast", "mitsuba"]
InitKind = Literal["flat", "ot"]
PresetName = Literal["draft", "standard", "fine", "paper"]
OutlineKind = Literal["rectangle", "round"]
PrinterName = Literal["fdm-0.2", "fdm-0.1", "resin-0.05", "resin-0.025", "ideal"]


class DesignParams(BaseModel):
    """Everything that decides a design. Frozen: derive a changed copy with ``model_copy``."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    # --- the jelly and the scene -------------------------------------------------------
    shape: ShapeKind = "hemisphere"
    size_mm: tuple[float, ...] | None = Field(
        default=None, min_length=1, max_length=3,
        description="Size in mm: hemisphere (diameter), cube (edge), half_cylinder (length, "
        "diameter), rectangular_prism (width x, depth y, height z); a full (w, d, h) triple is "
        "accepted when it fits the shape. None takes the shape's default for about 300 ml.",
    )
    light_height_mm: float = Field(300.0, ge=30.0, le=5000.0)
    lamp_diameter_mm: float = Field(
        0.0, ge=0.0, le=200.0, description="Diameter in mm of the lamp's emitter: a "
        "horizontal disk centred at (0, 0, light_height_mm) emitting equally in every "
        "direction; 0 is a point. The verification, the tolerance report and the fast "
        "renderer's optimiser render it (the paper preset optimises for a point). A lamp of "
        "diameter D blurs the picture by about D z / ((H - z) n).",
    )
    ior: float = Field(1.35, ge=1.05, le=2.5, description="Refractive index of the jelly.")
    extent_mm: tuple[float, float] | None = Field(
        default=None,
        description="Caustic rectangle (width x, height y) in mm, centred at the origin; None "
        "takes the largest rectangle with the target's aspect inside the footprint.",
    )
    picture_outline: OutlineKind = Field(
        "rectangle", description="The picture's outline on the plate: its rectangle, or "
        "round: the ellipse inside the extent (on the hemisphere by default a disk of "
        "0.9 of its radius for line art, 0.8 for a photograph: auto.round_fill), dark "
        "beyond it, showing the picture's middle cut to the extent's aspect (a "
        "rectangle's extent of another aspect stretches the picture).",
    )

    # --- the optimisation ------------------------------------------------------------------
    preset: PresetName = "standard"
    renderer: RendererKind = "fast"
    render_res: int = Field(256, ge=16, le=2048, description="Caustic image, long side, px.")
    heightmap_res: int = Field(256, ge=8, le=2048, description="Final heightmap, long side.")
    upsampling_steps: int = Field(
        3, ge=0, le=6, description="Coarse-to-fine levels after the first; each doubles the res."
    )
    iterations: int = Field(200, ge=0, le=100_000)
    last_level_iterations: int | None = Field(
        None, ge=1, le=100_000, description="Iterations of the last, finest level, the "
        "costliest; the coarser levels share the rest equally. None: every level takes an "
        "equal share. At most iterations.",
    )
    learning_rate: float = Field(0.02, gt=0.0, le=100.0, description="Adam step, mm.")
    level_lr_scale: float = Field(
        0.5, gt=0.0, le=1.0,
        description="Learning rate factor per finer level (0.5 keeps the slope step constant "
        "as the cells halve; 1.0 keeps the step in mm constant, as the poster).",
    )
    final_lr_decay: float = Field(
        0.1, gt=0.0, le=1.0, description="The last level's learning rate falls along a half "
        "cosine to this fraction of its own by its end (1 keeps it constant, as the poster).",
    )
    spp: int = Field(16, ge=1, le=4096, description="Rays per caustic pixel per iteration.")
    smoothing: float | None = Field(
        None, ge=0.0, le=1e12, description="Lambda of the Laplacian term; 0 switches it off, "
        "None chooses it from the target (auto.smoothing_for: 3e7 for line art and text, 1e8 on "
        "the hemisphere, 3e6 "
        "for a photograph)."
    )
    dark_weight: float | None = Field(
        None, ge=0.0, le=100.0, description="Weight of a second image term, the squared "
        "difference of the square roots of caustic and target (unit mean): it makes a dim "
        "haze on a black background cost about what a bright error costs. None chooses it "
        "from the target (auto.resolved_dark_weight: on for line art and text, off for a "
        "photograph); 0 switches it off.",
    )
    haze_weight: float | None = Field(
        None, ge=0.0, le=1000.0, description="Weight of a third image term, the light on "
        "the target's black background times its distance (px) from the nearest lit pixel: "
        "it pulls a haze toward the strokes however far and dim it is. None chooses it from "
        "the target and the shape (auto.resolved_haze_weight: on for line art and text, off "
        "for a photograph); 0 switches it off.",
    )
    whole_plate: bool = Field(
        True, description="The loss sees the whole plate the light can reach (the "
        "footprint and a margin, black beside the picture), so light that lands beside the "
        "picture costs and the picture gets it. Fast renderer only; off: the picture's "
        "rectangle alone.",
    )
    judged_loss: bool | None = Field(
        None, description="The image term scores the render blurred as every reported "
        "figure is (a Gaussian of 1 px of the picture, checks.metrics.JUDGE_BLUR_PX), so the "
        "optimiser makes the top whose caustic, so seen, is the picture. Off: the raw render, "
        "as the poster's Eq. (1). None: on, but off for a tag (a phone reads the code from "
        "the plate as it is, pixel by pixel).",
    )
    low_pass_weight: float | None = Field(
        None, ge=0.0, le=100.0, description="Weight of the squared error of the caustic's "
        "and the target's means over blocks of 8 px (optimize.LOW_PASS_PX), on top of the "
        "per-pixel error: it keeps the light's large-scale balance, which a per-pixel error "
        "barely sees. None chooses it from the target and the shape "
        "(auto.resolved_low_pass_weight: on for a photograph on the box shapes and the "
        "half-cylinder, off on the hemisphere and for line art); 0 "
        "switches it off.",
    )
    plate_weight: float | None = Field(
        None, ge=0.0, le=100.0, description="Weight of the light beside the picture times "
        "its distance (px) from the picture, with whole_plate: it pulls that light toward "
        "the picture. None chooses it (auto.resolved_plate_weight); 0 switches it off.",
    )
    crease: float | None = Field(
        None, ge=0.0, le=1.0, description="Where the smoothing term turns from squared to "
        "linear: a Charbonnier penalty 2 c^2 (sqrt(1 + (L / c)^2) - 1) of each 5-point "
        "Laplacian L (metres, as lambda's term), so the top may crease where the picture "
        "tears (a line's edge against a black background) while small relief stays smooth. "
        "None chooses it (auto.resolved_crease); 0 keeps the poster's squared Laplacian.",
    )
    init: InitKind = "ot"
    mesh_aware: bool = Field(
        True, description="The last coarse-to-fine level renders the flat facets of the "
        "exported mesh (mesh_res) instead of the smooth heightmap, so the optimiser fits the "
        "picture of the jelly that is printed. Fast renderer only.",
    )
    print_aware: bool = Field(
        True, description="The last level renders the top as the printer profile's layers and "
        "finish make it (a differentiable model, see fastrender._printed), so the design is "
        "made for the route. Fast renderer only.",
    )
    max_displacement_mm: float = Field(
        20.0, gt=0.0, le=200.0, description="Heights are clipped to +- this after each step "
        "(and to keep the top 3 mm above the base and inside a curved rim). Line art and text "
        "need the room: text on the default hemisphere, SSIM 0.40 at 12 mm, 0.66 at 20 mm.",
    )
    mesh_res: int = Field(384, ge=16, le=4096, description="Jelly top surface grid, long side.")
    seed: int = Field(0, ge=0, le=2**32 - 1)

    # --- outputs ---------------------------------------------------------------------------
    preview_every: int = Field(10, ge=1, le=100_000)
    checkpoint_every: int = Field(25, ge=1, le=100_000)
    verify_spp: int = Field(64, ge=1, le=65536, description="Rays per pixel of the final render.")
    verify_printed: bool = Field(
        True, description="Also render the top as printed raw and as printed and finished, "
        "from the exported mesh measured on a 0.1 mm grid (about 2 M triangles: seconds).",
    )
    dessert_px: int = Field(
        640, ge=0, le=1920, description="Width in px of dessert.png, a Mitsuba render of the "
        "jelly on its plate under the lamp as a diner sees it (4:3); 0 skips it.",
    )
    mold_wall_mm: float = Field(4.0, ge=3.0, le=50.0)
    # --- an edible tag (worker/engine/tag.py) ----------------------------------------------
    tag: str | None = Field(
        default=None, min_length=1, max_length=400, description="Text of a QR code to put "
        "in the caustic (a URL, an allergen list's address, a short code): alone it is the "
        "whole picture, with a picture it goes beside it. Its error correction, version and "
        "module size are chosen for this jelly, printer and lamp; a text too long for it is "
        "refused, naming the longest that fits. The design reads its own code back.",
    )
    tag_mask: int | None = Field(
        default=None, ge=0, le=7, description="The QR mask pattern (0-7) the tag's code is "
        "drawn with: the same text, version and module size, other modules dark. Empty: "
        "chosen (segno's, or the first that zxing-cpp and OpenCV both read). A mask that "
        "either reader misses drawn perfectly is refused. When a design leaves many modules "
        "faint, its tag summary names the next mask to try.",
    )
    printer: PrinterName = Field(
        "fdm-0.1", description="Printer profile of the master (see printers.py): its layers "
        "and finish are modelled in the design's last level and in its verification.",
    )

    @model_validator(mode="after")
    def _check(self) -> DesignParams:
        resolve_size(self.shape, self.size_mm)  # raises ValueError saying what does not fit
        self._check_budget()
        if self.last_level_iterations is not None and (
                self.last_level_iterations > self.iterations
                or (self.upsampling_steps == 0 and self.last_level_iterations != self.iterations)):
            raise ValueError(
                f"last_level_iterations {self.last_level_iterations} must be at most the "
                f"{self.iterations} iterations (and all of them without upsampling steps)")
        if self.heightmap_res >> self.upsampling_steps < 4:
            raise ValueError(
                f"heightmap_res {self.heightmap_res} with {self.upsampling_steps} upsampling "
                "steps starts below 4 px; use fewer upsampling steps or a larger heightmap"
            )
        return self

    # --- compute budget: what a design costs, so a service can admit it or not ---------------
    # Peak memory is the larger of the optimisation's (rays of an iteration, heightmap cells)
    # and the export's (mesh vertices: the jelly, the mold, the master and their STLs), over
    # a fixed part, or the printed verification's scene (about 2 M triangles) when it runs;
    # fitted to measured peaks (benchmarks/admission.py: a 2048^2 heightmap 1.12 GB, mesh_res
    # 1024 2.46 GB, 4.2 M rays an iteration 0.91 GB, standard 1.05 GB). Beyond the hard
    # limits no machine here copes.
    MAX_RAYS: ClassVar[float] = 1e11
    MAX_MEMORY_GB: ClassVar[float] = 64.0
    MEM_BASE: ClassVar[float] = 0.26e9  # Python, numpy, Mitsuba's libraries
    MEM_PER_RAY: ClassVar[float] = 150.0  # the fast renderer's, one ray of an iteration
    MEM_PER_MITSUBA_RAY: ClassVar[float] = 60.0  # Mitsuba renders in passes
    MEM_PER_CELL: ClassVar[float] = 205.0  # the heightmap's: Adam, the bounds, the terms
    MEM_PER_VERTEX: ClassVar[float] = 2.0e3  # the export's, per vertex of the top's grid
    MEM_PRINTED: ClassVar[float] = 0.8e9  # the printed verification's scenes

    @property
    def budget(self) -> dict[str, float]:
        """rays (optimisation + verification), rays_per_iteration and memory_gb (estimated
        peak)."""
        per_it = float(self.render_res) ** 2 * self.spp
        verify = float(self.render_res) ** 2 * self.verify_spp
        per_ray = self.MEM_PER_RAY if self.renderer == "fast" else self.MEM_PER_MITSUBA_RAY
        optimise = per_it * per_ray + float(self.heightmap_res) ** 2 * self.MEM_PER_CELL
        export = float(self.mesh_res) ** 2 * self.MEM_PER_VERTEX
        printed = self.MEM_PRINTED if self.verify_printed else 0.0
        memory = self.MEM_BASE + max(optimise, verify * self.MEM_PER_MITSUBA_RAY, export,
                                     printed)
        return {"rays": per_it * self.iterations + verify, "rays_per_iteration": per_it,
                "memory_gb": round(memory / 1e9, 2)}

    def _check_budget(self) -> None:
        b = self.budget
        if b["rays"] > self.MAX_RAYS or b["memory_gb"] > self.MAX_MEMORY_GB:
            raise ValueError(
                f"the design's compute budget is too large ({b['rays']:.3g} rays, about "
                f"{b['memory_gb']:g} GB; at most {self.MAX_RAYS:.3g} rays and "
                f"{self.MAX_MEMORY_GB:g} GB): use fewer iterations, rays per pixel (spp, "
                "verify_spp) or a smaller render_res / mesh_res")

    @classmethod
    def from_preset(cls, name: str, **overrides: object) -> DesignParams:
        """A preset's parameters for its shape (``PRESETS``, then ``PRESETS_BY_SHAPE``) with
        the given fields replaced (None values are ignored)."""
        if name not in PRESETS:
            raise ValueError(f"unknown preset {name!r}; choose one of {', '.join(PRESETS)}")
        given = {k: v for k, v in overrides.items() if v is not None}
        shape = given.get("shape", cls.model_fields["shape"].default)
        data = {**PRESETS[name], **PRESETS_BY_SHAPE.get(name, {}).get(str(shape), {}), **given}
        return cls(preset=name, **data)  # type: ignore[arg-type]


# Presets are data. `paper` is the poster's settings; see README "Units" for how the
# poster's numbers (lr 3e-5, lambda 1e7 in Mitsuba scene units) map onto millimetres.
PRESETS: dict[str, dict[str, object]] = {
    "draft": dict(
        renderer="fast", render_res=64, heightmap_res=64, upsampling_steps=2, iterations=40,
        learning_rate=0.05, spp=4, smoothing=None, init="ot", mesh_res=96, verify_spp=8,
        preview_every=10, checkpoint_every=20, verify_printed=False, dessert_px=160,
    ),
    "standard": dict(
        renderer="fast", render_res=256, heightmap_res=256, upsampling_steps=3, iterations=600,
        learning_rate=0.05, spp=16, smoothing=None, init="ot", mesh_res=512, verify_spp=64,
        preview_every=10, checkpoint_every=25,
    ),
    # fine is standard with a third more iterations at every level, within 30 s on two
    # cores: sharper than standard on the unseen pictures but the ring, whose haze the
    # optimiser cannot see (benchmarks/results-speed/README.md, "fine"). 1000 iterations of
    # 24 rays give a little more in about twice the time: --iterations 1000 --spp 24.
    "fine": dict(
        renderer="fast", render_res=256, heightmap_res=256, upsampling_steps=3, iterations=800,
        learning_rate=0.05, spp=16, smoothing=None, init="ot", mesh_res=512, verify_spp=64,
        preview_every=10, checkpoint_every=25,
    ),
    "paper": dict(
        renderer="mitsuba", render_res=256, heightmap_res=256, upsampling_steps=3,
        iterations=1000, learning_rate=0.03, level_lr_scale=1.0, final_lr_decay=1.0, spp=256,
        smoothing=1.0e7, crease=0.0, judged_loss=False,
        init="flat", mesh_res=256, verify_spp=256, preview_every=10, checkpoint_every=25,
    ),
}

# The cube, the prism and the half-cylinder take a finer last heightmap over one more
# coarse-to-fine level (32 .. 512 px, not 32 .. 256), in the same time: sharper as exported
# and as printed. The hemisphere keeps 256, where its ring lost (results-plate/levels.md).
_FINER_TOPS = ("cube", "rectangular_prism", "half_cylinder")
PRESETS_BY_SHAPE: dict[str, dict[str, dict[str, object]]] = {
    name: {shape: dict(heightmap_res=512, upsampling_steps=4) for shape in _FINER_TOPS}
    for name in ("standard", "fine")
}
