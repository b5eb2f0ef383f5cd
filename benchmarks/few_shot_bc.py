"""Few-shot behaviour cloning over demo draws and training seeds: collect N demos from each demo seed, train
the policy with each training seed, evaluate it closed-loop, then print a table (one row per run, then mean,
std and the mean of each draw) and write JSON.

    python benchmarks/few_shot_bc.py --task SugarReachTarget-v0 --demos 10 --demo-seeds 0 10000 20000 \
        --train-seeds 0 1 2

With 10 demos, which distractors the draw happens to show and how a training run happens to start both matter
as much as the recipe, so one run is not a measurement. Every run gets the same recipe and the same evaluation
episodes. Draw S keeps its demos in ``<out>/draw_<S>/demos`` and training seed T its run in
``<out>/draw_<S>/train_<T>/`` (run, eval, train_report.json). A re-run skips finished runs, resumes an
unfinished training, re-evaluates when the episodes change and refuses a run trained with another recipe.
"""

from __future__ import annotations

import argparse
import platform
import statistics
from pathlib import Path

import torch

from benchmarks.bc_runs import ensure_demos, evaluate_run, is_trained, train_run
from sugar_envs.files import write_json_atomic
from sugar_policy.bc.train import TrainConfig
from sugar_policy.trainer import OptimConfig, TrainerConfig


def run_one(args: argparse.Namespace, demo_seed: int, train_seed: int) -> dict:
    draw = Path(args.out).resolve() / f"draw_{demo_seed}"  # one spelling of the paths saved in the run config
    root = draw / f"train_{train_seed}"
    config = TrainConfig(tasks=(args.task,), out=str(root / "run"), demos=args.demos, preset=args.preset,
                         data=str(draw / "demos"), offset_penalty=args.offset_penalty,
                         trainer=TrainerConfig(steps=args.steps, seed=train_seed, minutes=args.minutes,
                                               optim=OptimConfig(lr=args.lr)))
    if not is_trained(root):
        ensure_demos((args.task,), args.demos, draw / "demos", demo_seed)
    report = train_run(config)
    result = evaluate_run(root / "run", [args.task], args.episodes, args.eval_seed)[args.task]
    return {"demo_seed": demo_seed, "train_seed": train_seed, **report, "success_rate": result["success_rate"],
            "ci95": result["ci95"]}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--task", default="SugarReachTarget-v0")
    parser.add_argument("--demos", type=int, default=10)
    parser.add_argument("--demo-seeds", type=int, nargs="+", default=[0, 10000, 20000],
                        help="first episode seed of each demo draw")
    parser.add_argument("--train-seeds", type=int, nargs="+", default=[0], help="training seeds of each draw")
    parser.add_argument("--preset", default="cpu")
    parser.add_argument("--steps", type=int, default=1500)
    parser.add_argument("--minutes", type=float, default=15.0, help="training time cap per run")
    parser.add_argument("--lr", type=float, default=OptimConfig.lr)
    parser.add_argument("--offset-penalty", type=float, default=TrainConfig.offset_penalty)
    parser.add_argument("--episodes", type=int, default=50)
    parser.add_argument("--eval-seed", type=int, default=200)
    parser.add_argument("--threads", type=int, default=None)
    parser.add_argument("--out", default="outputs/bench/few_shot_bc")
    args = parser.parse_args()
    for name in ("demo_seeds", "train_seeds"):
        if len(set(getattr(args, name))) != len(getattr(args, name)):
            parser.error(f"--{name.replace('_', '-')} must be distinct")
    if args.threads:
        torch.set_num_threads(args.threads)
    rows = [run_one(args, d, t) for d in args.demo_seeds for t in args.train_seeds]
    rates = [100 * r["success_rate"] for r in rows]
    print(f"{args.task}, {args.demos} demos, {args.preset} preset, {args.episodes} episodes from seed "
          f"{args.eval_seed}")
    print(f"{'demo seed':>9} {'train seed':>10} {'steps':>6} {'minutes':>7} {'success':>8} {'95% CI':>15}")
    for r, rate in zip(rows, rates, strict=True):
        low, high = r["ci95"]
        print(f"{r['demo_seed']:>9} {r['train_seed']:>10} {r['train_steps']:>6} {r['train_minutes']:>7.1f} "
              f"{rate:>7.1f}% [{100 * low:>5.1f}, {100 * high:>5.1f}]")
    std = statistics.stdev(rates) if len(rates) > 1 else 0.0
    print(f"mean {statistics.mean(rates):.1f}% (std {std:.1f} over {len(rates)} runs, min {min(rates):.1f}%)")
    draw_means = {d: statistics.mean(100 * r["success_rate"] for r in rows if r["demo_seed"] == d)
                  for d in args.demo_seeds}
    print("mean per draw: " + ", ".join(f"{d}: {m:.1f}%" for d, m in draw_means.items()))
    summary = {"task": args.task, "demos": args.demos, "preset": args.preset, "steps": args.steps, "lr": args.lr,
               "offset_penalty": args.offset_penalty,
               "episodes": args.episodes, "eval_seed": args.eval_seed, "mean_success": statistics.mean(rates) / 100,
               "std_success": std / 100, "mean_success_per_draw": {str(d): m / 100 for d, m in draw_means.items()},
               "machine": platform.node(), "threads": torch.get_num_threads(), "runs": rows}
    print(f"wrote {write_json_atomic(Path(args.out) / 'summary.json', summary)}")


if __name__ == "__main__":
    main()
