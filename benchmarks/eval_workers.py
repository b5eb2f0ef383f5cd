"""``sugar-bc eval --workers W`` against ``--workers 1``: wall time of the whole command (start-up included, as a
user sees it) on every task, an untrained ``cpu`` policy or ``--checkpoint RUN``, alternating the order over
``--rounds``; medians, the speed-up, and whether every episode's result is the same. Prints a table and writes
JSON. An untrained policy's episodes are short (most end at a failed keystep), so start-up weighs more than in a
trained policy's evaluation.

    python benchmarks/eval_workers.py [--checkpoint RUN] [--episodes 10] [--workers 2] [--rounds 2]
        [--out outputs/bench/eval_workers.json]
"""

from __future__ import annotations

import argparse
import json
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from sugar_envs.files import write_json_atomic


def save_untrained_policy(directory: Path) -> None:
    import torch

    import sugar_envs
    from sugar_envs.options import EnvOptions
    from sugar_policy.model.config import PRESETS, TextConfig
    from sugar_policy.model.policy import SugarPolicy

    torch.manual_seed(0)
    SugarPolicy(PRESETS["cpu"], TextConfig(), EnvOptions(), tuple(sugar_envs.task_ids())).save_pretrained(directory)


def timed_eval(policy: Path, workers: int, episodes: int, out: Path) -> float:
    command = [sys.executable, "-m", "sugar_policy.cli", "eval", "--checkpoint", str(policy), "--tasks", "all",
               "--episodes", str(episodes), "--workers", str(workers), "--out", str(out)]
    start = time.perf_counter()
    subprocess.run(command, check=True, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    return time.perf_counter() - start


def episode_results(directory: Path) -> dict[str, list]:
    return {path.stem: json.loads(path.read_text())["results"] for path in sorted(directory.glob("*.json"))}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--episodes", type=int, default=10, help="episodes per task")
    parser.add_argument("--workers", type=int, default=2, help="the parallel setting compared with 1")
    parser.add_argument("--rounds", type=int, default=2, help="runs of each setting, order alternating")
    parser.add_argument("--checkpoint", default=None, help="a trained run or saved policy (default: untrained)")
    parser.add_argument("--out", default="outputs/bench/eval_workers.json")
    args = parser.parse_args()
    if args.episodes < 1 or args.workers < 2 or args.rounds < 1:
        parser.error("--episodes and --rounds must be >= 1 and --workers >= 2")
    seconds: dict[int, list[float]] = {1: [], args.workers: []}
    identical = True
    with tempfile.TemporaryDirectory() as tmp:
        policy = Path(args.checkpoint) if args.checkpoint else Path(tmp) / "policy"
        if args.checkpoint is None:
            save_untrained_policy(policy)
        reference = None
        for round_index in range(args.rounds):
            order = (1, args.workers) if round_index % 2 == 0 else (args.workers, 1)
            for workers in order:
                out = Path(tmp) / f"eval_{round_index}_{workers}"
                seconds[workers].append(timed_eval(policy, workers, args.episodes, out))
                results = episode_results(out)
                reference = reference or results
                identical &= results == reference
                print(f"round {round_index}: --workers {workers}: {seconds[workers][-1]:.1f} s", flush=True)
    medians = {w: statistics.median(v) for w, v in seconds.items()}
    speedup = medians[1] / medians[args.workers]
    print(f"\n{'workers':>7} {'median s':>9} {'runs':>20}")
    for workers, values in seconds.items():
        print(f"{workers:>7} {medians[workers]:>9.1f} {', '.join(f'{v:.1f}' for v in values):>20}")
    print(f"speed-up {speedup:.2f}x; identical per-episode results: {identical}")
    report = {"checkpoint": args.checkpoint or "untrained", "episodes_per_task": args.episodes,
              "seconds": {str(w): v for w, v in seconds.items()},
              "median_seconds": {str(w): m for w, m in medians.items()}, "speedup": speedup, "identical": identical}
    print(f"wrote {write_json_atomic(Path(args.out), report)}")


if __name__ == "__main__":
    main()
