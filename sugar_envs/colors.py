"""RLBench's colour table; the variation id of the colour tasks indexes it."""

from __future__ import annotations

from typing import NamedTuple


class Colour(NamedTuple):
    """A named colour of the variation table, rgb in [0, 1]."""

    name: str
    rgb: tuple[float, float, float]


COLOURS: tuple[Colour, ...] = (
    Colour("red", (1.0, 0.0, 0.0)),
    Colour("maroon", (0.5, 0.0, 0.0)),
    Colour("lime", (0.0, 1.0, 0.0)),
    Colour("green", (0.0, 0.5, 0.0)),
    Colour("blue", (0.0, 0.0, 1.0)),
    Colour("navy", (0.0, 0.0, 0.5)),
    Colour("yellow", (1.0, 1.0, 0.0)),
    Colour("cyan", (0.0, 1.0, 1.0)),
    Colour("magenta", (1.0, 0.0, 1.0)),
    Colour("silver", (0.75, 0.75, 0.75)),
    Colour("gray", (0.5, 0.5, 0.5)),
    Colour("orange", (1.0, 0.5, 0.0)),
    Colour("olive", (0.5, 0.5, 0.0)),
    Colour("purple", (0.5, 0.0, 0.5)),
    Colour("teal", (0.0, 0.5, 0.5)),
    Colour("azure", (0.0, 0.5, 1.0)),
    Colour("violet", (0.5, 0.0, 1.0)),
    Colour("rose", (1.0, 0.0, 0.5)),
    Colour("black", (0.0, 0.0, 0.0)),
    Colour("white", (1.0, 1.0, 1.0)),
)
