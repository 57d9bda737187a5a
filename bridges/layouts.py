"""Named arena layouts and seeded random ones (pure geometry, no simulator).

Every layout is a square arena of side ``size`` (walls' inner faces at ``+-size/2``) with
axis-aligned box obstacles, given in units of the half side ``h`` so that it scales with the
arena. The passages of every named layout are at least ``0.4 h`` wide (0.8 m in the default 4 m
arena), wide enough for the default robot.

=============  ==========================================================================
``empty``      walls only
``default``    the paper-like arena: four scattered box obstacles (what the experiments use)
``corridor``   two long walls that make an S-shaped corridor
``two_rooms``  a dividing wall with a doorway, one obstacle in each room
``maze``       three staggered walls that make a serpentine
``random``     ``obstacles`` random boxes drawn from ``seed``, every gap (box to box, box to
               wall) at least ``passage`` wide so all free space stays connected
=============  ==========================================================================
"""

from __future__ import annotations

import numpy as np

from bridges.geometry import Arena, Box

# (x, y, half_x, half_y) in units of the half side h.
_Spec = tuple[tuple[float, float, float, float], ...]

_NAMED: dict[str, _Spec] = {
    "empty": (),
    "default": (
        (0.45, 0.40, 0.10, 0.10),
        (-0.45, -0.30, 0.15, 0.06),
        (0.20, -0.55, 0.06, 0.15),
        (-0.35, 0.50, 0.08, 0.08),
    ),
    "corridor": (
        (-0.25, 0.33, 0.75, 0.04),
        (0.25, -0.33, 0.75, 0.04),
    ),
    "two_rooms": (
        (0.0, -0.60, 0.04, 0.40),
        (0.0, 0.60, 0.04, 0.40),
        (-0.50, 0.30, 0.10, 0.10),
        (0.50, -0.30, 0.10, 0.10),
    ),
    "maze": (
        (-0.50, 0.20, 0.04, 0.80),
        (0.00, -0.20, 0.04, 0.80),
        (0.50, 0.20, 0.04, 0.80),
    ),
}

LAYOUTS: tuple[str, ...] = (*_NAMED, "random")
"""Every layout name :func:`make_layout` accepts."""


def make_layout(
    name: str, *, size: float, seed: int = 0, obstacles: int = 5, passage: float = 0.6
) -> Arena:
    """The arena called ``name``, of side ``size`` metres.

    ``seed``, ``obstacles`` and ``passage`` (metres) only matter for ``"random"``; the same seed
    always gives the same arena.
    """
    h = size / 2.0
    if name == "random":
        return Arena(
            name=f"random-{seed}", size=size, obstacles=_random(h, seed, obstacles, passage)
        )
    if name not in _NAMED:
        raise ValueError(f"layout must be one of {', '.join(map(repr, LAYOUTS))}, got {name!r}")
    boxes = tuple(
        Box(x=x * h, y=y * h, half_x=hx * h, half_y=hy * h) for x, y, hx, hy in _NAMED[name]
    )
    return Arena(name=name, size=size, obstacles=boxes)


def _random(h: float, seed: int, count: int, passage: float) -> tuple[Box, ...]:
    """Up to ``count`` boxes with every gap >= ``passage``, drawn from ``seed``."""
    rng = np.random.default_rng(seed)
    boxes: list[Box] = []
    for _ in range(200 * max(count, 1)):
        if len(boxes) == count:
            break
        hx, hy = rng.uniform(0.05 * h, 0.20 * h, size=2)
        lim_x, lim_y = h - passage - hx, h - passage - hy
        if lim_x <= 0 or lim_y <= 0:
            continue
        box = Box(
            x=float(rng.uniform(-lim_x, lim_x)),
            y=float(rng.uniform(-lim_y, lim_y)),
            half_x=float(hx),
            half_y=float(hy),
        )
        if all(_gap(box, other) >= passage for other in boxes):
            boxes.append(box)
    return tuple(boxes)


def _gap(a: Box, b: Box) -> float:
    dx = max(abs(a.x - b.x) - a.half_x - b.half_x, 0.0)
    dy = max(abs(a.y - b.y) - a.half_y - b.half_y, 0.0)
    return float(np.hypot(dx, dy))
