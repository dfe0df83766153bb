"""The jelly recipe scaled to the mold's volume, from the poster's batch.

The poster's batch: 12 g agar and 45 g granulated sugar dissolved in 300 ml hot water,
heated until fully dissolved, then set in the mold. It makes about 300 ml of jelly, so the
amounts scale linearly with the jelly's volume.
"""

from __future__ import annotations

import math

BATCH_ML = 300.0
BATCH_AGAR_G = 12.0
BATCH_SUGAR_G = 45.0
BATCH_WATER_ML = 300.0


def _round_to(value: float, step: float) -> float:
    """``value`` to the nearest multiple of ``step``, halves up (22.5 g -> 23 g), at least one."""
    return round(max(1.0, math.floor(value / step + 0.5)) * step, 6)


def recipe(volume_ml: float) -> dict:
    """Amounts for ``volume_ml`` of jelly: agar (0.1 g), sugar (1 g) and water (5 ml)."""
    v = float(volume_ml)
    if not (math.isfinite(v) and v > 0.0):
        raise ValueError(f"jelly volume must be a positive number of ml, got {volume_ml!r}")
    scale = v / BATCH_ML
    return {
        "volume_ml": round(v, 1),
        "scale": scale,
        "agar_g": _round_to(BATCH_AGAR_G * scale, 0.1),
        "sugar_g": _round_to(BATCH_SUGAR_G * scale, 1.0),
        "water_ml": _round_to(BATCH_WATER_ML * scale, 5.0),
    }


def _fmt(x: float) -> str:
    return f"{x:g}"


def recipe_markdown(r: dict) -> str:
    """Short, clear steps to make the jelly and see its caustic, as Markdown."""
    return "\n".join([
        f"# Caustic jelly ({_fmt(r['volume_ml'])} ml)",
        "",
        "## Ingredients",
        "",
        f"- {_fmt(r['agar_g'])} g agar powder",
        f"- {_fmt(r['sugar_g'])} g granulated sugar",
        f"- {_fmt(r['water_ml'])} ml water",
        "",
        "## Steps",
        "",
        "1. Wash the printed mold with warm soapy water and rinse it.",
        "2. Set the mold on a level surface (check with a spirit level or a glass of water).",
        "3. Stir the agar and sugar into the water in a saucepan and bring it to the boil, "
        "stirring, until everything is fully dissolved and the liquid is clear "
        "(about 2 minutes of simmering).",
        "4. Pour the hot liquid into the mold and fill it right to the brim, so the free "
        "surface, which becomes the jelly's flat base, is flat and level with the top.",
        "5. Let it set undisturbed: about 30 minutes at room temperature, or longer in the "
        "fridge.",
        "6. Demould: loosen the edge, put a flat plate on top of the mold, turn both over "
        "and lift the mold off.",
        "7. Serve on a plate with the flat base down, in a dark room, under a single small "
        "bright lamp (a bare LED or a phone torch) about 30 cm above the jelly; the "
        "caustic picture appears on the plate.",
        "",
    ])
