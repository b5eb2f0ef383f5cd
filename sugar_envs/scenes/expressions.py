"""Referring expressions generated from scene state, each kept only where exactly one object satisfies it.

The grammar (every expression is one of these; ``NOUN`` is a category name or ``object``):

- attributes: ``the CATEGORY``, ``the COLOUR CATEGORY``, ``the COLOUR object``;
- size extremes: ``the largest|smallest|tallest NOUN`` (by bounding-box volume, or height);
- position relative to the robot: ``the leftmost|rightmost NOUN``, ``the NOUN closest to|farthest from the robot``;
- relations to a landmark that an attribute expression names uniquely:
  ``the NOUN left of|right of|in front of|behind LANDMARK``.

Places (``place_expressions``) name a point in free space instead of an object, in two kinds (``PLACE_KINDS``):

- ``side``: ``the place left of|right of|in front of|behind LANDMARK``, in the robot's frame;
- ``far_side``: ``the place on the far side of LANDMARK from OTHER``, beyond the landmark on the line from the other
  object through it (where a push of the landmark away from the other object starts), in any frame.

The robot stands behind the table at ``ROBOT_BASE_POSITION`` and faces +x, so its left is +y and "in front of" a
landmark means nearer the robot (smaller x). Extremes and relations need a clear margin, so that a person looking
at the scene would agree: an extreme must beat the runner-up by ``SIZE_RATIO`` or ``POSITION_MARGIN``, and a
relation must hold by ``POSITION_MARGIN``. Targets and landmarks must be visible in the cloud; uniqueness is
checked against every object of the scene, visible or not. Pure python: no simulator.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import NamedTuple

import numpy as np

from sugar_envs.geometry import ROBOT_BASE_POSITION

SIZE_RATIO = 1.25
"""An extreme size must exceed the runner-up's by this factor (volume, or height for ``tallest``)."""
POSITION_MARGIN = 0.03
"""Metres by which a position extreme or a relation must hold."""
MIN_VISIBLE_POINTS = 32
"""Targets and landmarks need at least this many points in the cloud."""
SIZE_WORDS = ("largest", "smallest", "tallest")
SIDE_WORDS = ("leftmost", "rightmost")
DISTANCE_WORDS = ("closest to", "farthest from")
RELATIONS = ("left of", "right of", "in front of", "behind")
PLACE_DIRECTIONS = {"left of": (0.0, 1.0), "right of": (0.0, -1.0), "in front of": (-1.0, 0.0), "behind": (1.0, 0.0)}
"""Unit (x, y) step from a landmark to the place a phrase names, in the robot's frame."""
PLACE_GAP = 0.05
"""Metres between a landmark's bounding box and the place beside it."""
PLACE_KINDS = ("side", "far_side")
FAR_SIDE_WORDS = "on the far side of"


@dataclass(frozen=True)
class SceneObject:
    """What the expressions know of one object."""

    instance_id: int
    category: str
    colour: str
    extents: tuple[float, float, float]
    """World-axis bounding-box size (m)."""
    position: tuple[float, float, float]
    """World bounding-box centre (m)."""
    num_points: int
    """Points of this object in the cloud."""

    @property
    def visible(self) -> bool:
        return self.num_points >= MIN_VISIBLE_POINTS

    @property
    def volume(self) -> float:
        return float(np.prod(self.extents))

    @property
    def height(self) -> float:
        return float(self.extents[2])

    @property
    def distance_to_robot(self) -> float:
        return float(np.hypot(self.position[0] - ROBOT_BASE_POSITION[0], self.position[1] - ROBOT_BASE_POSITION[1]))


def objects_of(described: list[dict]) -> list[SceneObject]:
    """The ``SceneObject``s of a sample's stored ``objects`` metadata."""
    return [SceneObject(o["instance_id"], o["category"], o["colour"], tuple(o["extents"]), tuple(o["position"]),
                        o["num_points"]) for o in described]


def of_noun(objects: list[SceneObject], noun: str) -> list[SceneObject]:
    return [o for o in objects if noun == "object" or o.category == noun]


def extreme(objects: list[SceneObject], value, largest: bool, *, ratio: float | None = None,
            margin: float | None = None) -> SceneObject | None:
    """The object with the largest (or smallest) ``value`` if it beats the runner-up clearly, else None."""
    if not objects:
        return None
    ranked = sorted(objects, key=value, reverse=largest)
    if len(ranked) == 1:
        return ranked[0]
    best, second = value(ranked[0]), value(ranked[1])
    if ratio is not None:
        clear = best >= ratio * second if largest else best * ratio <= second
    else:
        clear = best - second >= margin if largest else second - best >= margin
    return ranked[0] if clear else None


def size_extreme(objects: list[SceneObject], word: str) -> SceneObject | None:
    if word == "tallest":
        return extreme(objects, lambda o: o.height, True, ratio=SIZE_RATIO)
    return extreme(objects, lambda o: o.volume, word == "largest", ratio=SIZE_RATIO)


def side_extreme(objects: list[SceneObject], word: str) -> SceneObject | None:
    return extreme(objects, lambda o: o.position[1], word == "leftmost", margin=POSITION_MARGIN)


def distance_extreme(objects: list[SceneObject], word: str) -> SceneObject | None:
    return extreme(objects, lambda o: o.distance_to_robot, word == "farthest from", margin=POSITION_MARGIN)


def holds(relation: str, target: SceneObject, landmark: SceneObject) -> bool:
    dx = target.position[0] - landmark.position[0]
    dy = target.position[1] - landmark.position[1]
    return {"left of": dy >= POSITION_MARGIN, "right of": dy <= -POSITION_MARGIN,
            "in front of": dx <= -POSITION_MARGIN, "behind": dx >= POSITION_MARGIN}[relation]


def attribute_names(objects: list[SceneObject]) -> dict[int, list[str]]:
    """Instance id -> the attribute expressions naming it uniquely."""
    names: dict[int, list[str]] = {o.instance_id: [] for o in objects}
    for o in objects:
        if sum(p.category == o.category for p in objects) == 1:
            names[o.instance_id].append(f"the {o.category}")
        if sum(p.category == o.category and p.colour == o.colour for p in objects) == 1:
            names[o.instance_id].append(f"the {o.colour} {o.category}")
        if sum(p.colour == o.colour for p in objects) == 1:
            names[o.instance_id].append(f"the {o.colour} object")
    return names


def referring_expressions(objects: list[SceneObject]) -> list[tuple[str, int]]:
    """Every unique expression of the grammar for every visible object, as (text, instance id), in a fixed order."""
    found: list[tuple[str, int]] = []
    visible = {o.instance_id for o in objects if o.visible}
    names = attribute_names(objects)
    for instance_id, texts in names.items():
        found += [(text, instance_id) for text in texts if instance_id in visible]
    nouns = ["object", *sorted({o.category for o in objects})]
    for noun in nouns:
        group = of_noun(objects, noun)
        for words, pick in ((SIZE_WORDS, size_extreme), (SIDE_WORDS, side_extreme)):
            for word in words:
                chosen = pick(group, word)
                if chosen is not None and chosen.instance_id in visible and len(group) > 1:
                    found.append((f"the {word} {noun}", chosen.instance_id))
        for word in DISTANCE_WORDS:
            chosen = distance_extreme(group, word)
            if chosen is not None and chosen.instance_id in visible and len(group) > 1:
                found.append((f"the {noun} {word} the robot", chosen.instance_id))
    landmarks = [(o, texts[0]) for o in objects if o.visible for texts in [names[o.instance_id]] if texts]
    for landmark, landmark_name in landmarks:
        others = [o for o in objects if o.instance_id != landmark.instance_id]
        for noun in nouns:
            group = of_noun(others, noun)
            for relation in RELATIONS:
                matching = [o for o in group if holds(relation, o, landmark)]
                if len(matching) == 1 and matching[0].instance_id in visible:
                    found.append((f"the {noun} {relation} {landmark_name}", matching[0].instance_id))
    return found


EXPRESSION_TYPES = ("attribute", "superlative", "relation")


def expression_type(text: str) -> str:
    """Which part of the grammar made ``text``: ``attribute``, ``superlative`` (size, side or distance extremes)
    or ``relation`` (to a landmark)."""
    words = f" {text} "
    if any(f" {relation} " in words for relation in RELATIONS):
        return "relation"
    if any(f" {word} " in words for word in (*SIZE_WORDS, *SIDE_WORDS, *DISTANCE_WORDS)):
        return "superlative"
    return "attribute"


class Place(NamedTuple):
    """A point in free space that a phrase names."""

    text: str
    point: tuple[float, float, float]
    """World point (m)."""
    objects: tuple[int, ...]
    """Instance ids of the objects the phrase names (each must be seen for the phrase to be used)."""
    kind: str
    """One of ``PLACE_KINDS``."""


def place_expressions(objects: list[SceneObject], kinds: tuple[str, ...] = ("side",)) -> list[Place]:
    """The place phrases of ``kinds`` whose objects are visible and named uniquely by an attribute expression, in a
    fixed order (kind, landmark, then direction or other object). A place is ``PLACE_GAP`` beyond the landmark's
    bounding box at the height of its centre: on the named side (``side``), or along the horizontal line from the
    other object's centre through the landmark's (``far_side``; pairs less than ``POSITION_MARGIN`` apart have no
    such line)."""
    unknown = set(kinds) - set(PLACE_KINDS)
    if unknown:
        raise ValueError(f"unknown place kinds {sorted(unknown)}; known: {PLACE_KINDS}")
    names = attribute_names(objects)
    landmarks = [o for o in objects if o.visible and names[o.instance_id]]
    found = []
    if "side" in kinds:
        for landmark in landmarks:
            for relation, step in PLACE_DIRECTIONS.items():
                found.append(Place(f"the place {relation} {names[landmark.instance_id][0]}",
                                   beyond_box(landmark, step), (landmark.instance_id,), "side"))
    if "far_side" in kinds:
        for landmark in landmarks:
            for other in landmarks:
                if other is landmark:
                    continue
                away = np.subtract(landmark.position[:2], other.position[:2])
                length = float(np.hypot(*away))
                if length < POSITION_MARGIN:
                    continue
                text = (f"the place {FAR_SIDE_WORDS} {names[landmark.instance_id][0]} from "
                        f"{names[other.instance_id][0]}")
                found.append(Place(text, beyond_box(landmark, tuple(away / length)),
                                   (landmark.instance_id, other.instance_id), "far_side"))
    return found


def beyond_box(landmark: SceneObject, step: tuple[float, float]) -> tuple[float, float, float]:
    """The point ``PLACE_GAP`` beyond the landmark's bounding box along the horizontal unit ``step`` from its
    centre, at the centre's height."""
    half = np.asarray(landmark.extents[:2]) / 2
    along = np.abs(step)
    reach = float(np.min(half[along > 0] / along[along > 0])) + PLACE_GAP
    x, y, z = landmark.position
    return (float(x + step[0] * reach), float(y + step[1] * reach), float(z))


def with_article(words: str) -> str:
    return f"{'an' if words[0] in 'aeiou' else 'a'} {words}"


def descriptions(category: str, colour: str, size: str) -> list[str]:
    """Text descriptions of one object (its CML text targets and single-object captions)."""
    texts = [with_article(f"{colour} {category}"), f"the {category} is {colour}"]
    if size:
        texts.insert(1, with_article(f"{size} {colour} {category}"))
    return texts


def caption(objects: list[SceneObject]) -> str:
    """One sentence naming every object of a scene, e.g. ``a red cup, a blue cube and a duck on a table``."""
    named = [with_article(f"{o.colour} {o.category}") for o in sorted(objects, key=lambda o: o.instance_id)]
    listed = named[0] if len(named) == 1 else ", ".join(named[:-1]) + f" and {named[-1]}"
    return f"{listed} on a table"
