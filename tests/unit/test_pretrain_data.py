"""Pre-training data without a simulator: the in-memory corpus against the reader, the curriculum's batch kinds,
resume mid-epoch, per-kind collation, the text bank's cache, and one step of every kind of batch."""

import numpy as np
import pytest
import torch

from sugar_envs.scenes.expressions import PLACE_KINDS
from sugar_policy.model.config import PRESETS, TextConfig
from sugar_policy.pretrain import read_samples
from sugar_policy.pretrain.batch import SamplePrepConfig, prepare_sample
from sugar_policy.pretrain.data import (
    TASKS_OF,
    CorpusArrays,
    GroupingSpec,
    KindBatchSampler,
    PretrainBatch,
    PretrainDataset,
    interleave,
    sub_corpus,
)
from sugar_policy.pretrain.model import PretrainHeadsConfig, SugarPretrainModel
from sugar_policy.pretrain.objective import TASK_NAMES, PretrainLossConfig, PretrainObjective
from sugar_policy.pretrain.text_bank import TextBank, sentence_embedding
from tests.unit.pretrain_corpus import write_pretrain_corpus


class FakeBank(TextBank):
    """Deterministic random features per string (no text encoder)."""

    def __init__(self, dim=384):
        super().__init__({}, {}, dim)

    def sentence(self, text):
        g = torch.Generator().manual_seed(sum(map(ord, text)))
        return torch.randn(self.feature_dim, generator=g)

    def expression(self, text):
        g = torch.Generator().manual_seed(len(text))
        return torch.randn(len(text.split()) + 2, self.feature_dim, generator=g)


@pytest.fixture(scope="module")
def corpus(tmp_path_factory):
    return write_pretrain_corpus(tmp_path_factory.mktemp("corpus"))


@pytest.fixture(scope="module")
def dataset(corpus):
    cfg = PRESETS["cpu"]
    arrays = {name: CorpusArrays(sub_corpus(corpus, name)) for name in ("single", "multi")}
    return PretrainDataset(arrays, FakeBank(), GroupingSpec(cfg.num_points, cfg.num_groups, cfg.group_size),
                           SamplePrepConfig(), seed=0)


def test_corpus_arrays_match_the_reader(corpus):
    arrays = CorpusArrays(corpus / "multi")
    for i, sample in enumerate(read_samples(corpus / "multi")):
        mine = arrays.sample(i)
        np.testing.assert_array_equal(mine["points"], sample["points"])
        np.testing.assert_array_equal(mine["instance_id"], sample["instance_id"])
        np.testing.assert_array_equal(mine["grasps"]["valid"], sample["grasps"]["valid"])
        np.testing.assert_array_equal(mine["grasps"]["pose"], sample["grasps"]["pose"])
        assert mine["caption"] == sample["caption"]
    assert len(arrays) == i + 1 == 8


def test_a_grasp_width_filter_drops_exactly_the_narrow_labels(corpus):
    arrays = CorpusArrays(corpus / "multi", grasp_min_width=0.02)
    dropped = kept = 0
    for i, sample in enumerate(read_samples(corpus / "multi")):
        grasps = sample["grasps"]
        wide = grasps["valid"] & (grasps["width"] >= 0.02)
        mine = arrays.sample(i)["grasps"]
        np.testing.assert_array_equal(mine["valid"], wide)
        np.testing.assert_array_equal(mine["pose"][wide], grasps["pose"][wide])
        dropped += int((grasps["valid"] & ~wide).sum())
        kept += int(wide.sum())
    assert dropped > 0 and kept > 0
    with pytest.raises(ValueError, match="grasp_min_width"):
        CorpusArrays(corpus / "multi", grasp_min_width=-0.01)


def test_a_missing_sub_corpus_is_named(tmp_path):
    with pytest.raises(ValueError, match="no sub-corpus 'single'"):
        sub_corpus(tmp_path, "single")


def test_interleave_spreads_the_mix():
    assert interleave((2, 1, 1)) == ("single", "multi", "grasp", "single")
    assert interleave((1, 0, 0)) == ("single",)
    assert sorted(interleave((3, 2, 1))) == sorted(["single"] * 3 + ["multi"] * 2 + ["grasp"])
    with pytest.raises(ValueError):
        interleave((0, 0, 0))


def test_curriculum_kinds_and_repeatability(dataset):
    sampler = KindBatchSampler(dataset, 2, seed=3, stage1_steps=3, mix=(2, 1, 1), steps_per_epoch=5)
    sampler.set_epoch(0)
    first = list(sampler)
    kinds = [dataset.kind_of(batch[0])[0] for batch in first]
    assert kinds == ["single", "single", "single", "single", "multi"]
    for batch in first:
        assert len({dataset.kind_of(k)[0] for k in batch}) == 1 and len(batch) == 2
    sampler.set_epoch(1)
    second = [dataset.kind_of(batch[0])[0] for batch in sampler]
    assert second == ["grasp", "single", "single", "multi", "grasp"]  # steps 5..9 continue the cycle
    sampler.set_epoch(0)
    assert list(sampler) == first  # same seed and epoch: same batches


def test_resuming_mid_epoch_continues_the_same_batches(dataset):
    sampler = KindBatchSampler(dataset, 2, seed=1, stage1_steps=1, mix=(2, 1, 1), steps_per_epoch=6)
    sampler.set_epoch(2)
    whole = list(sampler)
    sampler.set_start(4)
    sampler.set_epoch(2)
    assert list(sampler) == whole[4:]
    assert list(sampler) == whole  # set_start holds for one pass only


def test_ranks_share_kinds_and_split_samples(dataset):
    ranks = [KindBatchSampler(dataset, 2, 0, 1, (1, 1, 1), 4, rank=r, world=2) for r in (0, 1)]
    for a, b in zip(*[list(s) for s in ranks], strict=True):
        assert dataset.kind_of(a[0])[0] == dataset.kind_of(b[0])[0]
        assert not set(a) & set(b)


def test_the_curriculum_refuses_a_kind_the_corpus_lacks(corpus):
    cfg = PRESETS["cpu"]
    arrays = {"single": CorpusArrays(corpus / "single")}
    only_single = PretrainDataset(arrays, FakeBank(), GroupingSpec(cfg.num_points, cfg.num_groups, cfg.group_size),
                                  SamplePrepConfig(), seed=0)
    with pytest.raises(ValueError, match="needs multi batches"):
        KindBatchSampler(only_single, 2, 0, 0, (2, 1, 0), 4)


def test_items_are_repeatable_per_epoch(dataset):
    dataset.set_epoch(0)
    a, b = dataset[9], dataset[9]
    dataset.set_epoch(1)
    c = dataset[9]
    dataset.set_epoch(0)
    np.testing.assert_array_equal(a["points"], b["points"])
    assert not np.array_equal(a["points"], c["points"])  # another epoch, another rotation


def test_collated_kinds_carry_their_targets(dataset):
    single = PretrainBatch.collate([dataset[0], dataset[1]])
    assert single.kind == "single" and single.teacher.shape == (2, 384) and single.grasp_valid is None
    start = dataset.offsets["multi"][0]
    multi = PretrainBatch.collate([dataset[start], dataset[start + 1]])
    assert multi.points.shape == (2, 4096, 6) and multi.centre_idx.shape == (2, 128)
    assert multi.group_idx.shape == (2, 128, 32)
    for masks, features in zip(multi.instance_masks, multi.instance_features, strict=True):
        assert masks.shape[1] == 4096 and len(masks) == len(features) >= 3  # three objects (and the plane if kept)
        assert not (masks.sum(0) > 1).any()  # an instance per point at most
    assert multi.expression_valid.all() and multi.expression_target.any(-1).all()
    assert multi.expression_tokens.shape[:3] == multi.expression_padding.shape
    assert multi.expression_valid.shape == (2, 1)
    several = PretrainDataset(dataset.corpora, dataset.bank, dataset.grouping, SamplePrepConfig(), seed=0,
                              expressions_per_scene=3)
    batch = PretrainBatch.collate([several[start], several[start + 1]])
    assert batch.expression_valid.sum(1).tolist() == [2, 2]  # the synthetic scenes have two expressions each
    assert batch.expression_tokens.shape[1] == 2 and batch.expression_target.shape == (2, 2, 4096)
    grasp = PretrainBatch.collate([dataset[dataset.offsets["grasp"][0]]])
    assert grasp.kind == "grasp" and grasp.grasp_pose.shape == (1, 4096, 4, 4) and grasp.grasp_valid.any()
    assert grasp.grasp_neighbours is None  # one target per point unless asked
    neighbours = PretrainDataset(dataset.corpora, dataset.bank, dataset.grouping, SamplePrepConfig(), seed=0,
                                 grasp_neighbours=5)
    k = neighbours.offsets["grasp"][0]
    batch = PretrainBatch.collate([neighbours[k], neighbours[k + 1]])
    assert batch.grasp_neighbours.shape == (2, 4096, 5) and batch.grasp_neighbours.dtype == torch.long
    own = torch.arange(4096).expand(2, -1)
    assert torch.equal(batch.grasp_neighbours[..., 0], own)  # each point's own grasp first
    picked = torch.gather(batch.grasp_valid, 1, batch.grasp_neighbours.flatten(1)).view(2, 4096, 5)
    assert picked[batch.grasp_valid].all()  # a labelled point's candidates all have grasps
    with pytest.raises(ValueError, match="one kind"):
        PretrainBatch.collate([dataset[0], dataset[start]])


@pytest.fixture(scope="module")
def place_dataset(corpus):
    cfg = PRESETS["cpu"]
    arrays = {name: CorpusArrays(sub_corpus(corpus, name)) for name in ("single", "multi")}
    return PretrainDataset(arrays, FakeBank(), GroupingSpec(cfg.num_points, cfg.num_groups, cfg.group_size),
                           SamplePrepConfig(rotate=False), seed=0, places_per_scene=2)


@pytest.mark.parametrize("places", [False, True])
def test_every_kind_trains_its_tasks(dataset, place_dataset, places):
    torch.manual_seed(0)
    model = SugarPretrainModel(PRESETS["cpu"], PretrainHeadsConfig(place=places))
    objective = PretrainObjective(PretrainLossConfig())
    data = place_dataset if places else dataset
    for kind in ("single", "multi", "grasp"):
        start = data.offsets[kind][0]
        batch = PretrainBatch.collate([data[start], data[start + 1]])
        model.zero_grad()
        total, scalars = objective(model, batch, step=0)
        total.backward()
        trained = set(TASKS_OF[kind]) - ({"pla"} if not places else set())
        assert trained <= set(scalars) and not (set(TASK_NAMES) - trained) & set(scalars)
        assert np.isfinite(scalars["total"]) and scalars["total"] > 0
        assert model.encoder.tokenizer.stage1[0].weight.grad.abs().sum() > 0
        if kind == "multi" and places:
            assert model.place_offset[0].weight.grad.abs().sum() > 0 and scalars["pla"] > 0


def test_stage_one_trains_only_its_tasks_and_stage_two_all_of_weight_above_zero(dataset):
    torch.manual_seed(0)
    model = SugarPretrainModel(PRESETS["cpu"], PretrainHeadsConfig())
    objective = PretrainObjective(PretrainLossConfig(), stage1_steps=3, stage1_tasks=frozenset({"mpm"}))
    start = dataset.offsets["single"][0]
    batch = PretrainBatch.collate([dataset[start], dataset[start + 1]])
    for step, trained in ((0, {"mpm"}), (2, {"mpm"}), (3, {"mpm", "cml"})):
        model.zero_grad()
        total, scalars = objective(model, batch, step=step)
        total.backward()
        assert set(scalars) & set(TASK_NAMES) == trained, step
        cml_grad = model.cml_tokens.grad
        assert (cml_grad is not None and cml_grad.abs().sum() > 0) == ("cml" in trained), step
    with pytest.raises(ValueError, match="subset"):
        PretrainObjective(PretrainLossConfig(cml=0.0), stage1_steps=3, stage1_tasks=frozenset({"cml"}))


def test_place_targets_are_the_named_points_in_the_network_frame(place_dataset):
    start, size = place_dataset.offsets["multi"]
    multi = place_dataset.corpora["multi"]
    for i in range(size):
        item = place_dataset[start + i]
        prepared = prepare_sample(multi.sample(i), place_dataset.prep, np.random.default_rng([0, 0, start + i]))
        np.testing.assert_array_equal(item["points"], prepared.points)  # the same draws as the dataset's
        named = {text: np.asarray(point) for text, point, _, _ in multi.places(i)}
        assert 1 <= len(item["place_targets"]) <= 2
        for tokens, target in zip(item["place_tokens"], item["place_targets"], strict=True):
            world = target * prepared.radius + prepared.centre
            # the fake bank's tokens depend on a phrase's length only: one of those phrases is the one drawn
            candidates = [named[t] for t in named if torch.equal(place_dataset.bank.expression(t), tokens)]
            assert min(np.abs(world - point).max() for point in candidates) < 1e-9
    batch = PretrainBatch.collate([place_dataset[start], place_dataset[start + 1]])
    assert batch.place_tokens.shape[:2] == batch.place_target.shape[:2] == batch.place_valid.shape
    assert batch.radius.shape == (2,) and bool(batch.place_valid.any())


def test_sentence_embeddings_have_unit_rms():
    states = torch.randn(7, 384)
    feature = sentence_embedding(states)
    assert feature.pow(2).mean().sqrt().item() == pytest.approx(1.0, rel=1e-5)
    assert torch.allclose(torch.nn.functional.normalize(feature, dim=0),
                          torch.nn.functional.normalize(states.mean(0), dim=0), atol=1e-6)


def test_text_bank_is_cached_and_reloaded(tmp_path):
    class Counting:
        """A text encoder that counts its calls."""

        feature_dim = 8
        calls = 0

        def encode(self, texts):
            Counting.calls += 1
            return torch.ones(1, len(texts[0]), 8) * len(texts[0]), None

    bank = TextBank.build({"a cube", "a red cup"}, {"the cup"}, TextConfig(), encoder=Counting(), cache=tmp_path)
    assert Counting.calls == 3 and bank.expression("the cup").shape == (7, 8)
    again = TextBank.build({"a cube", "a red cup"}, {"the cup"}, TextConfig(), encoder=Counting(), cache=tmp_path)
    assert Counting.calls == 3  # read from the cache
    assert torch.equal(again.sentence("a cube"), bank.sentence("a cube"))
    with pytest.raises(KeyError, match="no sentence embedding"):
        bank.sentence("a sphere")


def test_each_place_kind_gets_its_phrases_and_the_side_draw_is_unchanged(corpus):
    cfg = PRESETS["cpu"]
    arrays = {name: CorpusArrays(sub_corpus(corpus, name)) for name in ("single", "multi")}
    grouping = GroupingSpec(cfg.num_points, cfg.num_groups, cfg.group_size)
    both = PretrainDataset(arrays, FakeBank(), grouping, SamplePrepConfig(), seed=0, places_per_scene=1,
                           place_kinds=PLACE_KINDS)
    sides = PretrainDataset(arrays, FakeBank(), grouping, SamplePrepConfig(), seed=0, places_per_scene=1)
    start, size = both.offsets["multi"]
    far = 0
    for k in range(start, start + size):
        item, side_item = both[k], sides[k]
        kinds = item["place_kinds"]
        assert kinds in (["side", "far_side"], ["side"], ["far_side"], [])
        # the side phrase is drawn first, as a side-only run draws it
        assert side_item["places"] == [t for t, kind in zip(item["places"], kinds, strict=True) if kind == "side"]
        far += kinds.count("far_side")
        named = {p.text: np.asarray(p.point) for p in arrays["multi"].places(k - start, PLACE_KINDS)}
        prepared = prepare_sample(arrays["multi"].sample(k - start), both.prep, np.random.default_rng([0, 0, k]))
        for text, target in zip(item["places"], item["place_targets"], strict=True):
            world = prepared.rotation @ named[text]
            np.testing.assert_allclose(target * prepared.radius + prepared.centre, world, atol=1e-9)
    assert far > 0
