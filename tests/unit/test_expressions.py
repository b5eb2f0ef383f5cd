"""Referring expressions: every kept one names exactly one object, checked by an evaluator written from the grammar."""

import re

import numpy as np
import pytest

from sugar_envs.geometry import ROBOT_BASE_POSITION
from sugar_envs.scenes.expressions import (
    MIN_VISIBLE_POINTS,
    PLACE_GAP,
    PLACE_KINDS,
    POSITION_MARGIN,
    SIZE_RATIO,
    SceneObject,
    caption,
    descriptions,
    expression_type,
    place_expressions,
    referring_expressions,
)

CATEGORIES = ["cube", "cup", "teddy bear", "blob", "jenga block"]
COLOURS = ["red", "blue", "azure", "gray"]


def random_scene(rng, count):
    objects = []
    for instance in range(1, count + 1):
        extents = tuple(rng.uniform(0.02, 0.12, size=3))
        position = (rng.uniform(-0.2, 0.3), rng.uniform(-0.3, 0.3), extents[2] / 2)
        objects.append(SceneObject(instance, str(rng.choice(CATEGORIES)), str(rng.choice(COLOURS)), extents,
                                   position, int(rng.choice([0, 10, 200, 500]))))
    return objects


def distance(o):
    return np.hypot(o.position[0] - ROBOT_BASE_POSITION[0], o.position[1] - ROBOT_BASE_POSITION[1])


def satisfying(text, objects, categories=tuple(CATEGORIES), colour_names=tuple(COLOURS)):
    """Brute force: the objects the expression ``text`` is true of, read from the text alone."""
    nouns = "|".join(["object", *map(re.escape, categories)])
    colours = "|".join(colour_names)

    def of(noun, pool):
        return [o for o in pool if noun == "object" or o.category == noun]

    def clear_extreme(pool, key, largest, ratio=None, margin=None):
        ranked = sorted(pool, key=key, reverse=largest)
        if len(ranked) < 2:
            return []
        a, b = key(ranked[0]), key(ranked[1])
        if ratio:
            ok = a >= ratio * b if largest else a * ratio <= b
        else:
            ok = a - b >= margin if largest else b - a >= margin
        return [ranked[0]] if ok else []

    if m := re.fullmatch(rf"the ({colours}) ({nouns})", text):
        return [o for o in objects if o.colour == m[1] and (m[2] == "object" or o.category == m[2])]
    if m := re.fullmatch(rf"the ({nouns})", text):
        return of(m[1], objects)
    if m := re.fullmatch(rf"the (largest|smallest|tallest) ({nouns})", text):
        key = (lambda o: o.extents[2]) if m[1] == "tallest" else (lambda o: np.prod(o.extents))
        return clear_extreme(of(m[2], objects), key, m[1] != "smallest", ratio=SIZE_RATIO)
    if m := re.fullmatch(rf"the (leftmost|rightmost) ({nouns})", text):
        return clear_extreme(of(m[2], objects), lambda o: o.position[1], m[1] == "leftmost", margin=POSITION_MARGIN)
    if m := re.fullmatch(rf"the ({nouns}) (closest to|farthest from) the robot", text):
        return clear_extreme(of(m[1], objects), distance, m[2] == "farthest from", margin=POSITION_MARGIN)
    if m := re.fullmatch(rf"the ({nouns}) (left of|right of|in front of|behind) (the .+)", text):
        landmarks = satisfying(m[3], objects, categories, colour_names)
        assert len(landmarks) == 1, f"landmark {m[3]!r} of {text!r} is not unique"
        landmark = landmarks[0]
        dx = np.array([o.position[0] - landmark.position[0] for o in objects])
        dy = np.array([o.position[1] - landmark.position[1] for o in objects])
        test = {"left of": dy >= POSITION_MARGIN, "right of": dy <= -POSITION_MARGIN,
                "in front of": dx <= -POSITION_MARGIN, "behind": dx >= POSITION_MARGIN}[m[2]]
        return [o for o, t in zip(objects, test, strict=True) if t and o is not landmark and o in of(m[1], objects)]
    raise AssertionError(f"{text!r} is outside the grammar")


@pytest.mark.parametrize("seed", range(40))
def test_every_expression_names_exactly_its_target(seed):
    rng = np.random.default_rng(seed)
    objects = random_scene(rng, int(rng.integers(2, 11)))
    found = referring_expressions(objects)
    by_id = {o.instance_id: o for o in objects}
    for text, target in found:
        matches = satisfying(text, objects)
        assert [o.instance_id for o in matches] == [target], (text, target, [o.instance_id for o in matches])
        assert by_id[target].num_points >= MIN_VISIBLE_POINTS
    assert len(set(found)) == len(found)


def test_scenes_produce_every_kind_of_expression():
    texts = []
    for seed in range(40):
        rng = np.random.default_rng(seed)
        texts += [t for t, _ in referring_expressions(random_scene(rng, int(rng.integers(2, 11))))]
    for word in ("largest", "smallest", "tallest", "leftmost", "rightmost", "closest to", "farthest from",
                 "left of", "right of", "in front of", "behind"):
        assert any(word in t for t in texts), word


def test_ambiguous_colour_and_category_are_not_expressions():
    a = SceneObject(1, "cup", "red", (0.05, 0.05, 0.08), (0.0, 0.0, 0.04), 100)
    b = SceneObject(2, "cup", "red", (0.05, 0.05, 0.08), (0.0, 0.2, 0.04), 100)
    texts = [t for t, _ in referring_expressions([a, b])]
    assert "the red cup" not in texts and "the cup" not in texts
    assert ("the leftmost cup", 2) in referring_expressions([a, b])


def test_hidden_objects_are_never_targets_but_count_for_uniqueness():
    seen = SceneObject(1, "cup", "red", (0.05, 0.05, 0.08), (0.0, 0.0, 0.04), 100)
    hidden = SceneObject(2, "cup", "blue", (0.05, 0.05, 0.08), (0.0, 0.2, 0.04), 3)
    found = referring_expressions([seen, hidden])
    assert all(target == 1 for _, target in found)
    assert ("the cup", 1) not in found and ("the red cup", 1) in found


def test_descriptions_and_caption_use_the_right_article():
    assert descriptions("cube", "azure", "") == ["an azure cube", "the cube is azure"]
    assert descriptions("cup", "red", "small")[1] == "a small red cup"
    objects = [SceneObject(2, "duck", "yellow", (0.1,) * 3, (0, 0, 0), 50),
               SceneObject(1, "cup", "orange", (0.1,) * 3, (0, 0, 0), 50)]
    assert caption(objects) == "an orange cup and a yellow duck on a table"


@pytest.mark.parametrize("seed", range(20))
def test_a_place_lies_beside_its_unique_visible_landmark_on_the_named_side(seed):
    objects = random_scene(np.random.default_rng(seed), 5)
    places = place_expressions(objects)
    for text, point, (landmark_id,), kind in places:
        assert kind == "side"
        m = re.fullmatch(r"the place (left of|right of|in front of|behind) (the .+)", text)
        assert m, text
        landmarks = satisfying(m[2], objects)
        assert len(landmarks) == 1 and landmarks[0].visible and landmarks[0].instance_id == landmark_id, text
        o = landmarks[0]
        dx, dy = point[0] - o.position[0], point[1] - o.position[1]
        half_x, half_y = o.extents[0] / 2, o.extents[1] / 2
        gap = {"left of": dy - half_y, "right of": -dy - half_y, "in front of": -dx - half_x, "behind": dx - half_x}
        across = {"left of": dx, "right of": dx, "in front of": dy, "behind": dy}
        assert gap[m[1]] == pytest.approx(0.05) and across[m[1]] == pytest.approx(0), text
        assert point[2] == pytest.approx(o.position[2])
    assert len(places) == 4 * len(uniquely_named(objects))


def uniquely_named(objects):
    return {o.instance_id for o in objects if o.visible and any(satisfying(t, objects) == [o] for t in (
        f"the {o.category}", f"the {o.colour} {o.category}", f"the {o.colour} object"))}


@pytest.mark.parametrize("seed", range(20))
def test_a_far_side_place_lies_beyond_its_landmark_on_the_line_from_the_other_object(seed):
    objects = random_scene(np.random.default_rng(seed), 5)
    places = [p for p in place_expressions(objects, PLACE_KINDS) if p.kind == "far_side"]
    assert [p for p in place_expressions(objects, PLACE_KINDS) if p.kind == "side"] == place_expressions(objects)
    for text, point, (landmark_id, other_id), _ in places:
        m = re.fullmatch(r"the place on the far side of (the .+) from (the .+)", text)
        assert m, text
        landmark, other = satisfying(m[1], objects), satisfying(m[2], objects)
        assert [o.instance_id for o in landmark + other] == [landmark_id, other_id], text
        a, b = np.asarray(landmark[0].position), np.asarray(other[0].position)
        away = (a - b)[:2] / np.linalg.norm((a - b)[:2])
        offset = np.asarray(point[:2]) - a[:2]
        assert offset @ away > 0 and abs(offset[0] * away[1] - offset[1] * away[0]) < 1e-12, text
        # one gap back along the line the point is on the landmark's bounding box
        on_box = np.abs(offset - PLACE_GAP * away) / (np.asarray(landmark[0].extents[:2]) / 2)
        assert on_box.max() == pytest.approx(1), text
        assert point[2] == pytest.approx(a[2])
    named = uniquely_named(objects)
    by_id = {o.instance_id: o for o in objects}
    pairs = [(i, j) for i in named for j in named
             if i != j and np.hypot(*np.subtract(by_id[i].position[:2], by_id[j].position[:2])) >= POSITION_MARGIN]
    assert sorted(p.objects for p in places) == sorted(pairs)


def test_place_kinds_are_checked():
    with pytest.raises(ValueError, match="unknown place kinds"):
        place_expressions(random_scene(np.random.default_rng(0), 3), ("beside",))


def test_expression_types_follow_the_grammar():
    assert expression_type("the red cube") == expression_type("the cube") == "attribute"
    assert expression_type("the leftmost cube") == expression_type("the tallest object") == "superlative"
    assert expression_type("the cup closest to the robot") == "superlative"
    assert expression_type("the cup left of the red cube") == expression_type("the object behind the duck") \
        == "relation"
    seen = {expression_type(t) for seed in range(10) for t, _ in referring_expressions(
        random_scene(np.random.default_rng(seed), 5))}
    assert seen == {"attribute", "superlative", "relation"}
