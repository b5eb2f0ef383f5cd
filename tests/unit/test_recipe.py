"""The pieces of the ten-task recipe: balanced task sampling, the position weight, the drop-path override and
named recipes that set defaults which every option can still override. Synthetic demos, no simulator."""

import json
from collections import Counter

import pytest
import torch

from sugar_policy.bc.dataset import KeystepDataset
from sugar_policy.bc.demo_format import consolidate, file_metadata, write_part
from sugar_policy.bc.train import RECIPES, TrainConfig, model_config_of, recipe_config, replace_nested, train
from sugar_policy.cli import parse_command
from sugar_policy.model.policy import PolicyOutput, policy_loss
from sugar_policy.model.pretrained import RunLayout
from sugar_policy.trainer import OptimConfig, TrainerConfig, WeightedEpochSampler
from tests.unit.test_demo_format import OPTIONS, make_episode

LONG, SHORT = "SugarPickLift-v0", "SugarReachTarget-v0"


@pytest.fixture(scope="module")
def two_tasks(tmp_path_factory):
    """Two tasks with 5 and 1 keysteps per episode, 3 episodes each."""
    directory = tmp_path_factory.mktemp("demos")
    for task, steps in ((LONG, 5), (SHORT, 1)):
        meta = file_metadata(task, OPTIONS, "0.1.0", "abc")
        for seed in range(3):
            write_part(directory, task, meta, make_episode(seed, steps=steps, n=32))
        consolidate(directory, task, meta)
    return directory


def test_balanced_weights_give_each_task_the_same_share(two_tasks):
    data = KeystepDataset(two_tasks, [LONG, SHORT], num_points=16, balance_tasks=True)
    weights = data.sample_weights()
    task_of = [data.episode_task[item.episode] for item in data.items]
    assert Counter(task_of) == {0: 15, 1: 3}
    share = [float(weights[torch.tensor(task_of) == t].sum() / weights.sum()) for t in (0, 1)]
    assert share == pytest.approx([0.5, 0.5])
    assert KeystepDataset(two_tasks, [LONG, SHORT], num_points=16).sample_weights() is None


def test_weighted_sampler_draws_in_proportion_repeats_per_epoch_and_splits_ranks():
    weights = torch.tensor([1.0] * 15 + [5.0] * 3)  # the two tasks above, balanced
    sampler = WeightedEpochSampler(weights, seed=3)
    draws = []
    for epoch in range(400):
        sampler.set_epoch(epoch)
        draws += list(sampler)
    assert len(draws) == 400 * 18
    assert sum(d >= 15 for d in draws) / len(draws) == pytest.approx(0.5, abs=0.02)
    sampler.set_epoch(7)
    first = list(sampler)
    assert first == list(sampler)  # same seed and epoch: the same order (a resumed run repeats it)
    sampler.set_epoch(8)
    assert first != list(sampler)
    ranks = [WeightedEpochSampler(weights, seed=3, rank=r, world=2) for r in (0, 1)]
    for r in ranks:
        r.set_epoch(7)
    assert sorted(list(ranks[0]) + list(ranks[1])) == sorted(first)
    assert len(ranks[0]) == 9
    with pytest.raises(ValueError, match="weights"):
        WeightedEpochSampler(torch.tensor([0.0, 0.0]), seed=0)


def test_position_weight_scales_only_the_position_term():
    target = torch.tensor([[0.1, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0]])
    output = PolicyOutput(position=torch.zeros(1, 3), quaternion=torch.tensor([[0.0, 1.0, 0.0, 0.0]]),
                          open_logit=torch.zeros(1), heatmap=torch.ones(1, 1), offset=torch.zeros(1, 3))
    plain, weighted = policy_loss(output, target), policy_loss(output, target, position_weight=10.0)
    assert torch.isclose(weighted.position, plain.position)
    assert torch.isclose(weighted.total - plain.total, 9 * plain.position)


def test_drop_path_override_replaces_the_presets_rate():
    base = TrainConfig(tasks=(LONG,), out="x")
    assert model_config_of(base, 384).drop_path == 0.2
    assert model_config_of(TrainConfig(tasks=(LONG,), out="x", drop_path=0.0), 384).drop_path == 0.0
    for bad in ({"drop_path": 1.0}, {"position_weight": 0.0}, {"recipe": "nope"}):
        with pytest.raises(ValueError):
            TrainConfig(tasks=(LONG,), out="x", **bad)


def test_a_recipe_sets_defaults_that_every_option_still_overrides():
    recipe = RECIPES["multitask-cpu"]
    parsed = parse_command("train", ["--recipe", "multitask-cpu", "--tasks", "all", "--out", "run"]).config
    assert parsed == recipe_config("multitask-cpu", tasks=("all",), out="run")
    assert parsed.recipe == "multitask-cpu" and parsed.balance_tasks == recipe["balance_tasks"]
    assert parsed.trainer.optim.lr == recipe["trainer"]["optim"]["lr"] != OptimConfig().lr
    assert parsed.trainer.steps == recipe["trainer"]["steps"]
    overridden = parse_command("train", ["--recipe=multitask-cpu", "--tasks", "all", "--out", "run", "--lr", "1e-3",
                                         "--no-balance-tasks", "--steps", "7"]).config
    assert (overridden.trainer.optim.lr, overridden.balance_tasks, overridden.trainer.steps) == (1e-3, False, 7)
    assert overridden.trainer.minutes == recipe["trainer"]["minutes"]  # the rest keeps the recipe's values
    plain = parse_command("train", ["--tasks", "all", "--out", "run"]).config
    assert plain.recipe is None and plain.trainer == TrainerConfig()
    with pytest.raises(SystemExit):  # --tasks and --out stay required under a recipe
        parse_command("train", ["--recipe", "multitask-cpu", "--out", "run"])
    with pytest.raises(ValueError, match="unknown recipe"):
        recipe_config("nope")


def test_a_balanced_run_records_its_recipe_and_trains(two_tasks, tmp_path):
    config = recipe_config("multitask-cpu", tasks=(LONG, SHORT), out=str(tmp_path / "run"), data=str(two_tasks),
                           demos=3)
    small = TrainerConfig(steps=3, batch_size=4, log_every=1, save_every=3, device="cpu",
                          optim=OptimConfig(warmup_steps=1, lr=config.trainer.optim.lr))
    from dataclasses import replace

    train(replace(config, trainer=small))
    saved = json.loads(RunLayout(tmp_path / "run").config.read_text())["train"]
    assert saved["recipe"] == "multitask-cpu" and saved["balance_tasks"] is True
    assert RunLayout(tmp_path / "run").latest().name == "step_0000003"


def test_heatmap_loss_is_lowest_when_the_heatmap_sits_at_the_target():
    centres = torch.tensor([[[0.0, 0.0, 0.0], [0.5, 0.0, 0.0], [1.0, 0.0, 0.0]]])
    target = torch.tensor([[0.5, 0.01, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0]])

    def output(heatmap):
        return PolicyOutput(position=target[:, :3], quaternion=target[:, 3:7], open_logit=torch.full((1,), 9.0),
                            heatmap=torch.tensor([heatmap]), offset=torch.zeros(1, 3), centres=centres)

    on, off = output([0.01, 0.98, 0.01]), output([0.98, 0.01, 0.01])
    assert policy_loss(on, target, heatmap_weight=1.0).heatmap < 0.05
    assert policy_loss(off, target, heatmap_weight=1.0).heatmap > 4.0
    assert policy_loss(off, target).heatmap == 0  # off by default: SUGAR's loss
    with pytest.raises(ValueError, match="centres"):
        policy_loss(PolicyOutput(position=target[:, :3], quaternion=target[:, 3:7], open_logit=torch.zeros(1),
                                 heatmap=torch.ones(1, 3) / 3), target, heatmap_weight=1.0)
    weighted = policy_loss(off, target, heatmap_weight=0.5)
    assert torch.isclose(weighted.total - policy_loss(off, target).total, 0.5 * weighted.heatmap)


def test_heatmap_near_target_sums_the_mass_within_the_radius():
    from sugar_policy.bc.heldout import heatmap_near_target

    centres = torch.tensor([[[0.0, 0.0, 0.0], [0.02, 0.0, 0.0], [0.5, 0.0, 0.0]],
                            [[0.0, 0.0, 0.0], [0.0, 0.04, 0.0], [0.0, 0.0, 0.029]]])
    heatmap = torch.tensor([[0.5, 0.3, 0.2], [0.1, 0.6, 0.3]])
    output = PolicyOutput(position=torch.zeros(2, 3), quaternion=torch.zeros(2, 4), open_logit=torch.zeros(2),
                          heatmap=heatmap, centres=centres)
    near = heatmap_near_target(output, torch.zeros(2, 3))
    assert torch.allclose(near, torch.tensor([0.8, 0.4]))  # 2 cm and 2.9 cm in, 4 cm and 50 cm out
    assert torch.allclose(heatmap_near_target(output, torch.zeros(2, 3), radius=0.05), torch.tensor([0.8, 1.0]))


def test_bf16_precision_trains_and_other_precisions_are_refused(two_tasks, tmp_path):
    with pytest.raises(ValueError, match="precision"):
        TrainerConfig(precision="fp16")
    from dataclasses import replace

    config = recipe_config("multitask-cpu", tasks=(LONG, SHORT), out=str(tmp_path / "run"), data=str(two_tasks),
                           demos=3)
    small = TrainerConfig(steps=2, batch_size=4, log_every=1, save_every=2, device="cpu", precision="bf16",
                          optim=OptimConfig(warmup_steps=1))
    train(replace(config, trainer=small))
    import csv

    with open(RunLayout(tmp_path / "run").metrics, newline="") as handle:
        losses = [float(row["total"]) for row in csv.DictReader(handle)]
    assert len(losses) == 2 and all(torch.isfinite(torch.tensor(losses)))


def test_the_recipe_experiments_benchmark_trains_and_measures_both_splits(two_tasks, tmp_path, monkeypatch):
    import sys

    sys.path.insert(0, "benchmarks")
    import recipe_experiments

    assert recipe_experiments.parse_overrides(["trainer.optim.lr=3e-4", "balance_tasks=true", "preset=cpu"]) == {
        "trainer": {"optim": {"lr": 3e-4}}, "balance_tasks": True, "preset": "cpu"}
    with pytest.raises(ValueError, match="has no field 'to_dict'"):  # a method is not a field
        replace_nested(TrainConfig(tasks=(LONG,), out="x"), {"to_dict": 1})
    with pytest.raises(ValueError, match="TrainerConfig has no field 'lr'"):
        replace_nested(TrainConfig(tasks=(LONG,), out="x"), {"trainer": {"lr": 1e-3}})
    monkeypatch.setattr(sys, "argv", [
        "recipe_experiments.py", "--name", "tiny", "--data", str(two_tasks), "--heldout", str(two_tasks),
        "--tasks", LONG, SHORT, "--steps", "2", "--out", str(tmp_path), "--set", "demos=3", "trainer.batch_size=4",
        "trainer.device=cpu", "position_weight=100"])
    recipe_experiments.main()
    result = json.loads((tmp_path / "tiny" / "experiment.json").read_text())
    assert result["step"] == 2 and result["config"]["position_weight"] == 100
    assert set(result["heldout"]["per_task_position_cm"]) == {LONG, SHORT}
    assert len(result["train"]["per_task_position_cm"][LONG]) == 5


@pytest.mark.parametrize("name", sorted(RECIPES))
def test_every_recipe_parses_into_its_settings(name):
    parsed = parse_command("train", ["--recipe", name, "--tasks", "all", "--out", "run"]).config
    assert parsed == recipe_config(name, tasks=("all",), out="run") and parsed.recipe == name
    for key, value in RECIPES[name].items():
        if not isinstance(value, dict):
            assert getattr(parsed, key) == value, key
    assert parsed.trainer.steps == RECIPES[name]["trainer"]["steps"]


def test_the_yaw_recipe_is_the_ten_task_recipe_with_scenes_turned():
    base, yaw = RECIPES["multitask-cpu"], dict(RECIPES["multitask-cpu-yaw"])
    assert yaw.pop("yaw_augmentation") == 0.5 and yaw == base
