"""What a design costs before it runs: seconds, peak memory and stored bytes, from its plan.

``estimate(plan)`` counts every parameter that costs: the heightmap's cells at each
coarse-to-fine level and the iterations (``eta.stage_estimates``), the rays of an iteration
and of each check, the mesh's vertices, the checkpoints written (``checkpoint_every``), the
dessert's pixels. A service admits a job by it (``app/api/routes/jobs.py``);
``benchmarks/admission.py`` holds it to the measured time, peak RSS and files. Mitsuba-free.
"""

from __future__ import annotations

from dataclasses import dataclass

from .eta import stage_estimates
from .optimize import level_resolutions
from .plan import Plan

PROCESS_S = 0.6  # the work horse's Python, numpy and Mitsuba imports, before the stages
CHECKPOINT_BYTES_PER_CELL = 8.0  # checkpoint.npz: the heightmap as float64
CHECKPOINT_S_PER_BYTE = 5.0e-10  # written through a temporary file and a rename (~2 GB/s)
# the files a job keeps (worker/engine/files.py): STLs of the jelly, mold and master (about
# 100 bytes a vertex each), heightmap.npy / .png and checkpoint.npz (13 bytes a cell), the
# caustic pictures and caustic.npy (10 bytes a pixel of the render), reports
STORED_BASE = 0.3e6
STORED_PER_VERTEX = 300.0
STORED_PER_CELL = 13.0
STORED_PER_PIXEL = 10.0


@dataclass(frozen=True)
class Cost:
    seconds: float  # on an idle 2-core machine
    memory_bytes: float  # peak resident set
    stored_bytes: float  # the files the job keeps (before the storage's gzip)
    stages: dict[str, float]  # seconds per stage


def estimate(p: Plan) -> Cost:
    prm = p.params
    stages = {"process": PROCESS_S, **stage_estimates(p)}
    ny, nx = level_resolutions(p.shape, prm)[-1]
    cells = float(ny * nx)
    writes = prm.iterations // prm.checkpoint_every + 1
    stages["checkpoints"] = writes * cells * CHECKPOINT_BYTES_PER_CELL * CHECKPOINT_S_PER_BYTE
    stored = (STORED_BASE + STORED_PER_VERTEX * prm.mesh_res**2 + STORED_PER_CELL * cells
              + STORED_PER_PIXEL * p.image_hw[0] * p.image_hw[1])
    return Cost(seconds=sum(stages.values()), memory_bytes=prm.budget["memory_gb"] * 1e9,
                stored_bytes=stored, stages=stages)
