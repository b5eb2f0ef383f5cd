"""Measured experiments on the multi-task recipe: train one policy with config overrides, then teacher-forced
keystep errors (``sugar-bc heldout``'s measure) on the training demos and on held-out demos. Prints a table and
writes JSON.

    python benchmarks/recipe_experiments.py --name lr --data demos --heldout heldout --set trainer.optim.lr=3e-4

``--set`` takes dotted ``TrainConfig`` fields (``trainer.optim.lr``, ``drop_path``, ...) with JSON values (a bare
word is a string). Summary columns: the mean over tasks of the median position error, the share of (task,
keystep) pairs whose median error is below 2 cm, the share of all keystep samples within 2 cm, the median
rotation error and the openness accuracy.
"""

from __future__ import annotations

import argparse
import json
import time
from dataclasses import asdict
from pathlib import Path

import numpy as np
import torch

from sugar_envs.files import write_json_atomic
from sugar_policy.bc.heldout import keystep_errors
from sugar_policy.bc.train import TrainConfig, replace_nested, train
from sugar_policy.model.policy import SugarPolicy
from sugar_policy.trainer import TrainerConfig


def parse_overrides(pairs: list[str]) -> dict:
    """``a.b=1`` pairs -> nested dict {a: {b: 1}} (values parsed as JSON, else kept as strings)."""
    nested: dict = {}
    for pair in pairs:
        key, sep, raw = pair.partition("=")
        if not sep:
            raise ValueError(f"--set takes KEY=VALUE, got {pair!r}")
        try:
            value = json.loads(raw)
        except json.JSONDecodeError:
            value = raw
        *parents, leaf = key.split(".")
        node = nested
        for parent in parents:
            node = node.setdefault(parent, {})
        node[leaf] = value
    return nested


def summarise(reports: list[dict]) -> dict:
    """Summary over tasks of ``keystep_errors`` reports."""
    rows = [row for report in reports for row in report["keysteps"]]
    samples = sum(r["samples"] for r in rows)
    return {
        "position_median_cm_task_mean": float(np.mean([np.median([r["position_median_cm"] for r in rep["keysteps"]])
                                                       for rep in reports])),
        "keysteps_below_2cm": float(np.mean([r["position_median_cm"] < 2 for r in rows])),
        "samples_within_2cm": sum(r["within_2cm"] * r["samples"] for r in rows) / samples,
        "rotation_median_deg": float(np.median([r["rotation_median_deg"] for r in rows])),
        "openness_accuracy": sum(r["openness_accuracy"] * r["samples"] for r in rows) / samples,
        "per_task_position_cm": {rep["task"]: [round(r["position_median_cm"], 2) for r in rep["keysteps"]]
                                 for rep in reports},
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--name", required=True, help="experiment name (run directory OUT/NAME)")
    parser.add_argument("--data", required=True, help="training demo directory")
    parser.add_argument("--heldout", required=True, help="held-out demo directory (other seeds)")
    parser.add_argument("--tasks", nargs="*", default=["all"])
    parser.add_argument("--steps", type=int, default=3000)
    parser.add_argument("--minutes", type=float, default=None)
    parser.add_argument("--threads", type=int, default=None)
    parser.add_argument("--set", nargs="*", default=[], metavar="KEY=VALUE", help="TrainConfig overrides")
    parser.add_argument("--out", default="outputs/recipe_experiments")
    args = parser.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)
    import sugar_envs

    tasks = tuple(sugar_envs.task_ids()) if args.tasks == ["all"] else tuple(args.tasks)
    run = Path(args.out) / args.name
    base = TrainConfig(tasks=tasks, out=str(run), data=args.data,
                       trainer=TrainerConfig(steps=args.steps, minutes=args.minutes))
    config = replace_nested(base, parse_overrides(args.set))
    start = time.perf_counter()
    last = train(config, resume=(run / "checkpoints").exists())
    train_s = time.perf_counter() - start
    policy = SugarPolicy.from_pretrained(last).eval()
    result = {"name": args.name, "config": asdict(config), "train_seconds": train_s, "step": policy.step}
    for split, directory in (("train", args.data), ("heldout", args.heldout)):
        reports = [keystep_errors(policy, directory, task) for task in tasks]
        result[split] = summarise(reports)
    write_json_atomic(run / "experiment.json", result)
    print(f"{'split':<8} {'pos cm (task mean)':>18} {'keysteps <2cm':>13} {'samples <2cm':>12} {'rot deg':>7} "
          f"{'open':>5}")
    for split in ("train", "heldout"):
        s = result[split]
        print(f"{split:<8} {s['position_median_cm_task_mean']:>18.2f} {s['keysteps_below_2cm']:>13.2f} "
              f"{s['samples_within_2cm']:>12.2f} {s['rotation_median_deg']:>7.1f} {s['openness_accuracy']:>5.2f}")
    for task, errors in result["heldout"]["per_task_position_cm"].items():
        print(f"  {task:<24} held-out median cm per keystep: {errors}")
    print(f"{args.name}: step {policy.step}, {train_s / 60:.1f} min; wrote {run / 'experiment.json'}")


if __name__ == "__main__":
    main()
