"""The pre-training evaluations of a pre-trained checkpoint beside SUGAR's "no pre-train" rows: for each task of
``sugar-bc pretrain-eval``, a model of the same size trained from scratch on that task alone, on as many batches of
it as the pre-training run trained it on, then both scored on the held-out corpora.

    python benchmarks/pretrain_scratch.py --data CORPUS --pretrained RUN --out outputs/pretrain_scratch

- recognition: cross-modal learning alone, on the single-object and scene batches the run gave it (stage 1, then
  its share of the mix);
- grounding, instances: that loss alone on the run's number of multi-object batches;
- grasps: grasp pose synthesis alone on the run's number of grasp batches.

The batch counts come from the run's own curriculum (``KindBatchSampler.kind_at`` over its steps); the scratch
runs keep its batch size, optimiser and seed. Runs live in ``<out>/scratch-<task>/``; a re-run resumes an
unfinished one and skips a finished one. Prints a table and writes ``<out>/pretrain_scratch.json`` and ``.md``.
"""

from __future__ import annotations

import argparse
import json
from dataclasses import replace
from pathlib import Path

from sugar_envs.files import write_json_atomic
from sugar_policy.model.pretrained import RunLayout
from sugar_policy.pretrain.data import KINDS, interleave
from sugar_policy.pretrain.evaluate import PretrainEvalConfig, evaluate_pretrained
from sugar_policy.pretrain.objective import TASK_NAMES, PretrainLossConfig
from sugar_policy.pretrain.run import PretrainConfig, pretrain

SCRATCH = {  # task of pretrain-eval -> (loss trained alone, kinds of batch it trains on)
    "recognition": ("cml", ("single", "multi")),
    "grounding": ("reg", ("multi",)),
    "instances": ("ins", ("multi",)),
    "grasps": ("gps", ("grasp",)),
}
ROWS = (("recognition", "unseen_colour_top1"), ("recognition", "unseen_category_top1"), ("grounding", "acc_50"),
        ("grounding", "acc_25"), ("grounding", "miou"), ("instances", "miou"), ("instances", "ap50"),
        ("grasps", "predicted_lift_rate"), ("grasps", "refined_lift_rate"), ("grasps", "random_lift_rate"),
        ("grasps", "nearest_library_lift_rate"), ("grasps", "nearest_library_distance_cm"),
        ("grasps", "table_predicted_lift_rate"), ("grasps", "table_refined_lift_rate"),
        ("grasps", "table_random_lift_rate"))


def pretrained_config(source: str) -> PretrainConfig:
    """The ``PretrainConfig`` of a run directory, or the one a shipped checkpoint's provenance records."""
    from sugar_policy.pretrain.shipped import SHIPPED, provenance

    if source in SHIPPED:
        return PretrainConfig.from_dict(provenance(source)["pretrain_config"])
    return PretrainConfig.from_dict(json.loads(RunLayout(source).config.read_text())["pretrain"])


def kind_counts(config: PretrainConfig, steps: int) -> dict[str, int]:
    """How many batches of each kind the run's first ``steps`` steps trained on."""
    cycle, stage1 = interleave(config.mix), config.stage1_steps
    counts = dict.fromkeys(KINDS, 0)
    for step in range(steps):
        counts["single" if step < stage1 else cycle[(step - stage1) % len(cycle)]] += 1
    return counts


def scratch_config(base: PretrainConfig, task: str, counts: dict[str, int], out: Path) -> PretrainConfig:
    loss_name, kinds = SCRATCH[task]
    weights = {name: (1.0 if name == loss_name else 0.0) for name in TASK_NAMES}
    steps = sum(counts[k] for k in kinds)
    mix = tuple(base.mix[i] if kind in kinds else 0 for i, kind in enumerate(KINDS))
    stage1 = min(base.stage1_steps, counts["single"]) if "single" in kinds else 0
    return replace(base, out=str(out), mix=mix, stage1_share=stage1 / steps,
                   loss=PretrainLossConfig(**{**base.loss.to_dict(), **weights}),
                   trainer=replace(base.trainer, steps=steps, minutes=None))


def train_once(config: PretrainConfig) -> Path:
    layout = RunLayout(config.out)
    latest = layout.latest() if layout.config.exists() else None
    if latest is not None and json.loads((latest / "pretrained.json").read_text())["step"] >= config.trainer.steps:
        return latest
    return pretrain(config, resume=latest is not None)


def table(results: dict) -> str:
    names = list(results)
    lines = ["| task | metric | " + " | ".join(names) + " |", "|---|---|" + "---|" * len(names)]
    for task, metric in ROWS:
        cells = []
        for name in names:
            value = results[name].get(task, {}).get(metric)
            cells.append("" if value is None else f"{value:.3f}")
        lines.append(f"| {task} | {metric} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--data", required=True, help="corpus folder (single, multi, val-*, heldout-*)")
    parser.add_argument("--pretrained", required=True, help="pre-training run or shipped name (sugar-cpu)")
    parser.add_argument("--out", default="outputs/pretrain_scratch")
    parser.add_argument("--samples", type=int, default=500, help="held-out samples per corpus")
    parser.add_argument("--grasp-objects", type=int, default=50)
    parser.add_argument("--tasks", nargs="+", default=list(SCRATCH), choices=list(SCRATCH))
    parser.add_argument("--threads", type=int, default=None,
                        help="torch CPU threads (default: torch's choice)")
    args = parser.parse_args()
    if args.threads is not None:
        import torch

        torch.set_num_threads(args.threads)
    out = Path(args.out).resolve()
    out.mkdir(parents=True, exist_ok=True)
    base = replace(pretrained_config(args.pretrained), data=str(Path(args.data).resolve()))
    from sugar_policy.pretrain.run import load_pretrained_model

    steps = load_pretrained_model(args.pretrained).step
    counts = kind_counts(base, steps)
    print(f"the pre-trained run trained {steps} steps: {counts}")
    results, seconds = {}, {}

    def evaluate(name: str, checkpoint: str, grasp_objects: int) -> None:
        path = out / f"eval-{name}.json"
        if path.exists():
            results[name] = json.loads(path.read_text())
            return
        results[name] = evaluate_pretrained(PretrainEvalConfig(
            checkpoint=checkpoint, data=args.data, out=str(path), samples=args.samples, grasp_objects=grasp_objects))

    evaluate("pretrained", args.pretrained, args.grasp_objects)
    for task in args.tasks:
        config = scratch_config(base, task, counts, out / f"scratch-{task}")
        checkpoint = train_once(config)
        seconds[task] = RunLayout(config.out).training_seconds()  # the run's own time, also when trained earlier
        print(f"scratch {task}: {config.trainer.steps} steps, {seconds[task]:.0f} s of training, {checkpoint}")
        evaluate(f"scratch-{task}", str(checkpoint), args.grasp_objects if task == "grasps" else 0)
        # a scratch model is scored only on the task it trained
        results[f"scratch-{task}"] = {task: results[f"scratch-{task}"][task]}
    text = table(results)
    print(text)
    write_json_atomic(out / "pretrain_scratch.json", {"pretrained": args.pretrained, "steps": steps,
                                                      "batches": counts, "results": results,
                                                      "scratch_seconds": seconds})
    (out / "pretrain_scratch.md").write_text(text + "\n")


if __name__ == "__main__":
    main()
