"""The jelly recipe: amounts for the mold's volume, sugar for the design's refractive index,
and the kitchen steps of the route (silicone mold, hot pour; or the printed mold, cool pour).

Where the figures come from
---------------------------
- The poster's batch: 12 g agar and 45 g granulated sugar in 300 ml water, boiled until
  dissolved, about 300 ml of jelly. ``recipe(volume_ml)`` without an ``ior`` scales it.
- Refractive index of sucrose solutions at 20 C, 589 nm, against Brix (% sucrose by mass):
  the ICUMSA table (ICUMSA Methods Book, SPS-3, 1974 values reprinted in refractometer
  manuals such as ATAGO's), every 5 Brix from 0 to 85. Cross-checked here against the
  published polynomial fit to that table (Bx = 11758.74 n^5 - 88885.21 n^4 + 270177.93 n^3
  - 413145.80 n^2 + 318417.95 n - 99127.4536): they agree to 0.02 Brix at every point.
  Between the points the index is a monotone cubic (PCHIP) through them.
- Density of sucrose solutions at 20 C against Brix (NBS Circular 440 / ICUMSA tables); they
  agree with the NBS polynomial for Brix from specific gravity to 0.03 Brix up to 40 Brix.
- Agar: the poster's dose, 12 g in its 357 g batch, 3.36 % by mass. Agar counts in a
  refractometer like dissolved sugar: the specific refractive increment of neutral
  polysaccharides (about 0.15 ml/g, e.g. dextran) is that of sucrose (about 0.14 ml/g at low
  concentration) to within 10 %, so the jelly's index is the table's at Brix = sugar % +
  agar %, to about +-0.0005 for the agar's share (its +0.005). A refractometer reads that
  same total.
- The range: no sugar gives the agar's own 1.338; the most sugar is 65 % of the jelly's mass
  in all (Brix 65, n = 1.4535), just under sucrose's solubility at 20 C (about 67 %), as in
  firm jellies and jams; more crystallises in the mold.
- Temperatures: agar sets at about 32-40 C and melts again only at about 85 C; PLA softens
  at 55-65 C (its glass transition), PETG at about 80 C. Platinum silicone such as
  Smooth-Sil 940 takes up to 204 C (Smooth-On: baking moulds), so boiling agar is fine.
"""

from __future__ import annotations

import math

import numpy as np
from scipy.interpolate import PchipInterpolator
from scipy.optimize import brentq

BATCH_ML = 300.0
BATCH_AGAR_G = 12.0
BATCH_SUGAR_G = 45.0
BATCH_WATER_ML = 300.0

# ICUMSA: refractive index n_D at 20 C of sucrose solutions, Brix 0, 5, ..., 85
ICUMSA_BRIX = np.arange(0.0, 90.0, 5.0)
ICUMSA_N = np.array([1.33299, 1.34026, 1.34783, 1.35568, 1.36384, 1.37233, 1.38115, 1.39032,
                     1.39986, 1.40978, 1.42009, 1.43080, 1.44193, 1.45348, 1.46546, 1.47787,
                     1.49071, 1.50398])
# density g/ml at 20 C of sucrose solutions, Brix 0, 5, ..., 70
DENSITY_BRIX = np.arange(0.0, 75.0, 5.0)
DENSITY_G_PER_ML = np.array([0.99820, 1.01785, 1.03814, 1.05916, 1.08096, 1.10356, 1.12698,
                             1.15128, 1.17648, 1.20259, 1.22966, 1.25769, 1.28673, 1.31677,
                             1.34783])
AGAR_PCT = 100.0 * BATCH_AGAR_G / (BATCH_WATER_ML + BATCH_SUGAR_G + BATCH_AGAR_G)  # 3.36 %
MAX_BRIX = 65.0
EXTRA = 0.10  # make 10 % more than the mold holds: the pot, the jug and the refractometer

_n_of_brix = PchipInterpolator(ICUMSA_BRIX, ICUMSA_N)
_rho_of_brix = PchipInterpolator(DENSITY_BRIX, DENSITY_G_PER_ML)


def ior_for_brix(brix: float) -> float:
    """Refractive index (20 C, 589 nm) of a sucrose solution of ``brix`` % by mass."""
    b = float(brix)
    if not (math.isfinite(b) and 0.0 <= b <= 85.0):
        raise ValueError(f"Brix must be between 0 and 85 %, got {brix!r}")
    return float(_n_of_brix(b))


def brix_for_ior(ior: float) -> float:
    """The Brix (refractometric dry substance, %) whose index is ``ior``: the inverse of
    :func:`ior_for_brix`."""
    n = float(ior)
    if not (math.isfinite(n) and ICUMSA_N[0] <= n <= ICUMSA_N[-1]):
        raise ValueError(f"ior {ior!r} is outside the sucrose table "
                         f"({ICUMSA_N[0]:.4f}-{ICUMSA_N[-1]:.4f})")
    if n == ICUMSA_N[0]:
        return 0.0
    return float(brentq(lambda b: _n_of_brix(b) - n, 0.0, 85.0, xtol=1e-10))


def ior_for_sugar(sugar_pct: float, agar_pct: float = AGAR_PCT) -> float:
    """The jelly's refractive index for ``sugar_pct`` sucrose and ``agar_pct`` agar, both % of
    the jelly's mass (the agar counted as sugar; see the module's notes)."""
    s, a = float(sugar_pct), float(agar_pct)
    if not (math.isfinite(s) and s >= 0.0 and math.isfinite(a) and a >= 0.0):
        raise ValueError("sugar and agar must be non-negative % by mass")
    if s + a > MAX_BRIX:
        raise ValueError(f"sugar + agar {s + a:.1f} % is over {MAX_BRIX:g} %: the sugar "
                         "would crystallise")
    return ior_for_brix(s + a)


def ior_range(agar_pct: float = AGAR_PCT) -> tuple[float, float]:
    """(lowest, highest) refractive index an agar-sugar jelly reaches."""
    return ior_for_brix(agar_pct), ior_for_brix(MAX_BRIX)


def check_ior(ior: float, agar_pct: float = AGAR_PCT) -> None:
    """Raise ValueError unless an agar-sugar jelly can have refractive index ``ior``."""
    lo, hi = ior_range(agar_pct)
    n = float(ior)
    if not (math.isfinite(n) and lo - 1e-9 <= n <= hi + 1e-9):
        raise ValueError(
            f"no agar-sugar jelly has refractive index {ior!r}: it ranges from {lo:.4f} "
            f"(agar and water, no sugar) to {hi:.4f} ({MAX_BRIX:g} % sugar and agar, the "
            f"most that stays dissolved); choose an ior between {lo:.3f} and {hi:.3f}")


def sugar_for_ior(ior: float, agar_pct: float = AGAR_PCT) -> float:
    """Sugar, % of the jelly's mass, that gives refractive index ``ior`` with ``agar_pct``
    agar. Raises ValueError (with the possible range) for an ior no such jelly has."""
    check_ior(ior, agar_pct)
    return max(0.0, brix_for_ior(ior) - agar_pct)


def density_g_per_ml(brix: float) -> float:
    """Density at 20 C of a sucrose solution (and, closely, the jelly) of ``brix`` %."""
    return float(_rho_of_brix(min(max(float(brix), 0.0), 70.0)))


def _round_to(value: float, step: float) -> float:
    """``value`` to the nearest multiple of ``step``, halves up (22.5 g -> 23 g), at least one."""
    return round(max(1.0, math.floor(value / step + 0.5)) * step, 6)


def recipe(volume_ml: float, ior: float | None = None) -> dict:
    """Amounts for ``volume_ml`` of jelly.

    Without ``ior``: the poster's batch scaled (agar 0.1 g, sugar 1 g, water 5 ml) and the
    index it gives. With ``ior``: the sugar that gives it, for the volume plus 10 % (the
    pot and the jug), with the Brix to read on a refractometer and the mass the pot's
    contents must have after boiling (top up with hot water to it).
    """
    v = float(volume_ml)
    if not (math.isfinite(v) and v > 0.0):
        raise ValueError(f"jelly volume must be a positive number of ml, got {volume_ml!r}")
    if ior is None:
        scale = v / BATCH_ML
        agar, sugar = BATCH_AGAR_G * scale, BATCH_SUGAR_G * scale
        water = BATCH_WATER_ML * scale
        brix = 100.0 * (agar + sugar) / (agar + sugar + water)
        return {
            "volume_ml": round(v, 1),
            "scale": scale,
            "agar_g": _round_to(agar, 0.1),
            "sugar_g": _round_to(sugar, 1.0),
            "water_ml": _round_to(water, 5.0),
            "brix": round(brix, 1),
            "ior": round(ior_for_brix(brix), 4),
            "source": "the poster's batch",
        }
    sugar_pct = sugar_for_ior(ior)
    brix = sugar_pct + AGAR_PCT
    rho = density_g_per_ml(brix)
    make_ml = v * (1.0 + EXTRA)
    total = make_ml * rho
    agar = total * AGAR_PCT / 100.0
    sugar = total * sugar_pct / 100.0
    water = total - agar - sugar
    return {
        "volume_ml": round(v, 1),
        "make_ml": round(make_ml, 0),
        "scale": make_ml / BATCH_ML,
        "agar_g": _round_to(agar, 0.1),
        "sugar_g": round(sugar, 0),
        "water_ml": round(water, 0),
        "total_g": round(total, 0),
        "brix": round(brix, 1),
        "ior": round(float(ior), 4),
        "density_g_per_ml": round(rho, 4),
        "source": "ICUMSA sucrose table, 20 C, 589 nm; agar counted as sugar",
    }


def lamp_blur_mm(lamp_diameter_mm: float, light_height_mm: float, jelly_height_mm: float,
                 ior: float) -> float:
    """How far a lamp of diameter D at height H blurs the picture on the plate through a
    jelly z tall of index n: about D z / ((H - z) n) mm (the lamp's disk seen through the
    jelly's top, imaged z below it). The same factor times a lamp's sideways error is how
    far the picture moves (the other way)."""
    H, z, n = float(light_height_mm), float(jelly_height_mm), float(ior)
    if not (H > z > 0 and n > 0):
        raise ValueError("the lamp must hang above the jelly's top (light height > jelly "
                         "height > 0) and the ior be positive")
    return float(lamp_diameter_mm) * z / ((H - z) * n)


GUIDE_LAMPS_MM = (10.0, 20.0, 30.0)  # the larger lamps the guidance gives hanging heights for


def perfect_jelly_lamp_mm(target: np.ndarray, extent_mm: tuple[float, float],
                          light_height_mm: float, jelly_height_mm: float, ior: float,
                          keep: float = 0.9, max_mm: float = 50.0) -> float:
    """The largest lamp (mm, to 0.1) under which even a perfect jelly's picture keeps
    correlation ``keep`` with ``target``: the target blurred by a disk of the lamp's blur
    (``lamp_blur_mm``) on the plate, judged as every figure is (``metrics.judged``: blurred
    1 px more). ``target`` is (H, W) over ``extent_mm``; ``max_mm``
    when even that lamp keeps it. An upper bound for a design made for a point: its own
    picture is not perfect (the tolerance report measures the real one)."""
    from ..checks.metrics import judged  # scikit-image: not for the API's import of plan

    t = np.asarray(target, np.float64)
    h, w = t.shape
    px = 0.5 * (float(extent_mm[0]) / w + float(extent_mm[1]) / h)
    shape = (2 * h, 2 * w)  # zero-padded: the plate is dark beyond the extent
    ft = np.fft.rfft2(t, s=shape)
    yy, xx = np.mgrid[0:shape[0], 0:shape[1]]
    yy, xx = np.minimum(yy, shape[0] - yy), np.minimum(xx, shape[1] - xx)  # wrapped offsets
    rho = np.hypot(xx, yy)

    def corr(d_mm: float) -> float:
        r = 0.5 * lamp_blur_mm(d_mm, light_height_mm, jelly_height_mm, ior) / px
        disk = (rho <= max(r, 0.0)).astype(np.float64)
        b = judged(np.fft.irfft2(ft * np.fft.rfft2(disk / disk.sum()), s=shape)[:h, :w])
        a, c = t - t.mean(), b - b.mean()
        den = math.sqrt(float((a * a).sum() * (c * c).sum()))
        return float((a * c).sum() / den) if den > 0 else 1.0

    if corr(max_mm) >= keep:
        return max_mm
    lo, hi = 0.0, max_mm
    while hi - lo > 0.05:
        mid = 0.5 * (lo + hi)
        lo, hi = (mid, hi) if corr(mid) >= keep else (lo, mid)
    return round(lo, 1)


def lamp_guidance(light_height_mm: float, jelly_height_mm: float, ior: float,
                  lamp_diameter_mm: float = 0.0, tolerance: dict | None = None,
                  target: np.ndarray | None = None,
                  extent_mm: tuple[float, float] | None = None) -> dict:
    """Which lamp to use and how to hang it, in figures and in plain words (``lines``).

    ``tolerance`` (``verify.tolerance``'s block) gives the measured figures: the range of
    lamps that keep the picture (``smallest_lamp_mm``, ``largest_lamp_mm``), how far it moved
    with the lamp 5 mm off the axis and how it scaled with the lamp 10 % higher or lower;
    without it (or where it lacks a figure) the figures come from ``lamp_blur_mm``'s
    formula. Without a measured range, ``target`` (over ``extent_mm``) gives an estimate of the
    largest lamp (``perfect_jelly_lamp_mm``). A larger lamp D' blurs as little as the design's
    own lamp D (or, for a point design, the largest good one) when it hangs higher in
    proportion, at z + (H - z) D' / D (the formula's blur is kept)."""
    H, z, n, D = float(light_height_mm), float(jelly_height_mm), float(ior), \
        float(lamp_diameter_mm)
    per_mm = lamp_blur_mm(1.0, H, z, n)  # picture shift per mm of sideways lamp error
    cases = {c["case"]: c for c in (tolerance or {}).get("cases", [])}
    off = cases.get("lamp 5 mm off axis")
    shift_per_mm, shift_source = per_mm, "formula"
    if off and "shift_mm" in off:
        shift_per_mm, shift_source = float(np.hypot(*off["shift_mm"])) / 5.0, "measured"
    hi, lo = cases.get("lamp 10% higher"), cases.get("lamp 10% lower")
    if hi and lo and "scale" in hi and "scale" in lo:
        scale_per_cm = abs(hi["scale"] - lo["scale"]) / (0.2 * H) * 10.0 * 100.0  # % per cm
        scale_source = "measured"
    else:
        scale_per_cm = z / ((H - z) ** 2 * n) * 10.0 * 100.0
        scale_source = "formula"
    largest = (tolerance or {}).get("largest_lamp_mm")
    keep = (tolerance or {}).get("keeps_correlation", 0.9)
    lamp_source = "measured" if tolerance is not None else None
    if tolerance is None and target is not None and extent_mm is not None:
        largest = perfect_jelly_lamp_mm(target, extent_mm, H, z, n, keep)
        lamp_source = "perfect-jelly estimate"
    budget = largest if largest else None
    tried = [r["diameter_mm"] for r in (tolerance or {}).get("lamp_sizes", [])]
    upto = "" if not budget else (f"{budget:g} mm or more" if tried and budget >= max(tried)
                                  else f"{budget:g} mm")  # the largest tried keeps it: a bound
    # the blur to keep: the design's own lamp's (it is sharpened for it), else the largest
    # good lamp's at this height
    ref = D if D > 0 else budget
    higher = []
    if ref:
        for d in GUIDE_LAMPS_MM:
            if d > max(ref, budget or 0.0):
                higher.append({"diameter_mm": d,
                               "light_height_mm": round(z + (H - z) * d / ref, -1)})
    lamp_words = (f"a lamp {D:g} mm across" if D > 0 else "a point lamp (the smaller the "
                  "glowing part, the sharper the picture)")
    lines = [f"This jelly was designed for {lamp_words}, hung with its glowing part "
             f"{H:g} mm above the plate ({H - z:.0f} mm above the jelly's top)."]
    if D > 0:
        lines.append(f"That lamp blurs the picture by about {lamp_blur_mm(D, H, z, n):.1f} mm.")
    smallest = (tolerance or {}).get("smallest_lamp_mm")
    if lamp_source == "perfect-jelly estimate" and D > 0:
        lines.append(f"Use a lamp about {D:g} mm across, the size the jelly was designed for: "
                     "it is sharpened for that lamp's blur, so a much smaller one shows its "
                     "edges too hard and a larger one blurs it.")
    elif lamp_source == "perfect-jelly estimate" and budget:
        lines.append(f"Use a lamp whose glowing part is at most {budget:g} mm across (a bare "
                     "LED or a phone torch is 2-5 mm; a frosted bulb is 50 mm or more): "
                     "beyond that even a perfect jelly's picture would fall below "
                     f"correlation {keep:g} with yours.")
    elif budget and smallest:
        lines.append(f"Use a lamp whose glowing part is {smallest:g} to {upto} across: "
                     f"the jelly is sharpened for a {D:g} mm lamp, and a much smaller one "
                     f"shows its edges too hard; in that range the picture keeps correlation "
                     f"{keep:g} with yours.")
    elif budget:
        lines.append((f"Any lamp up to {upto} across keeps" if upto != f"{budget:g} mm" else
                      f"Use a lamp whose glowing part is at most {budget:g} mm across (a bare "
                      "LED or a phone torch is 2-5 mm; a frosted bulb is 50 mm or more); up "
                      "to that the picture keeps")
                     + f" correlation {keep:g} with yours.")
    elif largest is None and tolerance is not None:
        lines.append(f"Even a point lamp keeps correlation below {keep:g}: use the smallest "
                     "lamp you have (a bare LED or a phone torch).")
    lines.append(f"Centre the lamp over the jelly: each mm it is off to one side moves the "
                 f"picture about {shift_per_mm:.2f} mm the other way.")
    lines.append(f"Hang it at the height given: each cm higher or lower makes the picture "
                 f"about {scale_per_cm:.1f} % smaller or larger.")
    if higher:
        lines.append("A larger lamp must hang higher to blur no more: "
                     + ", ".join(f"{h['diameter_mm']:g} mm across at {h['light_height_mm']:g} "
                                 "mm" for h in higher)
                     + ". The jelly is shaped for its own height, so hung higher the picture "
                     "also grows smaller and softer: for such a lamp, design the jelly again "
                     "with that light height and lamp diameter.")
    return {"lamp_diameter_mm": D, "light_height_mm": H, "jelly_height_mm": round(z, 1),
            "blur_mm": round(lamp_blur_mm(D, H, z, n), 2),
            "blur_mm_per_mm_of_lamp": round(per_mm, 4),
            "largest_lamp_mm": largest, "smallest_lamp_mm": smallest,
            "lamp_source": lamp_source,
            "shift_mm_per_mm_off_axis": round(shift_per_mm, 3), "shift_source": shift_source,
            "scale_percent_per_cm_of_height": round(scale_per_cm, 2),
            "scale_source": scale_source,
            "larger_lamps": higher, "lines": lines}


def _fmt(x: float) -> str:
    return f"{x:g}"


def recipe_markdown(r: dict, silicone: dict | None = None, split_master: bool = False,
                    lamp: dict | None = None) -> str:
    """Short, clear steps to make the mold and the jelly and see its caustic, as Markdown.

    ``r``: :func:`recipe`; ``silicone``: the route's ``silicone`` block
    (``route.silicone_amounts``), when the print files were written; ``split_master``: the
    master prints in two halves (the route's ``master`` block has ``parts``); ``lamp``:
    :func:`lamp_guidance`, for a section on the lamp.
    """
    check = (f"{_fmt(r['brix'])} % Brix" + (f" (refractive index {r['ior']:.4f})"
                                            if "ior" in r else ""))
    lines = [
        f"# Caustic jelly ({_fmt(r['volume_ml'])} ml)",
        "",
        "## Ingredients",
        "",
        f"- {_fmt(r['agar_g'])} g agar powder",
        f"- {_fmt(r['sugar_g'])} g granulated sugar",
        f"- {_fmt(r['water_ml'])} ml water",
        "",
        f"The sugar sets how strongly the jelly bends light: this design needs {check}.",
        "",
    ]
    if silicone is not None:
        lines += [
            "## The silicone mold (once; it makes many jellies)",
            "",
            "1. Print master.stl and pour_box.stl with prusaslicer.ini, "
            + ("glue the master's two halves at their cut faces with a thin film of "
               "cyanoacrylate, pressed flush so that no step is left at the seam, "
               if split_master else "")
            + "level the master's top with the finish the print files name, and let it cure "
            "fully (a day).",
            "2. Glue the master base-down on the box floor between the four marks (a thin "
            "film of hot glue under its middle; seal the edge with a bead so no silicone "
            "runs under it).",
            f"3. Weigh out {_fmt(silicone['part_a_g'])} g part A and "
            f"{_fmt(silicone['part_b_g'])} g part B of {silicone['product']} "
            f"({silicone['mix_ratio_by_weight']} by weight; "
            f"{_fmt(silicone['volume_ml'])} ml of mold plus 10 %). Use food-grade "
            "platinum-cure silicone only, gloves that are not latex, and keep it away from "
            "sulphur clays: they stop the cure. Resin masters must be fully post-cured.",
            "4. Mix for 3 minutes, scraping sides and bottom, then pour in one thin stream "
            "into a corner of the box, not onto the master's top, and let it rise over the "
            "master to the fill line.",
            "5. Let it cure as the silicone's bulletin says (Smooth-Sil 940: 24 hours at room "
            "temperature), demould, wash it in hot soapy water, and post-cure it as the "
            "bulletin says for food contact.",
            "",
        ]
    lines += [
        "## The jelly",
        "",
        "1. Wash the mold with warm soapy water and rinse it. Set it cavity up on a level "
        "surface (check with a spirit level or a glass of water).",
        "2. Weigh the empty saucepan. Stir the agar and sugar into the water in it and bring "
        "it to the boil, stirring, until everything is fully dissolved and the liquid is "
        "clear (about 2 minutes of simmering).",
    ]
    if "total_g" in r:
        lines.append(
            f"3. Weigh again and stir in hot water until the contents weigh {_fmt(r['total_g'])} g "
            "(this puts back what boiled off).")
    else:
        lines.append("3. Top up with a little hot water for what boiled off.")
    lines += [
        f"4. Check it: put a drop on a Brix refractometer (one with automatic temperature "
        f"compensation), close the lid, wait a minute for it to cool (it may set; that does "
        f"not change the reading) and read it against the light: it should read "
        f"{_fmt(r['brix'])} % (+-0.5). Low: simmer a minute more; high: add a spoon of hot "
        "water; check again.",
        "5. Silicone mold: pour hot (85-95 C, just off the boil) and fill it right to the "
        "brim, so the free surface, which becomes the jelly's flat base, is flat and level "
        "with the top. Printed mold (mold.stl): never pour hot agar into it: PLA softens at "
        "55-65 C and PETG at about 80 C, and the mold warps. Let the agar cool, stirring, to "
        "45-50 C (it sets at about 35-40 C), then pour at once and fill to the brim.",
        "6. Let it set undisturbed: about 30 minutes at room temperature, or longer in the "
        "fridge.",
        "7. Demould: peel the silicone back from the edge all round and push the jelly out "
        "from below (for the printed mold: loosen the edge, put a flat plate on top of the "
        "mold, turn both over and lift the mold off).",
        "8. Serve on a plate with the flat base down, in a dark room, under a single small "
        "bright lamp (a bare LED or a phone torch) about 30 cm above the jelly, at the "
        "height the design names; the caustic picture appears on the plate."
        + (" See The lamp below." if lamp else ""),
        "",
        *(["## The lamp", "", *[f"- {line}" for line in lamp["lines"]], ""] if lamp else []),
        "## Care of the mold",
        "",
        "- Wash the silicone mold in warm soapy water (or the dishwasher's top rack); no "
        "knives or abrasive pads on the cavity: a scratch shows in every jelly's picture.",
        "- Store it flat and covered, cavity up, out of the sun; nothing on top of it.",
        "- Keep the master: it casts a new mold. Never use the printed master or printed "
        "mold with food other than as the steps say; FDM layer lines trap food and raw "
        "resin is not food-safe.",
        "",
    ]
    return "\n".join(lines)
