"""Recolouring single objects during pre-training, so that a category is learnt apart from its colour.

In the corpus some categories come in one colour only (the pybullet domino is always white, the soccer ball white,
the duck yellow), so cross-modal learning can read ``domino`` off ``white`` and then names a white blob a domino.
With ``PretrainConfig.recolour`` > 0, a single-object sample is, with that probability, painted another colour of the
benchmark's table and its description changed to match. A (category, colour) combination the held-out split keeps
(``sugar_envs.scenes.catalogue.is_heldout``) is never painted, so held-out evaluation stays unseen.

The paint keeps the object's shading: each point's brightness relative to the object's mean brightness scales the
new colour as the renderer shows it (the mean object colour of that name in the corpus's untextured primitives, so
a painted object looks like a rendered one, not like the table's raw rgb). Not in SUGAR. Pure numpy.
"""

from __future__ import annotations

import numpy as np

from sugar_envs.colors import COLOURS
from sugar_envs.scenes.catalogue import is_heldout
from sugar_envs.scenes.expressions import descriptions

LUMA = np.array([0.299, 0.587, 0.114])
DARK = 0.05
"""Objects whose mean brightness is below this (black ones) have no shading to keep: they are painted flat."""
SHADE_RANGE = (0.2, 2.0)
"""Bounds of a point's brightness relative to its object's mean (speculars and deep shadows are clipped)."""


def paintable_colours(category: str) -> tuple[str, ...]:
    """The colour names a ``category`` may be painted: the table's, less the combinations held out."""
    return tuple(c.name for c in COLOURS if not is_heldout(category, c.name))


def rendered_colours(points: np.ndarray, instance_id: np.ndarray, meta: list[dict]) -> dict[str, np.ndarray]:
    """Colour name -> (3,) mean rgb of the single-object samples of that name that are untextured primitives
    (``points`` (S, N, 6), ``instance_id`` (S, N)); a name no such sample has falls back to the table's rgb."""
    sums = {c.name: np.zeros(3) for c in COLOURS}
    counts = dict.fromkeys(sums, 0)
    for i, sample in enumerate(meta):
        obj = sample["objects"][0]
        if not obj["key"].startswith("primitive/") or obj["colour"] not in sums:
            continue
        on = instance_id[i] > 0
        if on.any():
            sums[obj["colour"]] += points[i, on, 3:6].astype(np.float64).mean(axis=0)
            counts[obj["colour"]] += 1
    return {c.name: sums[c.name] / counts[c.name] if counts[c.name] else np.asarray(c.rgb, float) for c in COLOURS}


def paint(rgb: np.ndarray, on_object: np.ndarray, colour: np.ndarray) -> np.ndarray:
    """A copy of ``rgb`` (N, 3) in [0, 1] with the points ``on_object`` (N,) painted ``colour`` (3,), shading kept."""
    out = np.array(rgb, dtype=np.float32)
    if not on_object.any():
        return out
    luma = out[on_object] @ LUMA
    mean = float(luma.mean())
    shade = np.clip(luma / mean, *SHADE_RANGE) if mean >= DARK else np.ones_like(luma)
    out[on_object] = np.clip(shade[:, None] * np.asarray(colour, np.float32)[None], 0.0, 1.0)
    return out


def recolour_strings(objects: list[dict]) -> set[str]:
    """Every description a recolouring of these objects can give (for the text teacher's bank)."""
    return {text for obj in objects for colour in paintable_colours(obj["category"])
            for text in descriptions(obj["category"], colour, obj.get("size", ""))}


def recolour_sample(raw: dict, rendered: dict[str, np.ndarray], rng: np.random.Generator) -> tuple[dict, list[str]]:
    """(``raw`` with its object painted a colour drawn from the other paintable ones, that colour's descriptions);
    ``raw`` unchanged with its own descriptions where its category has no other colour."""
    obj = raw["objects"][0]
    choices = [c for c in paintable_colours(obj["category"]) if c != obj["colour"]]
    if not choices:
        return raw, list(obj["descriptions"])
    colour = choices[int(rng.integers(len(choices)))]
    points = np.array(raw["points"], dtype=np.float32)
    points[:, 3:6] = paint(points[:, 3:6], np.asarray(raw["instance_id"]) > 0, rendered[colour])
    return {**raw, "points": points}, descriptions(obj["category"], colour, obj.get("size", ""))
