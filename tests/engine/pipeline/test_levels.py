"""The coarse-to-fine levels' iterations (``optimize.level_starts``): equal shares by
default, or a last level of ``last_level_iterations`` and the coarser ones sharing the
rest; the optimiser runs them as counted. Mitsuba-free but the last test."""

from __future__ import annotations

import numpy as np
import pytest

from worker.engine.params import DesignParams
from worker.engine.pipeline.cost import estimate
from worker.engine.pipeline.optimize import level_iterations, level_of, level_starts
from worker.engine.pipeline.plan import plan


def _spans(prm: DesignParams) -> list[range]:
    return [level_iterations(k, prm) for k in range(prm.upsampling_steps + 1)]


@pytest.mark.parametrize("iterations, steps, last, lengths", [
    (600, 3, None, [150, 150, 150, 150]),
    (601, 3, None, [151, 151, 151, 148]),
    (600, 1, 150, [450, 150]),
    (600, 3, 150, [150, 150, 150, 150]),
    (600, 2, 100, [250, 250, 100]),
    (601, 2, 100, [251, 250, 100]),
    (600, 1, 600, [0, 600]),
    (40, 0, 40, [40]),
])
def test_each_iteration_belongs_to_one_level_and_the_last_takes_its_share(
        iterations, steps, last, lengths):
    prm = DesignParams.from_preset("standard", iterations=iterations, upsampling_steps=steps,
                                   last_level_iterations=last)
    spans = _spans(prm)
    assert [len(s) for s in spans] == lengths
    assert level_starts(prm)[-1] == iterations
    covered = [i for s in spans for i in s]
    assert covered == list(range(iterations))  # in order, each once
    for k, s in enumerate(spans):
        assert all(level_of(i, prm) == k for i in s)


@pytest.mark.parametrize("fields, says", [
    (dict(iterations=100, last_level_iterations=150), "at most the 100 iterations"),
    (dict(iterations=100, upsampling_steps=0, last_level_iterations=50),
     "all of them without upsampling steps"),
])
def test_a_last_level_longer_than_the_design_is_refused(fields, says):
    with pytest.raises(ValueError, match=says):
        DesignParams.from_preset("standard", **fields)


def test_a_short_last_level_costs_less_time():
    """The admission estimate counts the levels as the optimiser runs them: the same 600
    iterations with only 150 at the last, costliest level cost less than 300 there."""
    target = np.pad(np.ones((48, 48)), 8) * 0.9 + 0.05
    even = DesignParams.from_preset("standard", upsampling_steps=1)
    short = even.model_copy(update={"last_level_iterations": 150})
    a, b = estimate(plan(target, even)), estimate(plan(target, short))
    assert b.stages["optimize"] < 0.8 * a.stages["optimize"], (a.stages, b.stages)


def test_the_optimiser_runs_the_levels_as_counted():
    """A design of 30 iterations whose last level takes 6: its steps report level 0 for the
    first 24 and level 1 for the last 6."""
    from worker.engine.design import make_renderer
    from worker.engine.pipeline.optimize import State, level_resolutions, optimize

    prm = DesignParams.from_preset(
        "draft", shape="cube", render_res=32, heightmap_res=32, upsampling_steps=1,
        iterations=30, last_level_iterations=6, spp=2, mesh_res=64, init="flat")
    y, x = np.mgrid[0:32, 0:32] / 31 - 0.5
    p = plan(np.clip(1 - np.abs(np.hypot(x, y) - 0.28) / 0.07, 0, 1) + 0.05, prm)
    levels: list[int] = []
    st = optimize(make_renderer(p), p.target, p.shape, prm,
                  State(np.zeros(level_resolutions(p.shape, prm)[0])),
                  on_step=lambda s: levels.append(s.level))
    assert levels == [0] * 24 + [1] * 6
    assert st.heightmap.shape == level_resolutions(p.shape, prm)[-1]
