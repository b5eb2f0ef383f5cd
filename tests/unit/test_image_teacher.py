"""The image teacher: a randomly initialised CLIP vision model saved to a directory stands in for the weights a user
supplies; its features of (synthetic) views are computed in resumable parts, and pre-training regresses them."""

import csv
import json
import math
import shutil

import numpy as np
import pytest
import torch

from sugar_policy.cli import main
from sugar_policy.model.pretrained import RunLayout
from sugar_policy.pretrain import image_teacher
from sugar_policy.pretrain.image_teacher import (
    CLIPImageEncoder,
    ImageTeacherError,
    compute_image_features,
    load_image_features,
    teacher_id,
)
from sugar_policy.pretrain.run import PretrainConfig, load_pretrained_model, pretrain
from sugar_policy.trainer import OptimConfig, TrainerConfig
from tests.unit.pretrain_corpus import write_pretrain_corpus

FEATURES = 16


def save_tiny_clip(directory, projection_dim=FEATURES):
    from transformers import CLIPVisionConfig, CLIPVisionModelWithProjection

    torch.manual_seed(0)
    config = CLIPVisionConfig(hidden_size=32, intermediate_size=64, num_hidden_layers=2, num_attention_heads=2,
                              image_size=32, patch_size=8, projection_dim=projection_dim)
    CLIPVisionModelWithProjection(config).save_pretrained(directory)
    return directory


@pytest.fixture(scope="module")
def clip(tmp_path_factory):
    return save_tiny_clip(tmp_path_factory.mktemp("clip"))


def fake_views(count, fail_after=None):
    """views(start) of a corpus of ``count`` samples: 3 pictures per sample that depend only on its index."""

    def views(start):
        for index in range(start, count):
            if fail_after is not None and index >= fail_after:
                raise KeyboardInterrupt
            yield index, np.random.default_rng(index).integers(0, 256, (3, 24, 24, 3), dtype=np.uint8)

    return views


def test_the_encoder_gives_unit_embeddings_and_the_directory_an_id(clip, tmp_path):
    encoder = CLIPImageEncoder(clip)
    pictures = np.random.default_rng(0).integers(0, 256, (2, 40, 40, 3), dtype=np.uint8)
    embeds = encoder.embed(pictures)
    assert embeds.shape == (2, FEATURES) and encoder.feature_dim == FEATURES
    torch.testing.assert_close(embeds.norm(dim=1), torch.ones(2))
    assert not torch.allclose(embeds[0], embeds[1])
    torch.testing.assert_close(encoder.embed(pictures), embeds)
    assert teacher_id(clip) == encoder.id
    other = save_tiny_clip(tmp_path / "other", projection_dim=8)
    assert teacher_id(other) != encoder.id
    with pytest.raises(ValueError, match="uint8"):
        encoder.embed(pictures.astype(np.float32))
    with pytest.raises(ImageTeacherError, match="config.json"):
        CLIPImageEncoder(tmp_path / "missing-weights")


def test_a_full_clip_model_directory_gives_its_vision_half(tmp_path):
    from transformers import CLIPConfig, CLIPModel

    torch.manual_seed(0)
    layers = dict(hidden_size=32, intermediate_size=64, num_hidden_layers=1, num_attention_heads=2)
    full = CLIPModel(CLIPConfig(text_config=layers, vision_config={**layers, "image_size": 32, "patch_size": 8},
                                projection_dim=FEATURES)).eval()
    full.save_pretrained(tmp_path / "full")
    encoder = CLIPImageEncoder(tmp_path / "full")
    pictures = np.random.default_rng(1).integers(0, 256, (2, 32, 32, 3), dtype=np.uint8)
    x = (torch.from_numpy(pictures).permute(0, 3, 1, 2).float() / 255 - encoder.mean) / encoder.std
    with torch.no_grad():
        expected = full.visual_projection(full.vision_model(pixel_values=x).pooler_output)
    torch.testing.assert_close(encoder.embed(pictures), torch.nn.functional.normalize(expected, dim=-1))


def test_features_resume_after_an_interruption_and_equal_an_uninterrupted_run(clip, tmp_path, monkeypatch):
    monkeypatch.setattr(image_teacher, "PART_SIZE", 2)
    root = write_pretrain_corpus(tmp_path / "corpus", single=5, multi=2, val=1)
    copy = tmp_path / "copy"
    shutil.copytree(root / "single", copy)
    encoder = CLIPImageEncoder(clip)
    straight = np.load(compute_image_features(root / "single", encoder, 5, fake_views(5), 24, progress=False))
    with pytest.raises(KeyboardInterrupt):
        compute_image_features(copy, encoder, 5, fake_views(5, fail_after=3), 24, progress=False)
    parts = sorted(p.name for p in (copy / "image_teacher" / encoder.id / "parts").iterdir())
    assert parts == ["part_00000.npy"]  # the finished part is kept, the unfinished one is not written
    resumed = np.load(compute_image_features(copy, encoder, 5, fake_views(5), 24, progress=False))
    np.testing.assert_array_equal(resumed, straight)
    assert straight.shape == (5, FEATURES) and straight.dtype == np.float16
    np.testing.assert_allclose(np.linalg.norm(straight.astype(np.float32), axis=1), math.sqrt(FEATURES), rtol=1e-2)
    assert not (copy / "image_teacher" / encoder.id / "parts").exists()
    with pytest.raises(ImageTeacherError, match="count"):
        compute_image_features(copy, encoder, 6, fake_views(6), 24, progress=False)
    with pytest.raises(ImageTeacherError, match="4 rows|5 rows"):
        load_image_features(copy, clip, 4)


def test_pretraining_regresses_the_image_features(clip, tmp_path):
    root = write_pretrain_corpus(tmp_path / "corpus", single=4, multi=4, val=2)
    trainer = TrainerConfig(steps=4, batch_size=2, save_every=4, log_every=1, device="cpu",
                            optim=OptimConfig(lr=1e-3, warmup_steps=1))
    config = PretrainConfig(data=str(root), out=str(tmp_path / "run"), stage1_share=0.5, val_samples=0,
                            image_teacher=str(clip), trainer=trainer)
    with pytest.raises(ImageTeacherError, match="sugar-bc image-teacher"):
        pretrain(config)
    assert not (tmp_path / "run").exists()  # refused before the run directory was made
    encoder = CLIPImageEncoder(clip)
    for name, count in (("single", 4), ("multi", 4)):
        compute_image_features(root / name, encoder, count, fake_views(count), 24, progress=False)
    pretrain(config)
    with open(RunLayout(tmp_path / "run").metrics) as handle:
        rows = list(csv.DictReader(handle))
    assert all(float(r["cml_image"]) > 0 and float(r["cml_text"]) > 0 for r in rows)
    saved = json.loads(RunLayout(tmp_path / "run").config.read_text())
    assert saved["pretrain"]["heads"]["image_teacher_dim"] == FEATURES
    model = load_pretrained_model(tmp_path / "run")
    assert model.img_head is not None and model.img_head.out_features == FEATURES


def test_the_cli_refuses_a_folder_without_corpora(clip, tmp_path, capsys):
    (tmp_path / "empty").mkdir()
    assert main(["image-teacher", "--data", str(tmp_path / "empty"), "--clip", str(clip)]) == 2
    assert "no corpus.json" in capsys.readouterr().err
    assert main(["image-teacher", "--data", str(tmp_path), "--clip", str(clip), "--image-size", "4"]) == 2
