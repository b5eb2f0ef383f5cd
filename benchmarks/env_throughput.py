"""Keystep env throughput: per task and Panda mesh, median seconds per keystep split into plan / execute /
observe, and scripted-expert episodes per minute, for this release and the previous one (ManiSkill's controller
setting the drive targets, the floor drawn, the pictures read through ManiSkill's ``get_obs`` and its fusion, kept
below as ``previous_camera_points`` and ``previous_fusion``) alternated episode
by episode on one env; then, per task, both releases' observation of one scene with the cameras' render and the
fusion timed apart. Prints tables and writes JSON.

    python benchmarks/env_throughput.py --episodes 10 --out outputs/bench/env_throughput.json

Both meshes, and both observations, run in the same process, task by task, so their ratios are meaningful on a
noisy machine.
"""

from __future__ import annotations

import argparse
import contextlib
import functools
import platform
import statistics
import time
from unittest import mock

import numpy as np

import sugar_envs
from sugar_envs import keystep_env
from sugar_envs.base_task import set_drawn
from sugar_envs.cameras import CAMERA_UIDS
from sugar_envs.files import write_json_atomic
from sugar_envs.fusion import TABLE_TOP_Z, FusedCloud, fuse_points, sample_fixed, voxel_first_indices_by_rows
from sugar_envs.options import EnvOptions
from sugar_envs.rollout import run_expert

MESHES = ("lowpoly", "full")
PARTS = ("plan", "execute", "observe")


RELEASES = ("current", "previous")


@contextlib.contextmanager
def previous_release(env):
    """Within it, ``env`` keysteps as the previous release did: ManiSkill's controller sets the drive targets,
    scenes built from the next reset on draw the floor, and the fusion is ``previous_fusion``."""
    unwrapped = env.unwrapped
    lowest = unwrapped.task.lowest_observed_z
    unwrapped.task.lowest_observed_z = None
    try:
        with mock.patch.object(keystep_env, "DirectDrive", lambda task: None), \
                mock.patch.object(unwrapped, "fuse", functools.partial(unwrapped.fuse, fusion=previous_fusion)), \
                mock.patch.object(unwrapped, "camera_points", functools.partial(previous_camera_points, unwrapped)):
            yield
    finally:
        unwrapped.task.lowest_observed_z = lowest


def measure(task_id: str, mesh: str, episodes: int) -> list[dict]:
    """One row per release: the same expert episodes, one release's then the other's seed by seed (each episode
    starts in a rebuilt scene, so each is wholly one release's), with identical actions checked."""
    env = EnvOptions(robot_mesh=mesh).make(task_id)
    run_expert(env, 10_000)  # warm-up: shader compilation, planner caches; the next reset rebuilds the scene
    rollouts, seconds = {name: [] for name in RELEASES}, dict.fromkeys(RELEASES, 0.0)
    for seed in range(episodes):
        for name in RELEASES if seed % 2 == 0 else RELEASES[::-1]:
            with previous_release(env) if name == "previous" else contextlib.nullcontext():
                rollout = run_expert(env, seed)
            rollouts[name].append(rollout)
            seconds[name] += rollout.seconds
    env.close()
    for ours, theirs in zip(rollouts["current"], rollouts["previous"], strict=True):
        if len(ours.actions) != len(theirs.actions) or not all(map(np.array_equal, ours.actions, theirs.actions)):
            raise RuntimeError(f"{task_id}: the two releases' expert episodes differ")
    rows = []
    for name in RELEASES:
        timings = [timing for rollout in rollouts[name] for timing in rollout.step_timings]
        medians = {f"{part}_s": statistics.median(getattr(t, part) for t in timings) for part in PARTS}
        rows.append({"task": task_id, "mesh": mesh, "release": name, "episodes": episodes,
                     "success": sum(r.success for r in rollouts[name]), "keysteps": len(timings), **medians,
                     "keystep_s": sum(medians.values()), "episodes_per_min": 60 * episodes / seconds[name]})
    return rows


def previous_camera_points(unwrapped) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The previous release's ``KeystepEnv.camera_points``: each camera's pictures through ManiSkill's ``get_obs``
    (torch tensors), read between the other cameras' renders."""
    task = unwrapped.task
    task.scene.update_render(update_sensors=True, update_human_render_cameras=False)
    xyz, rgb, seg = [], [], []
    sensors = task.scene.sensors
    for uid in CAMERA_UIDS:
        sensors[uid].capture()
    for uid in CAMERA_UIDS:
        sensor = sensors[uid]
        images = sensor.get_obs(rgb=True, depth=False, position=True, segmentation=True)
        cam2world = sensor.get_params()["cam2world_gl"][0].cpu().numpy().astype(np.float64)
        points = images["position"][0].cpu().numpy().reshape(-1, 3).astype(np.float64) / 1000.0
        xyz.append(points @ cam2world[:3, :3].T + cam2world[:3, 3])
        rgb.append(images["rgb"][0].cpu().numpy().reshape(-1, 3))
        seg.append(images["segmentation"][0].cpu().numpy().reshape(-1).astype(np.int32))
    return np.concatenate(xyz), np.concatenate(rgb), np.concatenate(seg)


def previous_voxel_first_indices(xyz: np.ndarray, voxel_size: float) -> np.ndarray:
    """The previous release's voxel selection: np.unique over packed keys made from (M, 3) rows."""
    if voxel_size <= 0 or len(xyz) == 0:
        return np.arange(len(xyz))
    keys = np.floor(xyz / voxel_size).astype(np.int64)
    keys -= keys.min(axis=0)
    extent = keys.max(axis=0) + 1
    if np.prod(extent.astype(np.float64)) >= 2.0**62:
        return voxel_first_indices_by_rows(xyz, voxel_size)
    _, first = np.unique((keys[:, 0] * extent[1] + keys[:, 1]) * extent[2] + keys[:, 2], return_index=True)
    return np.sort(first)


def previous_fusion(xyz, rgb, seg, *, workspace_low, workspace_high, num_points, voxel_size, keep_table,
                    table_margin, rng, drop_ids=()) -> FusedCloud:
    """The previous release's ``fuse_points``: a full copy of every array after each step (``drop_ids``, newer,
    is applied the same way, so that both give one cloud under any options)."""
    keep = (seg != 0) & np.all((xyz >= workspace_low) & (xyz <= workspace_high), axis=1)
    if not keep_table:
        keep &= xyz[:, 2] > TABLE_TOP_Z + table_margin
    keep &= ~np.isin(seg, np.asarray(drop_ids, dtype=seg.dtype))
    xyz, rgb, seg = xyz[keep], rgb[keep], seg[keep]
    voxels = previous_voxel_first_indices(xyz, voxel_size)
    xyz, rgb, seg = xyz[voxels], rgb[voxels], seg[voxels]
    pick = sample_fixed(len(xyz), num_points, rng)
    return FusedCloud(xyz[pick].astype(np.float32), rgb[pick].astype(np.float32) / 255.0, seg[pick].astype(np.int32))


def measure_observation(task_id: str, repeats: int) -> dict:
    """Median seconds of one observation (the reset scene) with this release's path and the previous one's,
    alternated so that machine noise hits both alike; also the render and the fusion apart. Checks that both
    give the same cloud."""
    env = EnvOptions().make(task_id)
    env.reset(seed=10_000)
    unwrapped = env.unwrapped
    ground = unwrapped.task.table_scene.ground

    def observe(floor_drawn: bool, camera_points, fusion) -> tuple[FusedCloud, float, float]:
        """One observation of the scene: the cloud, the render's and the fusion's seconds."""
        set_drawn(ground, floor_drawn)
        start = time.perf_counter()
        raw = camera_points()
        rendered = time.perf_counter()
        cloud = unwrapped.fuse(*raw, fusion=fusion)
        return cloud, rendered - start, time.perf_counter() - rendered

    releases = {"current": (False, unwrapped.camera_points, fuse_points),
                "previous": (True, functools.partial(previous_camera_points, unwrapped), previous_fusion)}
    seconds = {f"{name}_{part}": [] for name in releases for part in ("render", "fusion")}
    same = True
    for _ in range(repeats):
        clouds = []
        for name, (floor_drawn, camera_points, fusion) in releases.items():
            cloud, render_s, fusion_s = observe(floor_drawn, camera_points, fusion)
            seconds[f"{name}_render"].append(render_s)
            seconds[f"{name}_fusion"].append(fusion_s)
            clouds.append(cloud)
        same &= all(np.array_equal(getattr(clouds[0], k), getattr(clouds[1], k)) for k in ("xyz", "rgb", "instance_id"))
    env.close()
    medians = {f"{key}_s": statistics.median(values) for key, values in seconds.items()}
    totals = {name: statistics.median(r + f for r, f in zip(seconds[f"{name}_render"], seconds[f"{name}_fusion"],
                                                             strict=True)) for name in releases}
    return {"task": task_id, **medians, "current_s": totals["current"], "previous_s": totals["previous"],
            "speed_up": totals["previous"] / totals["current"], "same_clouds": bool(same)}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--episodes", type=int, default=10)
    parser.add_argument("--tasks", nargs="*", default=None, help="default: every registered task")
    parser.add_argument("--observation-repeats", type=int, default=20,
                        help="timed observations per task, this release's and the previous one's")
    parser.add_argument("--out", default="outputs/bench/env_throughput.json")
    args = parser.parse_args()
    tasks = args.tasks or sugar_envs.task_ids()
    rows = [row for task in tasks for mesh in MESHES for row in measure(task, mesh, args.episodes)]
    print(f"{'task':<24} {'mesh':<8} {'release':<9} {'plan ms':>8} {'exec ms':>8} {'obs ms':>8} {'keystep ms':>10} "
          f"{'ep/min':>7} {'success':>8}")
    for r in rows:
        print(f"{r['task']:<24} {r['mesh']:<8} {r['release']:<9} {1000 * r['plan_s']:>8.1f} "
              f"{1000 * r['execute_s']:>8.1f} {1000 * r['observe_s']:>8.1f} {1000 * r['keystep_s']:>10.1f} "
              f"{r['episodes_per_min']:>7.1f} {r['success']:>4}/{r['episodes']}")
    observation = [measure_observation(task, args.observation_repeats) for task in tasks]
    print(f"\n{'task':<24} {'render ms (prev/now)':>21} {'fusion ms (prev/now)':>21} {'observe ms (prev/now)':>22} "
          f"{'speed-up':>8} {'same':>5}")
    for r in observation:
        print(f"{r['task']:<24} {1000 * r['previous_render_s']:>10.2f} / {1000 * r['current_render_s']:<8.2f} "
              f"{1000 * r['previous_fusion_s']:>10.2f} / {1000 * r['current_fusion_s']:<8.2f} "
              f"{1000 * r['previous_s']:>10.2f} / {1000 * r['current_s']:<9.2f} {r['speed_up']:>7.2f}x "
              f"{str(r['same_clouds']):>5}")
    meta = {"machine": platform.node(), "processor": platform.processor(), "python": platform.python_version(),
            "note": "medians over every keystep of every episode; one process, both meshes back to back per task, "
                    "this release's episodes and the previous one's alternated seed by seed; "
                    "observation: medians over repeats of the reset scene, this release's path and the previous "
                    "one's alternated on one env"}
    print(f"wrote {write_json_atomic(args.out, {'meta': meta, 'rows': rows, 'observation': observation})}")


if __name__ == "__main__":
    main()
