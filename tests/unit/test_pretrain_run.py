"""``sugar-bc pretrain`` end to end on a tiny synthetic corpus: checkpoints, per-task metrics and validation, a
resumed run equal to an uninterrupted one, strict config reload, loading into the policy by name and shape, and
``pretrain-eval``'s report."""

import csv
import itertools
import json
import os
from dataclasses import replace
from pathlib import Path

import pytest
import torch
from safetensors.torch import load_file

from sugar_envs.options import EnvOptions
from sugar_envs.scenes.expressions import PLACE_KINDS
from sugar_policy.bc.train import TrainConfig, with_init_lr
from sugar_policy.cli import main
from sugar_policy.model.config import PRESETS, TextConfig
from sugar_policy.model.policy import SugarPolicy
from sugar_policy.model.pretrained import RunLayout, load_matching_parameters
from sugar_policy.pretrain.batch import SamplePrepConfig
from sugar_policy.pretrain.evaluate import (
    PretrainEvalConfig,
    evaluate_pretrained,
    format_report,
    swapped_grasps,
    target_group,
)
from sugar_policy.pretrain.masks import mask_iou, mask_iou_rows
from sugar_policy.pretrain.metrics import average_precision, picked_object_hits
from sugar_policy.pretrain.model import PretrainHeadsConfig
from sugar_policy.pretrain.objective import PretrainLossConfig
from sugar_policy.pretrain.run import PretrainConfig, load_pretrained_model, pretrain, saved_pretrain_config
from sugar_policy.trainer import OptimConfig, Trainer, TrainerConfig
from tests.unit.pretrain_corpus import scene, write_pretrain_corpus, write_sub_corpus


@pytest.fixture(scope="module")
def corpus(tmp_path_factory):
    root = write_pretrain_corpus(tmp_path_factory.mktemp("corpus"), single=6, multi=6, val=2)
    import numpy as np

    rng = np.random.default_rng(5)
    write_sub_corpus(root / "heldout-single", [scene(rng, i, 1, plane=False) for i in range(3)])
    write_sub_corpus(root / "heldout-multi", [scene(rng, i, 3) for i in range(3)])
    return root


def config_for(corpus, out, steps=6):
    trainer = TrainerConfig(steps=steps, batch_size=2, save_every=3, log_every=1, seed=0, device="cpu",
                            optim=OptimConfig(lr=1e-3, warmup_steps=1))
    return PretrainConfig(data=str(corpus), out=str(out), stage1_share=0.34, val_samples=2, trainer=trainer)


@pytest.fixture(scope="module")
def run(corpus, tmp_path_factory):
    out = tmp_path_factory.mktemp("runs") / "straight"
    pretrain(config_for(corpus, out))
    return out


def test_a_run_writes_checkpoints_metrics_and_validation(run):
    layout = RunLayout(run)
    assert [p.name for p in layout.intact_checkpoints()] == ["step_0000003", "step_0000006"]
    assert (run / "curves.png").stat().st_size > 1000
    marker = json.loads((layout.latest() / "pretrained.json").read_text())
    assert marker["format"] == "sugar-pretrain" and marker["step"] == 6
    with open(layout.metrics) as handle:
        rows = list(csv.DictReader(handle))
    assert [int(r["step"]) for r in rows] == [1, 2, 3, 4, 5, 6]
    assert rows[0]["ins"] == "" and float(rows[0]["mpm"]) > 0  # stage 1: single objects only
    assert any(r["ins"] for r in rows[2:]) and any(r["gps"] for r in rows[2:])
    with open(run / "validation.csv") as handle:
        val = list(csv.DictReader(handle))
    assert [int(r["step"]) for r in val] == [3, 6]
    for name in ("recognition_top1", "grounding_acc_50", "instances_iou", "single_mpm_xyz", "grasp_precision_at_10"):
        assert 0 <= float(val[-1][name]) <= 1 or name.endswith("xyz")
    saved = json.loads(layout.config.read_text())
    assert PretrainConfig.from_dict(saved["pretrain"]).trainer.steps == 6
    older = {k: v for k, v in saved["pretrain"].items() if k != "place_kinds"}  # saved before far-side places
    assert PretrainConfig.from_dict(older) == PretrainConfig.from_dict(saved["pretrain"])
    far = PretrainConfig.from_dict({**saved["pretrain"], "place_kinds": ["far_side"], "places_per_scene": 1})
    assert far.place_kinds == ("far_side",) and far == replace(far, place_kinds=("far_side",))
    with pytest.raises(ValueError, match="unknown"):
        PretrainConfig.from_dict({**saved["pretrain"], "colour": 1})


def test_a_resumed_run_equals_an_uninterrupted_one(corpus, run, tmp_path, monkeypatch):
    out = tmp_path / "interrupted"
    original = Trainer._save

    def save_then_die(self, model, optimizer, scheduler, step, save_model):
        original(self, model, optimizer, scheduler, step, save_model)
        if step == 3:
            raise KeyboardInterrupt

    monkeypatch.setattr(Trainer, "_save", save_then_die)
    with pytest.raises(KeyboardInterrupt):
        pretrain(config_for(corpus, out))
    monkeypatch.setattr(Trainer, "_save", original)
    with pytest.raises(FileExistsError, match="--resume"):
        pretrain(config_for(corpus, out))
    pretrain(config_for(corpus, out), resume=True)
    straight = load_file(str(RunLayout(run).latest() / "model.safetensors"))
    resumed = load_file(str(RunLayout(out).latest() / "model.safetensors"))
    assert straight.keys() == resumed.keys()
    for name in straight:
        torch.testing.assert_close(resumed[name], straight[name], rtol=0, atol=0, msg=name)
    with open(RunLayout(out).metrics) as handle:
        assert [int(r["step"]) for r in csv.DictReader(handle)] == [1, 2, 3, 4, 5, 6]  # no duplicate rows
    with pytest.raises(ValueError, match="stage1_share"):
        pretrain(replace(config_for(corpus, out), stage1_share=0.5), resume=True)


def test_the_policy_loads_the_encoder_decoder_and_text_projection(run):
    model = load_pretrained_model(run)
    policy = SugarPolicy(replace(PRESETS["cpu"], text_dim=384), TextConfig(), EnvOptions(), ("SugarReachTarget-v0",))
    report = load_matching_parameters(policy, run)
    loaded = set(report["loaded"])
    assert {"text_proj.weight", "text_pos", "encoder.blocks.0.attn.q.weight",
            "encoder.tokenizer.stage1.0.weight"} <= loaded
    assert any(k.startswith("decoder.cross_blocks") for k in loaded)
    assert "act_token" in report["not_in_checkpoint"] and "queries" in report["not_in_model"]
    assert not report["shape_mismatch"]
    own = policy.state_dict()
    for name, tensor in model.state_dict().items():
        if name in loaded:
            assert torch.equal(own[name], tensor), name


def test_a_pretrained_start_trains_at_a_lower_rate():
    config = TrainConfig(tasks=("SugarReachTarget-v0",), out="x", init="sugar-cpu",
                         trainer=TrainerConfig(optim=OptimConfig(lr=1e-4)))
    assert with_init_lr(config).trainer.optim.lr == pytest.approx(0.4e-4)
    with pytest.raises(ValueError, match="init_lr_scale"):
        replace(config, init_lr_scale=0.0)


def test_pretrain_eval_reports_the_four_tasks(run, corpus, tmp_path):
    out = tmp_path / "eval.json"
    report = evaluate_pretrained(PretrainEvalConfig(checkpoint=str(run), data=str(corpus), out=str(out),
                                                    samples=3, grasp_objects=0, device="cpu"))
    saved = json.loads(out.read_text())
    assert {"recognition", "grounding", "instances", "grasps"} <= set(saved) and saved == json.loads(
        json.dumps(report))
    assert set(saved["grounding"]) >= {"acc_25", "acc_50", "miou"}
    grounding = saved["grounding"]
    for value in (grounding["acc_25"], grounding["acc_50"], grounding["miou"], saved["instances"]["miou"],
                  grounding["acc_25_snapped"], grounding["acc_50_snapped"], grounding["miou_snapped"]):
        assert 0 <= value <= 1
    counts = {kind: grounding[f"expressions_{kind}"] for kind in ("attribute", "superlative", "relation")}
    assert sum(counts.values()) == grounding["expressions"]
    assert sum(n * grounding[f"acc_50_{k}"] for k, n in counts.items() if n) == pytest.approx(
        grounding["acc_50"] * grounding["expressions"])
    assert 0 <= grounding["pick"] <= 1 and sum(n * grounding[f"pick_{k}"] for k, n in counts.items() if n) == (
        pytest.approx(grounding["pick"] * grounding["expressions"]))
    groups = {g: grounding[f"expressions_{g}"] for g in ("unseen_category", "unseen_colour")}
    assert sum(groups.values()) == grounding["expressions"]
    assert sum(n * grounding[f"acc_50_{g}"] for g, n in groups.items() if n) == pytest.approx(
        grounding["acc_50"] * grounding["expressions"])
    assert saved["recognition"]["chance_top1"] == pytest.approx(1 / saved["meta"]["categories"])
    recognised = saved["recognition"]
    assert sum(recognised[f"{group}_samples"] for group in saved["recognition_errors"]) == 3
    for group, errors in saved["recognition_errors"].items():  # the wrong answers add up to 1 - top-1
        wrong = sum(row["wrong"] for row in errors)
        samples = recognised[f"{group}_samples"]
        assert wrong == (round((1 - recognised[f"{group}_top1"]) * samples) if samples else 0)
        for row in errors:
            assert row["wrong"] == sum(row["named"].values()) <= row["samples"] and row["category"] not in row["named"]
    assert saved["instances"]["instances"] == 9  # three scenes of three objects
    assert saved["grasps"] == saved["grasp_categories"] == {}  # grasp_objects=0 skips the simulator
    lines = format_report(report).splitlines()
    names = [name for task in ("recognition", "grounding", "instances", "grasps") for name in saved[task]]
    assert len(lines) == 1 + len(names) and len({len(line) for line in lines}) == 1  # one column, every name fits


def test_pretrain_eval_on_the_validation_split_reports_seen_objects(run, corpus, tmp_path):
    report = evaluate_pretrained(PretrainEvalConfig(checkpoint=str(run), data=str(corpus), split="val",
                                                    out=str(tmp_path / "val.json"), samples=2, grasp_objects=0,
                                                    device="cpu"))
    assert report["meta"]["split"] == "val" and report["recognition"]["seen_samples"] == 2
    assert "unseen_colour_top1" not in report["recognition"]
    assert report["grounding"]["expressions_seen"] == report["grounding"]["expressions"] > 0
    with pytest.raises(ValueError, match="split"):
        PretrainEvalConfig(checkpoint=str(run), data=str(corpus), split="train", out=str(tmp_path / "x.json"))


def test_a_grounding_target_is_grouped_by_whether_training_saw_its_category():
    meta = {"objects": [{"instance_id": 1, "category": "capsule"}, {"instance_id": 2, "category": "cube"}],
            "expressions": [["the blue capsule", 1], ["the cube left of the capsule", 2]]}
    assert target_group(meta, "the blue capsule", {"capsule"}) == "unseen_category"
    assert target_group(meta, "the cube left of the capsule", {"capsule"}) == "unseen_colour"
    assert target_group(meta, "the blue capsule", {"capsule"}, "val") == "seen"


def test_cli_refuses_bad_options(corpus, tmp_path, capsys):
    assert main(["pretrain", "--data", str(corpus), "--out", str(tmp_path / "r"), "--stage1-share", "2"]) == 2
    assert "stage1_share" in capsys.readouterr().err
    assert main(["pretrain", "--data", str(corpus), "--out", str(tmp_path / "r"), "--stage1-tasks", "mpm", "gps"]) == 2
    assert "stage1_tasks" in capsys.readouterr().err
    for width in ("0.08", "-0.01"):
        assert main(["pretrain", "--data", str(corpus), "--out", str(tmp_path / "r"), "--grasp-min-width", width]) == 2
        assert "grasp_min_width" in capsys.readouterr().err
    assert main(["pretrain", "--data", str(tmp_path / "none"), "--out", str(tmp_path / "r2")]) == 2
    assert "no sub-corpus" in capsys.readouterr().err
    assert not (tmp_path / "r2").exists()


def test_a_grasp_width_filter_trains_and_is_saved(corpus, tmp_path):
    config = replace(config_for(corpus, tmp_path / "wide"), grasp_min_width=0.02)
    pretrain(config)
    with open(RunLayout(config.out).metrics) as handle:
        assert [r["gps"] != "" for r in csv.DictReader(handle)].count(True) >= 1  # grasp batches still train
    assert saved_pretrain_config(Path(config.out)).grasp_min_width == 0.02


def test_stage_one_can_train_masked_points_alone(corpus, tmp_path):
    config = replace(config_for(corpus, tmp_path / "mpm-first"), stage1_tasks=("mpm",))  # stage 1: steps 1-2
    pretrain(config)
    with open(RunLayout(config.out).metrics) as handle:
        rows = {int(r["step"]): r for r in csv.DictReader(handle)}
    assert [bool(rows[step]["cml"]) for step in range(1, 7)] == [False, False, True, True, False, True]
    assert all(rows[step]["mpm"] for step in (1, 2, 3, 6))  # single and multi batches, in both stages
    assert saved_pretrain_config(Path(config.out)).stage1_tasks == ("mpm",)
    with pytest.raises(ValueError, match="stage1_tasks"):
        replace(config, stage1_tasks=("mpm", "gps"))
    with pytest.raises(ValueError, match="stage 1 trains nothing"):
        replace(config, stage1_tasks=("cml",), loss=PretrainLossConfig(cml=0.0))
    assert replace(config, stage1_share=0.0, stage1_tasks=("cml",), loss=PretrainLossConfig(cml=0.0))


def test_swapped_grasps_take_the_rotation_of_one_grasp_and_the_position_of_the_other():
    predicted, topdown = torch.randn(3, 4, 4).double().numpy(), torch.randn(3, 4, 4).double().numpy()
    swapped = swapped_grasps(predicted, topdown)
    at_centroid, at_predicted = swapped["predicted_rotation_at_centroid"], swapped["topdown_at_predicted_position"]
    for k in range(3):
        assert (at_centroid[k, :3, :3] == predicted[k, :3, :3]).all()
        assert (at_centroid[k, :3, 3] == topdown[k, :3, 3]).all()
        assert (at_predicted[k, :3, :3] == topdown[k, :3, :3]).all()
        assert (at_predicted[k, :3, 3] == predicted[k, :3, 3]).all()
    before = predicted.copy()
    at_centroid[0, 0, 0] = 99.0
    assert (predicted == before).all()  # copies: the caller's grasps stay as they were


def test_average_precision_and_iou_by_hand():
    # ranked hits T, F, T of 2 positives: precision 1 at recall 0.5, 2/3 at recall 1
    assert average_precision([0.9, 0.8, 0.7], [True, False, True], 2) == pytest.approx(0.5 * 1 + 0.5 * 2 / 3)
    assert average_precision([0.9], [True], 4) == pytest.approx(0.25)
    a = torch.tensor([[1, 1, 0, 0], [0, 0, 0, 0]], dtype=torch.bool)
    b = torch.tensor([[1, 0, 1, 0]], dtype=torch.bool)
    assert mask_iou(a, b).tolist() == [[pytest.approx(1 / 3)], [0.0]]


def test_batched_and_row_iou_match_a_loop():
    generator = torch.Generator().manual_seed(0)
    pred = torch.rand(2, 3, 9, generator=generator) > 0.5
    target = torch.rand(2, 4, 9, generator=generator) > 0.6
    target[1, 2] = False  # an empty mask
    iou = mask_iou(pred, target)
    for b, p, k in itertools.product(range(2), range(3), range(4)):
        union = (pred[b, p] | target[b, k]).sum().item()
        expected = (pred[b, p] & target[b, k]).sum().item() / union if union else 0.0
        assert iou[b, p, k].item() == pytest.approx(expected)
    rows = mask_iou_rows(pred[0], target[0, :3])
    assert rows.tolist() == pytest.approx([iou[0, e, e].item() for e in range(3)])


def test_the_picked_object_is_the_one_with_the_highest_mean_logit_by_hand():
    objects = torch.tensor([[1, 1, 0, 0, 0], [0, 0, 1, 1, 1]], dtype=torch.bool)  # two objects of five points
    target = torch.tensor([[0, 0, 1, 1, 1]] * 3, dtype=torch.bool)  # each expression names the second
    logits = torch.tensor([[5.0, -9.0, 1.0, 1.0, 1.0],   # means -2 and 1: the second, a hit
                           [3.0, 3.0, 4.0, 0.0, -1.0],    # means 3 and 1: the first, a miss (one point is higher)
                           [-1.0, -1.0, -2.0, -2.0, -2.0]])  # all negative: the first has the higher mean, a miss
    assert picked_object_hits(logits, target, [objects] * 3).tolist() == [1.0, 0.0, 0.0]
    assert picked_object_hits(logits[:1], target[:1], [objects[:0]]).tolist() == [0.0]  # no object: a miss


def test_torchrun_two_gloo_ranks_pretrain_identically(corpus, tmp_path):
    import subprocess
    import sys

    command = [sys.executable, "-m", "torch.distributed.run", "--nproc_per_node", "2", "--master_port", "29541",
               "-m", "sugar_policy.cli", "pretrain", "--data", str(corpus), "--out", str(tmp_path / "ddp"),
               "--steps", "5", "--batch-size", "1", "--stage1-share", "0.2", "--save-every", "5", "--val-samples",
               "1", "--threads", "1", "--device", "cpu"]
    out = subprocess.run(command, capture_output=True, text=True, timeout=600)
    assert out.returncode == 0, out.stderr[-3000:]
    checksums = json.loads((tmp_path / "ddp" / "ddp_sync.json").read_text())["checksums"]
    assert len(checksums) == 2 and checksums[0] == checksums[1]
    with open(tmp_path / "ddp" / "metrics.csv") as handle:
        rows = list(csv.DictReader(handle))
    assert rows[-1]["step"] == "5" and any(r["gps"] for r in rows) and any(r["reg"] for r in rows)


def test_a_run_that_grounds_places(corpus, tmp_path):
    with pytest.raises(ValueError, match="no-rotate"):
        replace(config_for(corpus, tmp_path / "bad"), places_per_scene=1)
    for kinds in [(), ("side", "side"), ("beside",)]:
        with pytest.raises(ValueError, match="place_kinds"):
            replace(config_for(corpus, tmp_path / "bad"), place_kinds=kinds)
    assert replace(config_for(corpus, tmp_path / "far"), places_per_scene=1, place_kinds=("far_side",)).prep.rotate
    out = tmp_path / "places"
    config = replace(config_for(corpus, out), places_per_scene=2, place_kinds=PLACE_KINDS,
                     prep=SamplePrepConfig(rotate=False))
    pretrain(config)
    with open(RunLayout(out).metrics) as handle:
        assert any(row["pla"] for row in csv.DictReader(handle))
    with open(out / "validation.csv") as handle:
        last = list(csv.DictReader(handle))[-1]
    assert float(last["place_error_cm"]) > 0 and 0 <= float(last["place_acc_5cm"]) <= 1
    model = load_pretrained_model(out)
    assert model.heads.place and "place_offset.0.weight" in model.state_dict()
    report = evaluate_pretrained(PretrainEvalConfig(checkpoint=str(out), data=str(corpus),
                                                    out=str(tmp_path / "eval.json"), samples=3, grasp_objects=0,
                                                    device="cpu"))
    places = report["places"]
    assert places["phrases_side"] == 3 and places["error_cm"] > 0
    assert places["phrases"] == places["phrases_side"] + places["phrases_far_side"] > 3
    policy = SugarPolicy(replace(PRESETS["cpu"], text_dim=384), TextConfig(), EnvOptions(), ("SugarReachTarget-v0",))
    report = load_matching_parameters(policy, out)
    assert "place_offset.0.weight" in report["not_in_model"] and "text_proj.weight" in report["loaded"]


def test_a_run_from_another_runs_weights_with_the_choice_loss(corpus, run, tmp_path):
    out = tmp_path / "continued"
    config = replace(config_for(corpus, out, steps=1), init=str(run), stage1_share=0.0, mix=(0, 1, 0),
                     loss=PretrainLossConfig(reg_choice=1.0))
    pretrain(config)
    source = load_file(str(RunLayout(run).latest() / "model.safetensors"))
    continued = load_file(str(RunLayout(out).latest() / "model.safetensors"))
    # one AdamW step of lr 1e-3 moves each weight by about 1e-3 at most: it started from the source's weights
    weights = {name for name, _ in load_pretrained_model(run).named_parameters()} & source.keys()  # no BN stats
    assert max(float((continued[k] - source[k]).abs().max()) for k in weights) < 2e-3
    with open(RunLayout(out).metrics) as handle:
        row = next(csv.DictReader(handle))
    assert float(row["reg_choice"]) > 0 and float(row["reg"]) > float(row["reg_bce"]) + float(row["reg_dice"])
    with pytest.raises(ValueError, match=r"heads differ .*place"):
        pretrain(replace(config_for(corpus, tmp_path / "other"), init=str(run), places_per_scene=1,
                         place_kinds=("far_side",)))
    assert not (tmp_path / "other").exists()


def test_a_run_may_add_the_point_refinement_to_weights_made_without_it(corpus, run, tmp_path, capsys):
    from sugar_policy.pretrain.run import load_initial_weights

    out = tmp_path / "refined"
    pretrain(replace(config_for(corpus, out, steps=1), init=str(run), heads=PretrainHeadsConfig(point_refine=True)))
    assert "4 tensors start fresh (point_refine.0.bias, point_refine.0.weight, point_refine.2.bias" in \
        capsys.readouterr().out
    source = load_file(str(RunLayout(run).latest() / "model.safetensors"))
    continued = load_file(str(RunLayout(out).latest() / "model.safetensors"))
    assert {k for k in continued if k not in source} == {f"point_refine.{i}.{p}" for i in (0, 2)
                                                        for p in ("weight", "bias")}
    weights = {name for name, _ in load_pretrained_model(run).named_parameters()} & source.keys()  # no BN stats
    assert max(float((continued[k] - source[k]).abs().max()) for k in weights) < 2e-3  # one step from the source's
    assert load_pretrained_model(out).heads.point_refine
    policy = SugarPolicy(replace(PRESETS["cpu"], text_dim=384), TextConfig(), EnvOptions(), ("SugarReachTarget-v0",))
    report = load_matching_parameters(policy, out)  # the policy has no point features: the refinement stays out
    assert "point_refine.0.weight" in report["not_in_model"] and "encoder.blocks.0.attn.q.weight" in report["loaded"]
    assert not report["shape_mismatch"]
    with pytest.raises(ValueError, match=r"heads differ .*point_refine"):  # refined weights into a plain run
        pretrain(replace(config_for(corpus, tmp_path / "plain"), init=str(out)))
    assert not (tmp_path / "plain").exists()
    plain = load_pretrained_model(run)
    with pytest.raises(ValueError, match="do not fit"):  # only the refinement may be missing
        load_initial_weights(plain, {k: v for k, v in source.items() if not k.startswith("grasp_head.")})


def test_grasp_neighbours_score_each_point_against_the_nearest_of_its_neighbours_grasps(corpus, run, tmp_path):
    poses = {}
    for count in (1, 8):
        out = tmp_path / f"candidates-{count}"
        pretrain(replace(config_for(corpus, out, steps=1), init=str(run), stage1_share=0.0, mix=(0, 0, 1),
                         loss=PretrainLossConfig(grasp_neighbours=count)))
        assert json.loads((out / "config.json").read_text())["pretrain"]["loss"]["grasp_neighbours"] == count
        with open(RunLayout(out).metrics) as handle:
            row = next(csv.DictReader(handle))
        poses[count] = float(row["gps_pose"])
    assert 0 < poses[8] < poses[1]  # the same first batch and weights: the nearest of 8 grasps is nearer
    for bad in (0, True, 2.0):
        with pytest.raises(ValueError, match="grasp_neighbours"):
            PretrainLossConfig(grasp_neighbours=bad)


def test_a_frozen_patch_embedding_keeps_its_starting_weights(corpus, run, tmp_path):
    out = tmp_path / "frozen"
    pretrain(replace(config_for(corpus, out, steps=2), init=str(run), freeze=("encoder.tokenizer",)))
    source = load_file(str(RunLayout(run).latest() / "model.safetensors"))
    frozen = load_file(str(RunLayout(out).latest() / "model.safetensors"))
    weights = {name for name, _ in load_pretrained_model(run).named_parameters()} & source.keys()  # no BN stats
    tokenizer = {name for name in weights if name.startswith("encoder.tokenizer.")}
    assert len(tokenizer) == 13 and all(torch.equal(frozen[k], source[k]) for k in tokenizer)
    assert max(float((frozen[k] - source[k]).abs().max()) for k in weights - tokenizer) > 0
    assert json.loads((out / "config.json").read_text())["pretrain"]["freeze"] == ["encoder.tokenizer"]
    with pytest.raises(ValueError, match=r"freeze \['encoder.tokeniser'\] match no parameter"):
        pretrain(replace(config_for(corpus, tmp_path / "typo"), freeze=("encoder.tokeniser",)))
    assert not (tmp_path / "typo").exists()
    with pytest.raises(ValueError, match="dotted parameter-name prefixes"):
        replace(config_for(corpus, tmp_path / "bad"), freeze=("encoder.",))


def test_shipping_the_same_run_twice_writes_the_same_bytes(run, corpus, tmp_path):
    """Under two hash seeds, as two shells would run it: the file's header names the shared tensors in a fixed
    order, so the hash a provenance records is the one a re-ship gives."""
    import subprocess
    import sys

    from sugar_policy.pretrain.shipped import sha256_of

    evaluation = tmp_path / "eval.json"
    evaluate_pretrained(PretrainEvalConfig(checkpoint=str(run), data=str(corpus), out=str(evaluation), samples=2,
                                           grasp_objects=0, device="cpu"))
    scripts = Path(__file__).resolve().parents[2] / "scripts"
    hashes = []
    for seed in ("0", "3"):
        code = (f"import sys; sys.path.insert(0, {str(scripts)!r}); from ship_pretrained import ship; "
                f"ship({str(run)!r}, 'sugar-cpu', {str(evaluation)!r}, 'abc', ['x'], 1.0, "
                f"root=__import__('pathlib').Path({str(tmp_path / seed)!r}), fp32=['encoder'])")
        subprocess.run([sys.executable, "-c", code], check=True, env={**os.environ, "PYTHONHASHSEED": seed})
        hashes.append(sha256_of(tmp_path / seed / "sugar-cpu" / "model.safetensors"))
    assert hashes[0] == hashes[1]


def test_shipping_a_run_writes_fp16_weights_but_fp32_prefixes_with_their_hash_and_provenance(run, corpus, tmp_path):
    import importlib.util

    from sugar_policy.pretrain.shipped import sha256_of

    path = Path(__file__).resolve().parents[2] / "scripts" / "ship_pretrained.py"
    spec = importlib.util.spec_from_file_location("ship_pretrained", path)
    script = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(script)
    evaluation = tmp_path / "eval.json"
    evaluate_pretrained(PretrainEvalConfig(checkpoint=str(run), data=str(corpus), out=str(evaluation), samples=2,
                                           grasp_objects=0, device="cpu"))
    stray = corpus / "multi-3k"  # a sub-corpus beside the read ones, which training never saw
    stray.symlink_to(corpus / "multi")
    try:
        target = script.ship(run, "sugar-cpu", evaluation, "abc123", ["sugar-bc pretrain ..."], 12.5,
                             notes=["a test run"], root=tmp_path / "weights")
    finally:
        stray.unlink()
    record = json.loads((target / "provenance.json").read_text())
    assert record["sha256"] == sha256_of(target / "model.safetensors") and record["notes"] == ["a test run"]
    assert record["steps"] == 6 and record["commit"] == "abc123" and {"single", "multi"} <= set(record["corpus"])
    assert "multi-3k" not in record["corpus"]
    assert {t.dtype for t in load_file(target / "model.safetensors").values() if t.is_floating_point()} == {
        torch.float16}
    shipped, original = load_pretrained_model(target), load_pretrained_model(run)
    key = "encoder.blocks.0.attn.q.weight"
    assert torch.equal(shipped.state_dict()[key], original.state_dict()[key].half().float())
    assert record["float32"] == []
    kept = script.ship(run, "sugar-cpu", evaluation, "abc123", ["x"], 1.0, root=tmp_path / "mixed",
                       fp32=["encoder", "grasp_head"])
    stored = load_file(kept / "model.safetensors")
    for name, tensor in stored.items():
        if tensor.is_floating_point():
            in_fp32 = name.split(".")[0] in ("encoder", "grasp_head") or name.startswith("decoder.norm.")
            assert tensor.dtype == (torch.float32 if in_fp32 else torch.float16), name
    assert json.loads((kept / "provenance.json").read_text())["float32"] == ["encoder", "grasp_head"]
    mixed = load_pretrained_model(kept)
    for name, tensor in original.state_dict().items():  # fp32 tensors exact, the encoder's shared norm with them
        exact = name.split(".")[0] in ("encoder", "grasp_head") or name.startswith("decoder.norm.")
        expected = tensor if exact or not tensor.is_floating_point() else tensor.half().float()
        assert torch.equal(mixed.state_dict()[name], expected), name
    with pytest.raises(ValueError, match=r"--fp32 \['encoders'\] match no tensor"):
        script.ship(run, "sugar-cpu", evaluation, "abc123", ["x"], 1.0, root=tmp_path / "typo", fp32=["encoders"])
    with pytest.raises(ValueError, match="bytes, over the"):
        script.ship(run, "sugar-cpu", evaluation, "abc123", ["x"], 1.0, root=tmp_path / "big", fp32=["encoder"],
                    max_bytes=1000)
    assert not (tmp_path / "typo").exists() and not (tmp_path / "big" / "sugar-cpu").exists()
    stale = json.loads(evaluation.read_text())
    stale["meta"]["step"] = 3
    evaluation.write_text(json.dumps(stale))
    with pytest.raises(ValueError, match="scored step 3"):
        script.ship(run, "sugar-cpu", evaluation, "def456", ["x"], 1.0, root=tmp_path / "weights")
    assert json.loads((target / "provenance.json").read_text())["commit"] == "abc123"  # the earlier one is kept
    with pytest.raises(ValueError, match="not a shipped name"):
        script.ship(run, "mine", evaluation, "abc123", ["x"], 1.0, root=tmp_path / "weights")


def test_recognition_errors_count_wrong_answers_per_object_by_hand():
    from sugar_policy.pretrain.evaluate import format_recognition_errors, recognition_errors

    answered = [("blob", "white", "domino"), ("blob", "white", "block"), ("blob", "white", "domino"),
                ("blob", "white", "blob"), ("cup", "red", "cup"), ("cube", "teal", "block")]
    errors = recognition_errors(answered)
    assert errors == [{"category": "blob", "colour": "white", "samples": 4, "wrong": 3,
                       "named": {"domino": 2, "block": 1}},
                      {"category": "cube", "colour": "teal", "samples": 1, "wrong": 1, "named": {"block": 1}}]
    text = format_recognition_errors({"recognition_errors": {"unseen_colour": errors}}, rows=1)
    assert text == "recognition errors (unseen_colour): blob/white 3 of 4: domino 2, block 1"


def test_grasp_categories_pool_the_trials_of_each_category_by_hand():
    from sugar_policy.pretrain.evaluate import category_lift_rates, format_grasp_categories

    floating = (["bear", "cup", "bear"], [(1, 4), (0, 4), (3, 4)], [(4, 4), (1, 4), (3, 4)])
    table = (["bear"], [(2, 4)], [(3, 4)])
    rows = category_lift_rates({"": floating, "table_": table})
    assert list(rows) == ["bear", "cup"]  # the most objects first
    assert rows["bear"] == {"objects": 2, "predicted_lift_rate": 0.5, "random_lift_rate": 0.875,
                            "table_objects": 1, "table_predicted_lift_rate": 0.5, "table_random_lift_rate": 0.75}
    assert rows["cup"] == {"objects": 1, "predicted_lift_rate": 0.0, "random_lift_rate": 0.25}
    text = format_grasp_categories({"grasp_categories": rows, "meta": {"heldout_categories": ["bear"]}})
    assert text.splitlines() == ["grasps (bear, held-out category) 2 objects: predicted 0.500, random 0.875",
                                 "grasps (cup) 1 objects: predicted 0.000, random 0.250"]
    with pytest.raises(ValueError, match="2 categories for 3"):
        category_lift_rates({"": (["bear", "cup"], floating[1], floating[2])})


def test_the_colour_bias_benchmark_scores_the_objects_as_rendered_as_pretrain_eval_does(run, corpus, tmp_path):
    from benchmarks.colour_bias import AS_RENDERED
    from benchmarks.colour_bias import main as colour_bias

    out = tmp_path / "bias.json"
    report = colour_bias(["--checkpoint", str(run), "--data", str(corpus), "--colours", "red", "azure",
                          "--out", str(out)])
    assert [row["colour"] for row in report["rows"]] == [AS_RENDERED, "red", "azure"] and out.exists()
    evaluated = evaluate_pretrained(PretrainEvalConfig(checkpoint=str(run), data=str(corpus),
                                                       out=str(tmp_path / "eval.json"), grasp_objects=0,
                                                       device="cpu"))
    assert report["samples"] == evaluated["recognition"]["unseen_colour_samples"] == 3
    assert report["rows"][0]["top1"] == pytest.approx(evaluated["recognition"]["unseen_colour_top1"])
    for row in report["rows"]:
        assert sum(c["samples"] for c in row["per_category"].values()) == 3


def test_the_grasp_rate_difference_resamples_objects():
    import numpy as np

    from sugar_policy.pretrain.evaluate import rate_difference_interval

    same = [(3, 4), (1, 4), (4, 4)]
    assert rate_difference_interval(same, same, np.random.default_rng(0)) == (0.0, 0.0, 0.0)
    point, low, high = rate_difference_interval([(4, 4), (4, 4)], [(0, 4), (4, 4)], np.random.default_rng(0))
    assert point == 0.5 and (low, high) == (0.0, 1.0)  # resampling objects: [1, 1], [1, 2] or [2, 2] -> 1, 0.5, 0
    assert all(np.isnan(rate_difference_interval([(1, 2)], [(0, 0)], np.random.default_rng(0))))  # no random trial
    # an object without random trials (a cone: no library grasps) leaves the predicted side too
    assert rate_difference_interval([(4, 4), (2, 4)], [(0, 0), (1, 4)], np.random.default_rng(0)) == (0.25, 0.25, 0.25)
    with pytest.raises(ValueError, match="same objects"):
        rate_difference_interval([(1, 2)], [(1, 2), (0, 2)], np.random.default_rng(0))
