"""Parameter groups with their own learning-rate scale and hold (``build_optimizer``'s ``rate_of``)."""

from dataclasses import replace

import pytest
import torch

from sugar_policy.bc.train import TrainConfig, init_rates, with_init_lr
from sugar_policy.trainer import GroupRate, OptimConfig, TrainerConfig, build_optimizer

CPU = torch.device("cpu")


def two_layers() -> torch.nn.Sequential:
    torch.manual_seed(0)
    return torch.nn.Sequential(torch.nn.Linear(3, 4), torch.nn.Linear(4, 2))


def run(model, optimizer, scheduler, steps: int) -> list[list[float]]:
    """``steps`` optimiser steps on a fixed regression; the lr of every group before each step."""
    x, y = torch.randn(16, 3, generator=torch.Generator().manual_seed(1)), torch.ones(16, 2)
    lrs = []
    for _ in range(steps):
        lrs.append([group["lr"] for group in optimizer.param_groups])
        optimizer.zero_grad()
        torch.nn.functional.mse_loss(model(x), y).backward()
        optimizer.step()
        scheduler.step()
    return lrs


def test_without_rates_the_groups_and_schedule_are_the_plain_ones():
    config = OptimConfig(lr=1e-2, warmup_steps=2)
    plain, rated = two_layers(), two_layers()
    first = run(plain, *build_optimizer(plain, config, 10, CPU), 10)
    second = run(rated, *build_optimizer(rated, config, 10, CPU, rate_of=lambda name: GroupRate()), 10)
    assert [lr[0] for lr in first] == [lr[0] for lr in second]
    assert first[0][0] == pytest.approx(1e-2 / 2) and first[1][0] == pytest.approx(1e-2)
    assert all(torch.equal(a, b) for a, b in zip(plain.state_dict().values(), rated.state_dict().values(), strict=True))


def test_a_held_group_keeps_its_values_then_warms_up_and_the_other_trains_at_its_scale():
    model = two_layers()
    start = {k: v.clone() for k, v in model.state_dict().items()}
    config = OptimConfig(lr=1e-2, warmup_steps=2, weight_decay=0.05)

    def rate_of(name: str) -> GroupRate:
        return GroupRate(1.0, hold_steps=3) if name.startswith("0.") else GroupRate(2.5)

    optimizer, scheduler = build_optimizer(model, config, 10, CPU, rate_of=rate_of)
    # groups ordered by (no decay, scale, hold): the held weight, the fresh weight, the held bias, the fresh bias
    assert [g["params"][0].shape for g in optimizer.param_groups] == [(4, 3), (2, 4), (4,), (2,)]
    lrs = run(model, optimizer, scheduler, 3)
    assert all(lr[0] == 0 and lr[2] == 0 for lr in lrs)  # held: no update, no weight decay
    assert [lr[1] for lr in lrs] == pytest.approx([2.5e-2 / 2, 2.5e-2, 2.5e-2])
    assert torch.equal(model[0].weight, start["0.weight"]) and torch.equal(model[0].bias, start["0.bias"])
    assert not torch.equal(model[1].weight, start["1.weight"])
    lrs = run(model, optimizer, scheduler, 7)
    assert lrs[0][0] == pytest.approx(1e-2 / 2) and lrs[1][0] == pytest.approx(1e-2)  # its own warm-up
    assert lrs[-1][0] < lrs[1][0] and lrs[-1][1] < lrs[1][1]  # both decay towards the end
    assert not torch.equal(model[0].weight, start["0.weight"])


def test_a_group_rate_is_validated():
    with pytest.raises(ValueError, match="lr scale"):
        GroupRate(0.0)
    with pytest.raises(ValueError, match="hold"):
        GroupRate(1.0, -1)


def test_init_rates_scale_the_fresh_parameters_against_the_recipe_lr():
    config = TrainConfig(tasks=("SugarReachTarget-v0",), out="run", init="sugar-cpu", init_lr_scale=0.4,
                         init_fresh_lr_scale=1.0, init_hold_steps=5,
                         trainer=TrainerConfig(steps=20, optim=OptimConfig(lr=3e-4)))
    scaled = with_init_lr(config)
    rate_of = init_rates(scaled, {"encoder.blocks.0.attn.q.weight"})
    assert rate_of("encoder.blocks.0.attn.q.weight") == GroupRate(1.0, 5)
    fresh = rate_of("head.0.weight")
    assert fresh.hold_steps == 0 and scaled.trainer.optim.lr * fresh.scale == pytest.approx(3e-4)
    only_hold = init_rates(with_init_lr(replace(config, init_fresh_lr_scale=None)), set())
    assert only_hold("head.0.weight") == GroupRate(1.0, 0)


def test_the_options_need_an_init_and_a_hold_shorter_than_the_run():
    base = {"tasks": ("SugarReachTarget-v0",), "out": "run", "trainer": TrainerConfig(steps=20)}
    with pytest.raises(ValueError, match="need init"):
        TrainConfig(**base, init_fresh_lr_scale=1.0)
    with pytest.raises(ValueError, match="need init"):
        TrainConfig(**base, init_hold_steps=5)
    with pytest.raises(ValueError, match="init_hold_steps"):
        TrainConfig(**base, init="sugar-cpu", init_hold_steps=20)
    with pytest.raises(ValueError, match="init_fresh_lr_scale"):
        TrainConfig(**base, init="sugar-cpu", init_fresh_lr_scale=0.0)
