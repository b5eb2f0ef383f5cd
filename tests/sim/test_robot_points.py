"""``robot_points`` leaves the arm's links out of the cloud (``gripper``: all but the hand and fingers; ``none``:
every link), and the cloud's fixed N points go to the rest of the scene instead (as repeats where the scene has
fewer voxels than N)."""

import numpy as np
import pytest

pytest.importorskip("sapien")

from sugar_envs.observation import ObservationConfig  # noqa: E402
from sugar_envs.options import EnvOptions  # noqa: E402
from sugar_envs.robot import GRIPPER_LINKS  # noqa: E402

pytestmark = pytest.mark.sim


def observe(robot_points: str):
    env = EnvOptions(observation=ObservationConfig(robot_points=robot_points)).make("SugarPickLift-v0")
    obs, _ = env.reset(seed=0)
    names = env.unwrapped.robot_link_ids()
    env.close()
    return obs, names


def test_gripper_and_none_drop_the_arm_and_give_its_points_to_the_scene():
    clouds = {}
    for choice in ("all", "gripper", "none"):
        obs, robot_links = observe(choice)
        ids = obs["instance_id"]
        seen = {robot_links[i] for i in np.unique(ids) if i in robot_links}
        clouds[choice] = (obs, np.isin(ids, list(robot_links)))
        assert set(GRIPPER_LINKS) < set(robot_links.values()) and "panda_link0" in robot_links.values()
        if choice == "all":
            assert seen - set(GRIPPER_LINKS), "the arm should be in the default cloud"
        elif choice == "gripper":
            assert seen and seen <= set(GRIPPER_LINKS), seen
        else:
            assert not seen, seen
    scene_points = {c: {tuple(p) for p in obs["pointcloud"][~robot, :3].round(5)} for c, (obs, robot) in clouds.items()}
    assert scene_points["all"] <= scene_points["gripper"] == scene_points["none"]
    scene_share = {c: float(np.mean(~robot)) for c, (_, robot) in clouds.items()}
    assert scene_share["none"] == 1.0
    assert scene_share["gripper"] > 3 * scene_share["all"], scene_share


def test_the_demo_command_draws_the_clouds_with_the_robot_points_asked_for(tmp_path, monkeypatch):
    import sugar_envs
    import sugar_envs.visualize
    from sugar_envs.__main__ import main

    drawn = {}

    def keep_the_cloud(rows, path):
        drawn[path.parent.name] = rows[0]["pointcloud"]
        return path

    monkeypatch.setattr(sugar_envs, "task_ids", lambda: ["SugarReachTarget-v0"])
    monkeypatch.setattr(sugar_envs.visualize, "save_task_overview", keep_the_cloud)
    for choice in ("all", "none"):
        assert main(["demo", "--episodes", "1", "--out", str(tmp_path / choice), "--robot-points", choice]) == 0
    # without the arm, ReachTarget's cloud is the target and the distractors on the table: low and compact
    assert drawn["none"][:, 2].max() < drawn["all"][:, 2].max()
    assert (tmp_path / "none" / "demo.json").exists()


def test_the_composition_benchmark_splits_every_point_once():
    from benchmarks.cloud_composition import composition

    full, only = composition("SugarPickLift-v0", "all", 1), composition("SugarPickLift-v0", "gripper", 1)
    for shares in (full, only):
        assert shares["arm"] + shares["gripper"] + shares["scene"] == pytest.approx(1.0)
    assert only["arm"] == 0 and full["arm"] > 0.5 and only["scene"] > 3 * full["scene"]
    assert only["scene_voxels"] >= full["scene_voxels"] > 100
