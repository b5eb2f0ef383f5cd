"""``python -m sugar_envs {doctor,demo}`` (also installed as ``sugar-envs``).

doctor  report the render device, package versions and the cost of one keystep observation.
demo    run every registered task's scripted expert for a few episodes, print success and timing, and write a
        picture of the three camera views and the fused point cloud of each task.
"""

from __future__ import annotations

import argparse
import platform
import statistics
import sys
from importlib import metadata
from pathlib import Path

from sugar_envs.files import write_json_atomic
from sugar_envs.observation import ROBOT_POINTS, ObservationConfig
from sugar_envs.options import EnvOptions

PACKAGES = ("sugar-bench", "mani-skill", "sapien", "mplib", "gymnasium", "numpy", "torch", "trimesh")


def _version(name: str) -> str:
    try:
        return metadata.version(name)
    except metadata.PackageNotFoundError:
        return "not installed"


def doctor(args: argparse.Namespace) -> int:
    from sugar_envs.render_device import probe

    print(f"python      {platform.python_version()} ({sys.executable})")
    for name in PACKAGES:
        print(f"{name:<11} {_version(name)}")
    try:
        print(f"render      {probe()}")
    except Exception as error:  # report, then fail: nothing below can work without a device
        print(f"render      NO DEVICE: {error}\n  run scripts/setup.sh (installs Mesa lavapipe on Debian 12)")
        return 1

    import sugar_envs  # noqa: F401

    env = EnvOptions(robot_mesh=args.robot_mesh).make(args.task)
    times = []
    for seed in range(args.repeats + 1):
        env.reset(seed=seed)
        times.append(env.unwrapped.timing.observe)
    env.close()
    median_ms = 1000 * statistics.median(times[1:])  # the first render compiles shaders
    print(f"observation {median_ms:.1f} ms per keystep (median of {args.repeats}, {args.task}, "
          f"{args.robot_mesh} Panda mesh, 3 cameras)")
    return 0


def demo(args: argparse.Namespace) -> int:

    import sugar_envs
    from sugar_envs.rollout import run_expert
    from sugar_envs.visualize import save_task_overview

    out = Path(args.out)
    rows, table = [], []
    for task_id in sugar_envs.task_ids():
        options = EnvOptions(robot_mesh=args.robot_mesh, observation=ObservationConfig(robot_points=args.robot_points))
        env = options.make(task_id, render_mode="rgb_array")
        obs, _ = env.reset(seed=0)
        rows.append({"title": task_id, "images": env.render(), "pointcloud": obs["pointcloud"]})
        episodes = [run_expert(env, seed) for seed in range(args.episodes)]
        env.close()
        observations = sum(len(e.observations) for e in episodes)
        table.append({
            "task": task_id, "success": sum(e.success for e in episodes), "episodes": len(episodes),
            "seconds_per_episode": statistics.median(e.seconds for e in episodes),
            "ms_per_observation": 1000 * sum(e.observe_s for e in episodes) / observations,
        })
    print(f"\n{'task':<24} {'expert success':>14} {'s/episode':>10} {'ms/observation':>15}")
    for row in table:
        print(f"{row['task']:<24} {row['success']:>7}/{row['episodes']:<6} {row['seconds_per_episode']:>10.2f} "
              f"{row['ms_per_observation']:>15.1f}")
    picture = save_task_overview(rows, out / "tasks_overview.png")
    write_json_atomic(out / "demo.json", table)
    print(f"\nwrote {picture} (camera views and fused point cloud of each task) and {out / 'demo.json'}")
    return 0 if all(r["success"] == r["episodes"] for r in table) else 1


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="sugar-envs", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    commands = parser.add_subparsers(dest="command", required=True)
    check = commands.add_parser("doctor", help="render device, versions, observation cost")
    check.add_argument("--task", default="SugarReachTarget-v0")
    check.add_argument("--robot-mesh", choices=("lowpoly", "full"), default="lowpoly")
    check.add_argument("--repeats", type=int, default=10)
    show = commands.add_parser("demo", help="run the experts of every task and draw their observations")
    show.add_argument("--episodes", type=int, default=3, help="expert episodes per task (seeds 0..N-1)")
    show.add_argument("--out", default="outputs/demo", help="directory for the picture and JSON")
    show.add_argument("--robot-mesh", choices=("lowpoly", "full"), default="lowpoly")
    show.add_argument("--robot-points", choices=ROBOT_POINTS, default="all",
                      help="the arm's links in the cloud: all, only the gripper, or none")
    args = parser.parse_args(argv)
    if getattr(args, "episodes", 1) < 1 or getattr(args, "repeats", 1) < 1:
        parser.error("--episodes and --repeats must be >= 1")
    return {"doctor": doctor, "demo": demo}[args.command](args)


if __name__ == "__main__":
    sys.exit(main())
