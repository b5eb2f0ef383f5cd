"""What the observation cloud is made of, per task: the share of its N points on the arm's links, on the gripper
(hand and fingers) and on the rest of the scene, and how many distinct scene voxels it holds, with the default
cloud (``robot_points=all``) and with ``robot_points=gripper``; means over the reset scenes of ``--seeds`` seeds.
Prints a table and writes JSON.

    python benchmarks/cloud_composition.py [--seeds 5] [--out outputs/bench/cloud_composition.json]
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

import sugar_envs
from sugar_envs.files import write_json_atomic
from sugar_envs.observation import ObservationConfig
from sugar_envs.options import EnvOptions
from sugar_envs.robot import GRIPPER_LINKS


def composition(task: str, robot_points: str, seeds: int) -> dict:
    """Mean shares of the cloud's points on the arm, the gripper and the scene, and distinct scene voxels."""
    env = EnvOptions(observation=ObservationConfig(robot_points=robot_points)).make(task)
    shares = {"arm": [], "gripper": [], "scene": [], "scene_voxels": []}
    for seed in range(seeds):
        obs, _ = env.reset(seed=seed)
        links = env.unwrapped.robot_link_ids()
        ids = obs["instance_id"]
        gripper = np.isin(ids, [i for i, name in links.items() if name in GRIPPER_LINKS])
        arm = np.isin(ids, list(links)) & ~gripper
        scene = ~(arm | gripper)
        shares["arm"].append(arm.mean())
        shares["gripper"].append(gripper.mean())
        shares["scene"].append(scene.mean())
        shares["scene_voxels"].append(len(np.unique(obs["pointcloud"][scene, :3], axis=0)))
    env.close()
    return {key: float(np.mean(values)) for key, values in shares.items()}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--seeds", type=int, default=5, help="reset scenes per task (seeds 0..N-1)")
    parser.add_argument("--out", default="outputs/bench/cloud_composition.json")
    args = parser.parse_args()
    if args.seeds < 1:
        parser.error("--seeds must be >= 1")
    rows = {}
    print(f"{'task':<22} {'arm':>5} {'gripper':>8} {'scene':>6} {'voxels':>7} | {'gripper-only: scene':>19} "
          f"{'voxels':>7}")
    for task in sugar_envs.task_ids():
        rows[task] = {choice: composition(task, choice, args.seeds) for choice in ("all", "gripper")}
        full, only = rows[task]["all"], rows[task]["gripper"]
        print(f"{task:<22} {full['arm']:>5.0%} {full['gripper']:>8.0%} {full['scene']:>6.0%} "
              f"{full['scene_voxels']:>7.0f} | {only['scene']:>19.0%} {only['scene_voxels']:>7.0f}")
    write_json_atomic(Path(args.out), {"seeds": args.seeds, "tasks": rows})
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
