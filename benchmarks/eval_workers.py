"""``sugar-bc eval --workers W`` against ``--workers 1``: wall time of the whole command (start-up included, as a
user sees it) on every task, an untrained ``cpu`` policy or ``--checkpoint RUN``, alternating the order over
``--rounds``; medians, the speed-up, and whether every episode's result is the same. Prints a table and writes
JSON. An untrained policy's episodes are short (most end at a failed keystep), so start-up weighs more than in a
trained policy's evaluation. ``--compare-with DIR`` (a source checkout of another release, e.g. made by
``git worktree add DIR REV``) times that release's ``sugar-bc eval`` in the same rounds, interleaved with this one.

    python benchmarks/eval_workers.py [--checkpoint RUN] [--episodes 10] [--workers 2] [--rounds 2]
        [--compare-with DIR] [--out outputs/bench/eval_workers.json]
"""

from __future__ import annotations

import argparse
import json
import os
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


def timed_eval(policy: Path, workers: int, episodes: int, out: Path, source: Path | None = None) -> float:
    """Seconds of one ``sugar-bc eval`` command; ``source``: a checkout whose packages run instead of these."""
    command = [sys.executable, "-m", "sugar_policy.cli", "eval", "--checkpoint", str(policy), "--tasks", "all",
               "--episodes", str(episodes), "--workers", str(workers), "--out", str(out)]
    env = dict(os.environ)
    if source is not None:
        env["PYTHONPATH"] = os.pathsep.join(filter(None, (str(source.resolve()), env.get("PYTHONPATH"))))
    start = time.perf_counter()
    subprocess.run(command, check=True, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, env=env,
                   cwd=source)  # ``-m`` puts the working directory first on the path
    return time.perf_counter() - start


def episode_results(directory: Path) -> dict[str, list]:
    return {path.stem: json.loads(path.read_text())["results"] for path in sorted(directory.glob("*.json"))}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--episodes", type=int, default=10, help="episodes per task")
    parser.add_argument("--workers", type=int, default=2, help="the parallel setting compared with 1")
    parser.add_argument("--rounds", type=int, default=2, help="runs of each setting, order alternating")
    parser.add_argument("--checkpoint", default=None, help="a trained run or saved policy (default: untrained)")
    parser.add_argument("--compare-with", type=Path, default=None,
                        help="source checkout of another release, timed in the same rounds")
    parser.add_argument("--out", default="outputs/bench/eval_workers.json")
    args = parser.parse_args()
    if args.episodes < 1 or args.workers < 2 or args.rounds < 1:
        parser.error("--episodes and --rounds must be >= 1 and --workers >= 2")
    if args.compare_with is not None and not (args.compare_with / "sugar_policy" / "cli.py").is_file():
        parser.error(f"--compare-with {args.compare_with}: no sugar_policy/cli.py there")
    releases = {"this": None, **({"compared": args.compare_with} if args.compare_with else {})}
    settings = [(release, workers) for release in releases for workers in (1, args.workers)]
    seconds: dict[tuple[str, int], list[float]] = {setting: [] for setting in settings}
    identical = True
    with tempfile.TemporaryDirectory() as tmp:
        policy = Path(args.checkpoint) if args.checkpoint else Path(tmp) / "policy"
        if args.checkpoint is None:
            save_untrained_policy(policy)
        reference = None
        for round_index in range(args.rounds):
            for release, workers in settings if round_index % 2 == 0 else settings[::-1]:
                out = Path(tmp) / f"eval_{round_index}_{release}_{workers}"
                seconds[release, workers].append(timed_eval(policy, workers, args.episodes, out, releases[release]))
                results = episode_results(out)
                reference = reference or results
                identical &= results == reference
                print(f"round {round_index}: {release} --workers {workers}: {seconds[release, workers][-1]:.1f} s",
                      flush=True)
    medians = {setting: statistics.median(values) for setting, values in seconds.items()}
    speedups = {release: medians[release, 1] / medians[release, args.workers] for release in releases}
    print(f"\n{'release':>8} {'workers':>7} {'median s':>9} {'runs':>22}")
    for (release, workers), values in seconds.items():
        print(f"{release:>8} {workers:>7} {medians[release, workers]:>9.1f} "
              f"{', '.join(f'{v:.1f}' for v in values):>22}")
    for release, speedup in speedups.items():
        print(f"{release}: speed-up {speedup:.2f}x")
    print(f"identical per-episode results (every run): {identical}")
    report = {"checkpoint": args.checkpoint or "untrained", "episodes_per_task": args.episodes,
              "compared_with": str(args.compare_with) if args.compare_with else None,
              "seconds": {release: {str(w): seconds[release, w] for w in (1, args.workers)} for release in releases},
              "median_seconds": {release: {str(w): medians[release, w] for w in (1, args.workers)}
                                 for release in releases},
              "speedup": speedups, "identical": identical}
    print(f"wrote {write_json_atomic(Path(args.out), report)}")


if __name__ == "__main__":
    main()
