"""The recipe's refractive index follows its sugar (ICUMSA table), and its steps follow the
route."""

from __future__ import annotations

import numpy as np
import pytest

from worker.engine.fabrication.recipe import (
    AGAR_PCT,
    ICUMSA_BRIX,
    ICUMSA_N,
    MAX_BRIX,
    brix_for_ior,
    check_ior,
    density_g_per_ml,
    ior_for_brix,
    ior_for_sugar,
    ior_range,
    recipe,
    recipe_markdown,
    sugar_for_ior,
)
from worker.engine.fabrication.route import silicone_amounts


def icumsa_polynomial_brix(n: float) -> float:
    """The published polynomial fit to the ICUMSA table (Brix from n_D at 20 C): an
    independent check of the table's values (it agrees with the table to ~0.02 Brix)."""
    return ((((11758.74 * n - 88885.21) * n + 270177.93) * n - 413145.80) * n
            + 318417.95) * n - 99127.4536


def test_table_points_and_the_polynomial() -> None:
    for b, n in zip(ICUMSA_BRIX, ICUMSA_N):
        assert ior_for_brix(b) == pytest.approx(n, abs=1e-12), "the interpolant is the table"
        assert icumsa_polynomial_brix(n) == pytest.approx(b, abs=0.03)
    # reference points: water 1.33299 (ICUMSA), 20 Brix 1.36384, 50 Brix 1.42009
    assert ior_for_brix(0.0) == pytest.approx(1.33299)
    assert ior_for_brix(20.0) == pytest.approx(1.36384)
    assert ior_for_brix(50.0) == pytest.approx(1.42009)
    # between the points the curve stays with the polynomial fit
    for b in (2.5, 12.5, 33.3, 61.0):
        assert icumsa_polynomial_brix(ior_for_brix(b)) == pytest.approx(b, abs=0.05)


def test_monotone_and_round_trips() -> None:
    b = np.linspace(0.0, 85.0, 341)
    n = np.array([ior_for_brix(x) for x in b])
    assert np.all(np.diff(n) > 0), "more sugar, higher index"
    for x in (0.0, 0.7, 11.4, 40.0, 64.9, 85.0):
        assert brix_for_ior(ior_for_brix(x)) == pytest.approx(x, abs=1e-7)
    s = np.linspace(0.0, MAX_BRIX - AGAR_PCT, 50)
    ns = [ior_for_sugar(x) for x in s]
    assert np.all(np.diff(ns) > 0)
    for x in s:
        assert sugar_for_ior(ior_for_sugar(x)) == pytest.approx(x, abs=1e-6)
    # the agar's own share: a jelly without sugar is above water, by about 0.005
    assert ior_for_sugar(0.0) - ICUMSA_N[0] == pytest.approx(0.0049, abs=0.0005)


def test_impossible_ior_raises_with_the_range() -> None:
    lo, hi = ior_range()
    assert lo == pytest.approx(1.3378, abs=2e-4) and hi == pytest.approx(1.4535, abs=2e-4)
    check_ior(1.35)
    check_ior(lo)
    check_ior(hi)
    for bad in (1.30, 1.333, 1.46, 1.5, 2.0, float("nan")):
        with pytest.raises(ValueError, match=r"1\.338 and 1\.453"):
            check_ior(bad)
        with pytest.raises(ValueError):
            sugar_for_ior(bad)
    with pytest.raises(ValueError):
        ior_for_sugar(70.0)


def test_recipe_for_an_ior_agrees_with_it() -> None:
    for ior in (1.34, 1.35, 1.40, 1.45):
        r = recipe(300.0, ior=ior)
        brix = 100.0 * (r["sugar_g"] + r["agar_g"]) / r["total_g"]
        assert ior_for_brix(brix) == pytest.approx(ior, abs=0.001), "the amounts give the ior"
        assert r["brix"] == pytest.approx(brix, abs=0.15), "the refractometer target"
        assert r["water_ml"] + r["sugar_g"] + r["agar_g"] == pytest.approx(r["total_g"], abs=1.5)
        assert r["total_g"] == pytest.approx(330.0 * density_g_per_ml(r["brix"]), rel=0.01)
    assert recipe(300.0, ior=1.35)["sugar_g"] < recipe(300.0)["sugar_g"], \
        "ior 1.35 needs less sugar than the poster's batch (1.357)"
    assert recipe(300.0)["ior"] == pytest.approx(1.3572, abs=5e-4)
    with pytest.raises(ValueError, match="ior"):
        recipe(300.0, ior=1.6)


def test_recipe_markdown_follows_the_route() -> None:
    sil = silicone_amounts(480.0)
    assert sil["part_a_g"] / sil["part_b_g"] == pytest.approx(10.0, rel=0.02), "10A:1B"
    assert sil["mass_g"] == pytest.approx(480.0 * 1.22, abs=1)
    text = recipe_markdown(recipe(294.5, ior=1.36), silicone=sil).lower()
    for needle in ("platinum", "food-grade", f"{sil['part_a_g']:g} g part a", "85-95 c",
                   "55-65 c", "45-50 c", "refractometer", "brix", "care of the mold",
                   "level", "brim", "demould", "30 cm", "caustic"):
        assert needle in text, needle
    assert f"{recipe(294.5, ior=1.36)['total_g']:g} g" in text, "the mass to top up to"


def test_recipe_glues_a_split_master_before_the_finish() -> None:
    sil = silicone_amounts(480.0)
    whole = recipe_markdown(recipe(294.5, ior=1.36), silicone=sil).lower()
    split = recipe_markdown(recipe(294.5, ior=1.36), silicone=sil, split_master=True).lower()
    assert "two halves" not in whole and "two halves" in split
    assert split.index("two halves") < split.index("level the master's top"), \
        "glued before the coat levels the seam"
