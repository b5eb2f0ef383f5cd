"""Training throughput (iterations/s, samples/s at batch 8) of the model presets and inference latency per
keystep; with ``--recipe NAME --data DEMOS`` also the whole training loop of that recipe (data loading included)
under each loader / precision variant. Prints tables and writes JSON.

    python benchmarks/train_throughput.py --out outputs/bench/train_throughput.json
    python benchmarks/train_throughput.py --presets --recipe multitask-cpu --data demos/ --recipe-steps 200

Presets: synthetic clouds (the cost does not depend on their content); grouping is timed separately because
training computes it in the data loader; presets are measured round-robin in one process so ratios are
meaningful. Recipe: ``train()`` runs the recipe on the demos for ``--recipe-steps`` steps per variant, the variants
alternate ``--recipe-rounds`` times, and the median seconds per step (from ``metrics.csv``, first 20 steps left
out) is reported.
"""

from __future__ import annotations

import argparse
import csv
import platform
import statistics
import tempfile
import time
from dataclasses import replace
from pathlib import Path

import numpy as np
import torch

from sugar_envs.files import write_json_atomic
from sugar_policy.bc.train import recipe_config, train
from sugar_policy.model.batch import PolicyBatch
from sugar_policy.model.config import PRESETS
from sugar_policy.model.grouping import fpsample, group_cloud
from sugar_policy.model.policy import SugarPolicy, count_parameters, policy_loss

TEXT_TOKENS = 12


class RandomTextEncoder:
    """Stands in for the frozen text encoder: its cost is cached away in training (one encoding per string)."""

    def __init__(self, dim: int):
        self.feature_dim = dim

    def encode(self, texts: list[str], device) -> tuple[torch.Tensor, torch.Tensor]:
        return (torch.randn(len(texts), TEXT_TOKENS, self.feature_dim, device=device),
                torch.zeros(len(texts), TEXT_TOKENS, dtype=torch.bool, device=device))


def synthetic_batch(config, batch: int, seed: int) -> tuple[PolicyBatch, float]:
    """A batch of random clouds and the grouping's seconds per sample."""
    rng = np.random.default_rng(seed)
    xyz = rng.uniform(-1, 1, (batch, config.num_points, 3)).astype(np.float32)
    start = time.perf_counter()
    groups = [group_cloud(x, config.num_groups, config.group_size) for x in xyz]
    grouping_s = (time.perf_counter() - start) / batch
    return PolicyBatch(
        points=torch.from_numpy(np.concatenate([xyz, rng.uniform(-1, 1, xyz.shape).astype(np.float32)], -1)),
        prev_action=torch.randn(batch, 8), centre=torch.zeros(batch, 3), radius=torch.ones(batch),
        step=torch.zeros(batch, dtype=torch.long), instruction=["reach the red target"] * batch,
        centre_idx=torch.from_numpy(np.stack([g[0] for g in groups])),
        group_idx=torch.from_numpy(np.stack([g[1] for g in groups])),
        target=torch.randn(batch, 8)), grouping_s


RECIPE_VARIANTS = {"fp32, loader in the training process": {"num_workers": 0, "precision": "fp32"},
                   "fp32, one loader process": {"num_workers": 1, "precision": "fp32"},
                   "bf16 autocast, loader in the training process": {"num_workers": 0, "precision": "bf16"}}
"""TrainerConfig changes timed against each other on the recipe."""


def recipe_step_seconds(recipe: str, data: str, tasks: tuple[str, ...], steps: int, changes: dict) -> list[float]:
    """Seconds per step of each logged interval (10 steps) of a ``steps``-step run of the recipe."""
    with tempfile.TemporaryDirectory() as tmp:
        config = recipe_config(recipe, tasks=tasks, out=str(Path(tmp) / "run"), data=data)
        trainer = replace(config.trainer, steps=steps, minutes=None, log_every=10, save_every=10**9, **changes)
        train(replace(config, trainer=trainer))
        with open(Path(tmp) / "run" / "metrics.csv", newline="") as handle:
            rows = [(int(r["step"]), float(r["seconds"])) for r in csv.DictReader(handle)]
    return [(b[1] - a[1]) / (b[0] - a[0]) for a, b in zip(rows, rows[1:], strict=False) if a[0] >= 20]


def time_recipe(args) -> list[dict]:
    import sugar_envs

    tasks = tuple(sugar_envs.task_ids())
    per_step = {name: [] for name in RECIPE_VARIANTS}
    for _ in range(args.recipe_rounds):
        for name, changes in RECIPE_VARIANTS.items():
            per_step[name] += recipe_step_seconds(args.recipe, args.data, tasks, args.recipe_steps, changes)
    reference = statistics.median(per_step[next(iter(RECIPE_VARIANTS))])
    rows = []
    for name, seconds in per_step.items():
        step = statistics.median(seconds)
        rows.append({"recipe": args.recipe, "variant": name, **RECIPE_VARIANTS[name], "step_s": step,
                     "samples_per_s": recipe_config(args.recipe).trainer.batch_size / step,
                     "speed_vs_first": reference / step})
    print(f"\nrecipe {args.recipe} on {args.data} ({len(tasks)} tasks)")
    print(f"{'variant':<48} {'step s':>7} {'samples/s':>9} {'speed':>6}")
    for r in rows:
        print(f"{r['variant']:<48} {r['step_s']:>7.3f} {r['samples_per_s']:>9.1f} {r['speed_vs_first']:>5.2f}x")
    return rows


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--batch-size", type=int, default=8)
    parser.add_argument("--rounds", type=int, default=5, help="timed rounds per preset (after one warm-up)")
    parser.add_argument("--presets", nargs="*", default=sorted(PRESETS))
    parser.add_argument("--threads", type=int, default=None)
    parser.add_argument("--recipe", default=None, help="also time this training recipe's loop (needs --data)")
    parser.add_argument("--data", default=None, help="demo directory of every registered task, for --recipe")
    parser.add_argument("--recipe-steps", type=int, default=200)
    parser.add_argument("--recipe-rounds", type=int, default=2)
    parser.add_argument("--out", default="outputs/bench/train_throughput.json")
    args = parser.parse_args()
    if args.recipe and not args.data:
        parser.error("--recipe needs --data (a demo directory with every registered task)")
    if args.threads:
        torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    setups = {}
    for name in args.presets:
        config = PRESETS[name]
        model = SugarPolicy(config)
        model.attach_text_encoder(RandomTextEncoder(config.text_dim))
        optimizer = torch.optim.AdamW(model.parameters(), lr=1e-4, fused=True)
        setups[name] = (config, model, optimizer, synthetic_batch(config, args.batch_size, 0),
                        synthetic_batch(config, 1, 1))
    train_s = {name: [] for name in setups}
    infer_s = {name: [] for name in setups}
    for round_ in range(args.rounds + 1):  # round 0 warms up
        for name, (_, model, optimizer, (batch, _), (single, single_grouping_s)) in setups.items():
            model.train()
            start = time.perf_counter()
            loss = policy_loss(model(batch), batch.target)
            optimizer.zero_grad()
            loss.total.backward()
            optimizer.step()
            took = time.perf_counter() - start
            model.eval()
            with torch.no_grad():
                start = time.perf_counter()
                model(single)
                inference = time.perf_counter() - start + single_grouping_s
            if round_:
                train_s[name].append(took)
                infer_s[name].append(inference)
    rows = []
    for name, (_, model, _, (_, grouping_s), _) in setups.items():
        step = statistics.median(train_s[name])
        rows.append({"preset": name, "parameters": count_parameters(model), "batch_size": args.batch_size,
                     "train_step_s": step, "iterations_per_s": 1 / step, "samples_per_s": args.batch_size / step,
                     "grouping_ms_per_sample": 1000 * grouping_s,
                     "inference_ms_per_keystep": 1000 * statistics.median(infer_s[name])})
    print(f"{'preset':<7} {'params':>8} {'step s':>7} {'it/s':>6} {'samples/s':>9} {'group ms':>8} {'infer ms':>8}")
    for r in rows:
        print(f"{r['preset']:<7} {r['parameters'] / 1e6:>7.2f}M {r['train_step_s']:>7.3f} "
              f"{r['iterations_per_s']:>6.2f} {r['samples_per_s']:>9.1f} {r['grouping_ms_per_sample']:>8.1f} "
              f"{r['inference_ms_per_keystep']:>8.1f}")
    recipe_rows = time_recipe(args) if args.recipe else []
    meta = {"machine": platform.node(), "threads": torch.get_num_threads(), "fpsample": fpsample is not None,
            "torch": torch.__version__, "note": "medians; inference includes the sample's grouping"}
    print(f"wrote {write_json_atomic(args.out, {'meta': meta, 'rows': rows, 'recipe': recipe_rows})}")


if __name__ == "__main__":
    main()
