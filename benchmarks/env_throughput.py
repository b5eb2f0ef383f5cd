"""Keystep env throughput: per task and Panda mesh, median seconds per keystep split into plan / execute /
observe, and scripted-expert episodes per minute; then, per task, the fusion of recorded camera points with the
current voxel selection and with the earlier one (``voxel_first_indices_by_rows``) side by side. Prints tables
and writes JSON.

    python benchmarks/env_throughput.py --episodes 10 --out outputs/bench/env_throughput.json

Both meshes, and both fusions, run in the same process, task by task, so their ratios are meaningful on a noisy
machine.
"""

from __future__ import annotations

import argparse
import platform
import statistics
import time

import sugar_envs
from sugar_envs.files import write_json_atomic
from sugar_envs.fusion import voxel_first_indices, voxel_first_indices_by_rows
from sugar_envs.options import EnvOptions
from sugar_envs.rollout import run_expert

MESHES = ("lowpoly", "full")
PARTS = ("plan", "execute", "observe")


def measure(task_id: str, mesh: str, episodes: int) -> dict:
    env = EnvOptions(robot_mesh=mesh).make(task_id)
    env.reset(seed=10_000)  # warm-up: shader compilation, planner caches
    start = time.perf_counter()
    rollouts = [run_expert(env, seed) for seed in range(episodes)]
    elapsed = time.perf_counter() - start
    env.close()
    timings = [timing for rollout in rollouts for timing in rollout.step_timings]
    medians = {f"{part}_s": statistics.median(getattr(t, part) for t in timings) for part in PARTS}
    return {"task": task_id, "mesh": mesh, "episodes": episodes, "success": sum(r.success for r in rollouts),
            "keysteps": len(timings), **medians,
            "keystep_s": sum(medians.values()), "episodes_per_min": 60 * episodes / elapsed}


def measure_fusion(task_id: str, repeats: int) -> dict:
    """Median seconds to fuse one keystep's camera points (the reset view), current and earlier voxel selection,
    alternated so that machine noise hits both alike."""
    env = EnvOptions().make(task_id)
    env.reset(seed=10_000)
    raw = env.unwrapped.camera_points()
    seconds = {"current": [], "earlier": []}
    for _ in range(repeats):
        for name, voxels in (("current", voxel_first_indices), ("earlier", voxel_first_indices_by_rows)):
            start = time.perf_counter()
            env.unwrapped.fuse(*raw, voxel_indices=voxels)
            seconds[name].append(time.perf_counter() - start)
    env.close()
    current, earlier = (statistics.median(seconds[k]) for k in ("current", "earlier"))
    return {"task": task_id, "camera_points": len(raw[0]), "fusion_s": current, "earlier_fusion_s": earlier,
            "speed_up": earlier / current}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--episodes", type=int, default=10)
    parser.add_argument("--tasks", nargs="*", default=None, help="default: every registered task")
    parser.add_argument("--fusion-repeats", type=int, default=20, help="timed fusions per task and implementation")
    parser.add_argument("--out", default="outputs/bench/env_throughput.json")
    args = parser.parse_args()
    tasks = args.tasks or sugar_envs.task_ids()
    rows = [measure(task, mesh, args.episodes) for task in tasks for mesh in MESHES]
    header = (f"{'task':<24} {'mesh':<8} {'plan ms':>8} {'exec ms':>8} {'obs ms':>8} {'keystep ms':>10} "
              f"{'ep/min':>7} {'success':>8}")
    print(header)
    for r in rows:
        print(f"{r['task']:<24} {r['mesh']:<8} {1000 * r['plan_s']:>8.1f} {1000 * r['execute_s']:>8.1f} "
              f"{1000 * r['observe_s']:>8.1f} {1000 * r['keystep_s']:>10.1f} {r['episodes_per_min']:>7.1f} "
              f"{r['success']:>4}/{r['episodes']}")
    fusion = [measure_fusion(task, args.fusion_repeats) for task in tasks]
    print(f"\n{'task':<24} {'fusion ms':>9} {'earlier ms':>10} {'speed-up':>8}")
    for r in fusion:
        print(f"{r['task']:<24} {1000 * r['fusion_s']:>9.2f} {1000 * r['earlier_fusion_s']:>10.2f} "
              f"{r['speed_up']:>7.2f}x")
    meta = {"machine": platform.node(), "processor": platform.processor(), "python": platform.python_version(),
            "note": "medians over every keystep of every episode; one process, both meshes back to back per task; "
                    "fusion: medians over repeats of one recorded view, both implementations alternated"}
    print(f"wrote {write_json_atomic(args.out, {'meta': meta, 'rows': rows, 'fusion': fusion})}")


if __name__ == "__main__":
    main()
