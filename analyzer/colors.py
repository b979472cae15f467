"""Colours for any set of actions and features: fixed for the paper's and highway-env's
action names, generated for the rest. Used by the timelines, the figures and compare."""

from __future__ import annotations

import colorsys
import math
from collections.abc import Sequence

RGB = tuple[int, int, int]

ROLE_COLORS: dict[str, RGB] = {
    "ego": (41, 121, 242),
    "leader": (242, 140, 26),
    "other": (150, 150, 150),
}
KNOWN_ACTION_COLORS: dict[str, RGB] = {
    "slower": (214, 39, 40),
    "idle": (187, 187, 187),
    "faster": (44, 160, 44),
    "lane_left": (31, 119, 180),
    "lane_right": (148, 103, 189),
}


def palette(n: int, offset: float = 0.0) -> list[RGB]:
    """``n`` distinct colours for any ``n``: hues a golden angle apart, so that
    neighbours differ most."""
    out: list[RGB] = []
    for i in range(n):
        h = (offset + i * 0.618033988749895) % 1.0
        r, g, b = colorsys.hsv_to_rgb(h, 0.65, 0.85)
        out.append((round(r * 255), round(g * 255), round(b * 255)))
    return out


def action_colors(actions: Sequence[str]) -> dict[str, RGB]:
    generated = iter(palette(len(actions), offset=0.1))
    return {a: KNOWN_ACTION_COLORS.get(a.lower()) or next(generated) for a in actions}


def hex_color(rgb: RGB) -> str:
    return "#{:02x}{:02x}{:02x}".format(*rgb)


NEGATIVE: RGB = (33, 102, 172)
"""A value below 0 (pushed the explained score down): blue, as ColorBrewer's RdBu."""
ZERO: RGB = (247, 247, 247)
POSITIVE: RGB = (178, 24, 43)
"""A value above 0 (pushed the score up): red."""
UNSEEN: RGB = (150, 150, 150)
"""A car that fills no observation row at that step: it has no value."""


def diverging(values: Sequence[float], scale: float) -> list[RGB]:
    """Colours of ``values`` on a diverging map centred on 0: ``-scale`` is
    :data:`NEGATIVE`, 0 :data:`ZERO`, ``+scale`` :data:`POSITIVE`, linear in RGB between
    (the page's ``divergingColor`` computes the same, rounding halves up as here);
    beyond ``scale``, clipped."""
    out: list[RGB] = []
    for v in values:
        u = 0.0 if scale <= 0 else max(-1.0, min(1.0, float(v) / scale))
        end = POSITIVE if u > 0 else NEGATIVE
        w = abs(u)
        r, g, b = (math.floor(z + (e - z) * w + 0.5) for z, e in zip(ZERO, end, strict=True))
        out.append((r, g, b))
    return out
