"""The admission estimate counts every parameter that costs time, memory or storage (issue
24: the old budget counted rays and memory only, so a 2048^2 heightmap at 100000 iterations
was admitted as a 5-minute job and ran for 12 h). Mitsuba-free, as the API that uses it."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from worker.engine.params import DesignParams
from worker.engine.pipeline.cost import estimate
from worker.engine.pipeline.plan import plan

ROOT = Path(__file__).resolve().parents[3]
TARGET = np.pad(np.ones((48, 48)), 8) * 0.9 + 0.05


def _cost(**fields):
    return estimate(plan(TARGET, DesignParams.from_preset("draft", **fields)))


@pytest.mark.parametrize("field, low, high, grows", [
    ("heightmap_res", 64, 1024, ("seconds", "memory_bytes", "stored_bytes")),
    ("iterations", 40, 4000, ("seconds",)),
    ("mesh_res", 96, 2048, ("seconds", "memory_bytes", "stored_bytes")),
    ("render_res", 64, 512, ("seconds", "memory_bytes")),
    ("spp", 1, 64, ("seconds", "memory_bytes")),
    ("verify_spp", 8, 1024, ("seconds",)),
    ("dessert_px", 0, 1920, ("seconds",)),
])
def test_every_parameter_counts(field, low, high, grows):
    fixed = {"upsampling_steps": 0} if field == "heightmap_res" else {}
    a, b = _cost(**fixed, **{field: low}), _cost(**fixed, **{field: high})
    for what in grows:
        assert getattr(b, what) > getattr(a, what) * 1.05, (field, what, a, b)


def test_fewer_levels_cost_more_than_more_levels():
    # the same final heightmap: without upsampling every iteration runs at full size
    flat = _cost(heightmap_res=1024, upsampling_steps=0, iterations=400)
    levels = _cost(heightmap_res=1024, upsampling_steps=4, iterations=400)
    assert flat.stages["optimize"] > 2.5 * levels.stages["optimize"]


def test_checkpoint_every_iteration_costs():
    rare = _cost(heightmap_res=2048, upsampling_steps=0, iterations=2000, checkpoint_every=100)
    each = _cost(heightmap_res=2048, upsampling_steps=0, iterations=2000, checkpoint_every=1)
    # 2000 writes of a 2048^2 float64 heightmap (34 MB each) against 21
    assert each.stages["checkpoints"] > 50 * rare.stages["checkpoints"]
    assert each.seconds > rare.seconds


def test_the_issues_attack_forms_are_costed_as_they_ran():
    hours = _cost(heightmap_res=2048, upsampling_steps=0, iterations=100_000, render_res=64,
                  spp=1)
    # it ran about 12 h on a loaded machine (issue 24); idle, its iteration takes 0.14 s
    # (benchmarks/results-security/admission-idle-2026-12-24.json, big-heightmap): 3.9 h
    assert hours.seconds > 3.5 * 3600
    big = DesignParams.from_preset("standard", mesh_res=2048)
    assert big.budget["memory_gb"] > 7.0  # it peaked at 8.7 GB (issue 24), not 5.8 GB
    assert estimate(plan(TARGET, big)).stored_bytes > 1.0e9  # 1.26 GB of STLs


def test_estimate_needs_no_mitsuba():
    """The API estimates with it and never imports Mitsuba: a fresh process shows it (this
    one may have imported Mitsuba for other tests)."""
    code = ("import sys, numpy as np\n"
            "from worker.engine.pipeline.cost import estimate\n"
            "from worker.engine.params import DesignParams\n"
            "from worker.engine.pipeline.plan import plan\n"
            "estimate(plan(np.full((64, 64), 0.5), DesignParams.from_preset('standard')))\n"
            "print(sorted(m for m in sys.modules if m.startswith(('mitsuba', 'drjit'))))")
    out = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True,
                         text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == "[]"
