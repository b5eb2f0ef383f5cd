"""Recolouring single objects in pre-training: held-out combinations never painted, shading kept, the description
follows the paint, and the other random draws of an item are those of a run without recolouring."""

from dataclasses import replace

import numpy as np
import pytest

from sugar_envs.colors import COLOURS
from sugar_envs.scenes.catalogue import HELDOUT_CATEGORIES, is_heldout
from sugar_envs.scenes.expressions import descriptions
from sugar_policy.model.config import PRESETS
from sugar_policy.pretrain.batch import SamplePrepConfig
from sugar_policy.pretrain.data import CorpusArrays, GroupingSpec, PretrainDataset, sub_corpus
from sugar_policy.pretrain.recolour import (
    DARK,
    paint,
    paintable_colours,
    recolour_sample,
    recolour_strings,
    rendered_colours,
)
from sugar_policy.pretrain.run import PretrainConfig, corpus_strings
from tests.unit.pretrain_corpus import write_pretrain_corpus
from tests.unit.test_pretrain_data import FakeBank

LUMA = np.array([0.299, 0.587, 0.114])


class RecordingBank(FakeBank):
    """FakeBank that remembers the last sentence asked for."""

    def sentence(self, text):
        self.last = text
        return super().sentence(text)


@pytest.fixture(scope="module")
def corpus(tmp_path_factory):
    return write_pretrain_corpus(tmp_path_factory.mktemp("corpus"))


def dataset_of(corpus, recolour, bank=None):
    cfg = PRESETS["cpu"]
    arrays = {name: CorpusArrays(sub_corpus(corpus, name)) for name in ("single", "multi")}
    return PretrainDataset(arrays, bank or FakeBank(), GroupingSpec(cfg.num_points, cfg.num_groups, cfg.group_size),
                           SamplePrepConfig(), seed=0, recolour=recolour)


def test_held_out_combinations_are_never_paintable():
    for category in ("cup", "block", "blob", "domino", "sphere"):
        names = paintable_colours(category)
        assert names and all(not is_heldout(category, name) for name in names)
        assert len(names) + sum(is_heldout(category, c.name) for c in COLOURS) == len(COLOURS)
    for category in HELDOUT_CATEGORIES:
        assert paintable_colours(category) == ()


def test_paint_keeps_each_points_brightness_relative_to_the_object():
    rng = np.random.default_rng(0)
    shade = rng.uniform(0.6, 1.4, 50)
    rgb = np.clip(shade[:, None] * np.array([0.1, 0.3, 0.6]), 0, 1)
    on = np.arange(50) < 40
    out = paint(rgb, on, np.array([0.4, 0.2, 0.1]))
    np.testing.assert_array_equal(out[~on], rgb[~on].astype(np.float32))  # the rest untouched
    relative = (rgb[on] @ LUMA) / (rgb[on] @ LUMA).mean()
    np.testing.assert_allclose(out[on], relative[:, None] * np.array([0.4, 0.2, 0.1]), rtol=1e-5)
    assert rgb.min() >= 0  # input not modified in place
    np.testing.assert_array_equal(rgb, np.clip(shade[:, None] * np.array([0.1, 0.3, 0.6]), 0, 1))


def test_a_black_object_is_painted_flat_and_bright_points_are_clipped():
    black = np.full((10, 3), DARK / 10)
    black[0] = 0.0
    out = paint(black, np.ones(10, bool), np.array([0.2, 0.9, 0.3]))
    np.testing.assert_allclose(out, np.tile([0.2, 0.9, 0.3], (10, 1)), rtol=1e-6)
    bright = np.array([[0.1, 0.1, 0.1], [1.0, 1.0, 1.0]])
    out = paint(bright, np.ones(2, bool), np.array([0.9, 0.9, 0.9]))
    assert out.max() <= 1.0 and out[1].tolist() == [1.0, 1.0, 1.0]


def test_rendered_colours_average_untextured_primitives_only():
    points = np.zeros((3, 4, 6), np.float16)
    points[0, :, 3:] = [0.8, 0.0, 0.0]
    points[1, :2, 3:] = [0.6, 0.0, 0.0]  # two object points; the other two are the table's
    points[2, :, 3:] = [0.1, 0.1, 0.1]
    ids = np.array([[1] * 4, [1, 1, 0, 0], [1] * 4])
    meta = [{"objects": [{"key": "primitive/cube/red/small", "colour": "red"}]},
            {"objects": [{"key": "primitive/cup/red/large", "colour": "red"}]},
            {"objects": [{"key": "pybullet/duck", "colour": "red"}]}]
    table = rendered_colours(points, ids, meta)
    np.testing.assert_allclose(table["red"], [0.7, 0.0, 0.0], atol=1e-3)
    assert table["blue"].tolist() == [0.0, 0.0, 1.0]  # no sample: the table's rgb


def test_a_recoloured_sample_gets_another_paintable_colour_and_its_descriptions():
    obj = {"category": "cube", "colour": "red", "size": "small", "descriptions": ["a red cube"]}
    raw = {"points": np.tile([0.0, 0.0, 0.0, 0.8, 0.0, 0.0], (6, 1)), "instance_id": np.ones(6, int),
           "objects": [obj]}
    rendered = {c.name: np.asarray(c.rgb, float) for c in COLOURS}
    seen = set()
    for seed in range(40):
        painted, texts = recolour_sample(raw, rendered, np.random.default_rng(seed))
        colour = next(c.name for c in COLOURS if texts == descriptions("cube", c.name, "small"))
        assert colour != "red" and colour in paintable_colours("cube")
        np.testing.assert_allclose(painted["points"][:, 3:], np.tile(rendered[colour], (6, 1)), atol=1e-6)
        seen.add(colour)
    assert len(seen) > 5
    assert raw["points"][0, 3] == 0.8  # the corpus's sample is not modified
    lone = {**raw, "objects": [{**obj, "category": "capsule"}]}  # a held-out category has no paint
    assert recolour_sample(lone, rendered, np.random.default_rng(0)) == (lone, ["a red cube"])


def test_recolouring_changes_colours_and_teachers_but_no_other_draw(corpus):
    plain, bank = dataset_of(corpus, 0.0), RecordingBank()
    always = dataset_of(corpus, 1.0, bank)
    assert plain.rendered is None
    painted_any = False
    for k in range(plain.offsets["single"][1]):
        a, b = plain[k], always[k]
        np.testing.assert_array_equal(a["points"][:, :3], b["points"][:, :3])  # same plane, rotation, points
        np.testing.assert_array_equal(a["centre_idx"], b["centre_idx"])
        painted_any |= not np.allclose(a["points"][:, 3:], b["points"][:, 3:])
        raw = always.corpora["single"].sample(k)["objects"][0]
        colour = next(c.name for c in COLOURS if any(bank.last == t for t in
                                                     descriptions(raw["category"], c.name, raw["size"])))
        assert colour != raw["colour"] and not is_heldout(raw["category"], colour)
    assert painted_any
    k = plain.offsets["multi"][0]
    np.testing.assert_array_equal(plain[k]["points"], always[k]["points"])  # scenes are never painted


def test_the_bank_holds_every_recoloured_description_and_the_config_checks_the_rate(corpus, tmp_path):
    single = CorpusArrays(sub_corpus(corpus, "single"))
    with_paint, _ = corpus_strings([single], [], recoloured=single)
    without, _ = corpus_strings([single], [])
    objects = [o for m in single.meta for o in m["objects"]]
    assert with_paint == without | recolour_strings(objects)
    assert descriptions("cone", paintable_colours("cone")[0], "small")[0] in with_paint
    config = PretrainConfig(data=str(corpus), out=str(tmp_path / "r"))
    assert replace(config, recolour=0.5).recolour == 0.5
    for bad in (1.5, -0.1, True):
        with pytest.raises(ValueError, match="recolour"):
            replace(config, recolour=bad)


def test_a_run_with_recolouring_trains_and_saves_its_rate(corpus, tmp_path):
    from sugar_policy.pretrain.run import pretrain, saved_pretrain_config
    from tests.unit.test_pretrain_run import config_for

    config = replace(config_for(corpus, tmp_path / "painted"), recolour=0.5, val_samples=0)
    assert pretrain(config).name == "step_0000006"
    assert saved_pretrain_config(tmp_path / "painted").recolour == 0.5
