"""Few-shot behaviour cloning over several demo draws: collect N demos from each demo seed, train the policy,
evaluate it closed-loop, then print a table (one row per draw, then mean and std) and write JSON.

    python benchmarks/few_shot_bc.py --task SugarReachTarget-v0 --demos 10 --demo-seeds 0 10000 20000

With 10 demos, which distractors the draw happens to contain matters as much as the recipe, so one draw is not
a measurement. Every draw gets the same recipe and the same evaluation episodes. Each draw lives in
``<out>/seed_<S>/`` (demos, run, eval); a re-run skips finished draws, resumes an unfinished training,
re-evaluates when the episodes change and refuses a draw trained with another recipe.
"""

from __future__ import annotations

import argparse
import json
import platform
import statistics
import time
from dataclasses import replace
from pathlib import Path

import torch

from sugar_policy.bc.collect import CollectConfig, collect, git_commit
from sugar_policy.bc.evaluate import evaluate_task, load_policy
from sugar_policy.bc.train import CONFIG_FILE, TrainConfig, load_run_config, train

TRAIN_REPORT = "train_report.json"


def run_draw(args: argparse.Namespace, demo_seed: int) -> dict:
    root = Path(args.out).resolve() / f"seed_{demo_seed}"  # one spelling of the paths saved in the run config
    run_dir, report_file = root / "run", root / TRAIN_REPORT
    config = TrainConfig(tasks=(args.task,), out=str(run_dir), demos=args.demos, preset=args.preset,
                         steps=args.steps, lr=args.lr, seed=args.train_seed, data=str(root / "demos"),
                         time_budget_s=60 * args.minutes)
    saved = load_run_config(run_dir)[0] if (run_dir / CONFIG_FILE).exists() else None
    if saved is not None and replace(saved, out=config.out, data=config.data) != config:
        raise SystemExit(f"{run_dir} was trained with another recipe; choose another --out")
    if not report_file.exists():
        collect(CollectConfig(tasks=(args.task,), demos=args.demos, out=root / "demos", seed=demo_seed))
        start = time.perf_counter()
        train(config, resume=saved is not None)
        step = torch.load(run_dir / "checkpoints" / "last.pt", map_location="cpu", weights_only=True)["step"]
        report = {"train_minutes": (time.perf_counter() - start) / 60, "train_steps": step}
        tmp = root / f".{TRAIN_REPORT}.tmp"
        tmp.write_text(json.dumps(report))
        tmp.replace(report_file)
    eval_file = root / "eval" / f"{args.task}.json"
    wanted_seeds = list(range(args.eval_seed, args.eval_seed + args.episodes))
    if eval_file.exists() and json.loads(eval_file.read_text())["seeds"] == wanted_seeds:
        result = json.loads(eval_file.read_text())
    else:
        result = evaluate_task(load_policy(run_dir, "cpu"), args.task, args.episodes, args.eval_seed, [0],
                               out=root / "eval", commit=git_commit())
    return {"demo_seed": demo_seed, **json.loads(report_file.read_text()), "eval": result}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--task", default="SugarReachTarget-v0")
    parser.add_argument("--demos", type=int, default=10)
    parser.add_argument("--demo-seeds", type=int, nargs="+", default=[0, 10000, 20000],
                        help="first episode seed of each demo draw")
    parser.add_argument("--preset", default="cpu")
    parser.add_argument("--steps", type=int, default=1500)
    parser.add_argument("--minutes", type=float, default=15.0, help="training time cap per draw")
    parser.add_argument("--lr", type=float, default=TrainConfig.lr)
    parser.add_argument("--train-seed", type=int, default=0)
    parser.add_argument("--episodes", type=int, default=50)
    parser.add_argument("--eval-seed", type=int, default=200)
    parser.add_argument("--threads", type=int, default=None)
    parser.add_argument("--out", default="outputs/bench/few_shot_bc")
    args = parser.parse_args()
    if len(set(args.demo_seeds)) != len(args.demo_seeds):
        parser.error("--demo-seeds must be distinct")
    if args.threads:
        torch.set_num_threads(args.threads)
    rows = [run_draw(args, seed) for seed in args.demo_seeds]
    rates = [100 * r["eval"]["success_rate"] for r in rows]
    print(f"{args.task}, {args.demos} demos, {args.preset} preset, {args.episodes} episodes from seed "
          f"{args.eval_seed}")
    print(f"{'demo seed':>9} {'steps':>6} {'minutes':>7} {'success':>8} {'95% CI':>15}")
    for r, rate in zip(rows, rates, strict=True):
        low, high = r["eval"]["ci95"]
        print(f"{r['demo_seed']:>9} {r['train_steps']:>6} {r['train_minutes']:>7.1f} {rate:>7.1f}% "
              f"[{100 * low:>5.1f}, {100 * high:>5.1f}]")
    std = statistics.stdev(rates) if len(rates) > 1 else 0.0
    print(f"{'mean':>9} {'':>6} {'':>7} {statistics.mean(rates):>7.1f}% (std {std:.1f} over draws)")
    summary = {"task": args.task, "demos": args.demos, "preset": args.preset, "steps": args.steps, "lr": args.lr,
               "episodes": args.episodes, "eval_seed": args.eval_seed, "mean_success": statistics.mean(rates) / 100,
               "std_success": std / 100, "machine": platform.node(), "threads": torch.get_num_threads(),
               "draws": [{k: v for k, v in r.items() if k != "eval"} | {
                   "success_rate": r["eval"]["success_rate"], "ci95": r["eval"]["ci95"]} for r in rows]}
    out = Path(args.out) / "summary.json"
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(summary, indent=2))
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
