"""What a reset costs per task after an episode: with the scene rebuilt (what the env does once the simulation has
stepped, so that an episode depends only on its seed) and without it (what an env did before), medians of
``--resets`` each, interleaved in one process. Prints a table and writes JSON.

    python benchmarks/reset_timing.py [--resets 5] [--out outputs/bench/reset_timing.json]
"""

from __future__ import annotations

import argparse
import statistics
import time
from pathlib import Path

import gymnasium as gym

import sugar_envs
from sugar_envs.files import write_json_atomic
from sugar_envs.rollout import run_expert


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--resets", type=int, default=5, help="resets of each kind per task")
    parser.add_argument("--out", default="outputs/bench/reset_timing.json")
    args = parser.parse_args()
    rows = {}
    print(f"{'task':<24} {'rebuilt ms':>10} {'kept ms':>8}")
    for task in sugar_envs.task_ids():
        env = gym.make(task)
        run_expert(env, 0)
        times = {"rebuilt": [], "kept": []}
        for i in range(2 * args.resets):
            kind = "rebuilt" if i % 2 == 0 else "kept"
            env.unwrapped._physics_stepped = kind == "rebuilt"  # force the one or the other
            start = time.perf_counter()
            env.reset(seed=100 + i)
            times[kind].append(time.perf_counter() - start)
            env.step(env.unwrapped.expert_keysteps()[0])  # the simulation steps before the next reset
        env.close()
        rows[task] = {kind: 1000 * statistics.median(values) for kind, values in times.items()}
        print(f"{task:<24} {rows[task]['rebuilt']:>10.1f} {rows[task]['kept']:>8.1f}", flush=True)
    print(f"wrote {write_json_atomic(Path(args.out), {'resets': args.resets, 'median_ms': rows})}")


if __name__ == "__main__":
    main()
