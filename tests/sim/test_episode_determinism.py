"""An episode depends only on its seed: for every task, episode B in a fresh env, B after another episode in the
same env, and B once more are identical at every keystep (observations, infos, rewards, termination) with the
expert's actions. (Before the env rebuilt its scene once the simulation had stepped, B after A drifted from the
grasp on: SugarPickLift-v0 by 8e-5 m in the gripper pose at keystep 2, with other instance ids.)"""

import gymnasium
import numpy as np
import pytest

pytest.importorskip("sapien")

import sugar_envs  # noqa: E402

pytestmark = pytest.mark.sim
EPISODE_A, EPISODE_B = 3, 11


def record(env, seed: int) -> list:
    """Every keystep's (observation, reward, terminated, truncated, info) of the expert's episode."""
    obs, info = env.reset(seed=seed, options={"variation": 0})
    steps = [(obs, 0.0, False, False, info)]
    for action in env.unwrapped.expert_keysteps():
        obs, reward, terminated, truncated, info = env.step(action)
        steps.append((obs, reward, terminated, truncated, info))
        if terminated or truncated:
            break
    return steps


def assert_identical(a: list, b: list, label: str) -> None:
    assert len(a) == len(b), f"{label}: {len(a)} keysteps against {len(b)}"
    for k, ((obs_a, *rest_a), (obs_b, *rest_b)) in enumerate(zip(a, b, strict=True)):
        assert obs_a.keys() == obs_b.keys()
        for key in obs_a:
            if isinstance(obs_a[key], np.ndarray):
                assert np.array_equal(obs_a[key], obs_b[key]), f"{label}: {key} differs at keystep {k}"
            else:
                assert obs_a[key] == obs_b[key], f"{label}: {key} differs at keystep {k}"
        reward_a, term_a, trunc_a, info_a = rest_a
        reward_b, term_b, trunc_b, info_b = rest_b
        assert (reward_a, term_a, trunc_a) == (reward_b, term_b, trunc_b), f"{label}: keystep {k}"
        timing_free = {key: value for key, value in info_a.items() if key != "timing"}
        assert timing_free == {key: value for key, value in info_b.items() if key != "timing"}, \
            f"{label}: info differs at keystep {k}"


@pytest.mark.parametrize("task_id", sugar_envs.task_ids())
def test_an_episode_depends_only_on_its_seed(task_id):
    fresh = gymnasium.make(task_id)
    alone = record(fresh, EPISODE_B)
    fresh.close()
    reused = gymnasium.make(task_id)
    record(reused, EPISODE_A)
    after_another = record(reused, EPISODE_B)
    once_more = record(reused, EPISODE_B)
    reused.close()
    assert len(alone) >= 2, f"{task_id}: the expert took no keystep"
    assert_identical(alone, after_another, f"{task_id}: seed {EPISODE_B} after seed {EPISODE_A}")
    assert_identical(alone, once_more, f"{task_id}: seed {EPISODE_B} run twice")


def test_a_rebuilt_scene_reuses_the_parsed_robot(monkeypatch):
    """Rebuilding the scene at reset does not parse the robot's URDF again (~14 ms of a rebuild): the process keeps
    the parsed description, and the test above shows the rebuilt robot behaves as a fresh one."""
    from mani_skill.utils.building.urdf_loader import URDFLoader

    parsed = []
    parse = URDFLoader.parse
    monkeypatch.setattr(URDFLoader, "parse", lambda self, *args, **kwargs: parsed.append(args[0])
                        or parse(self, *args, **kwargs))
    env = gymnasium.make("SugarReachTarget-v0")
    for seed in range(3):
        env.reset(seed=seed)
        env.step(env.unwrapped.expert_keysteps()[0])
    rebuilds = env.unwrapped._task._clears
    env.close()
    assert rebuilds >= 3, "the scene was not rebuilt at every reset after an episode"
    assert len(parsed) <= 1, f"the robot URDF was parsed {len(parsed)} times for {rebuilds} builds"


def test_each_controller_config_is_a_fresh_copy():
    """The robot's control-mode configs are built once per process, and each access hands out a copy: ManiSkill
    mutates the config it builds a controller from."""
    env = gymnasium.make("SugarReachTarget-v0")
    env.reset(seed=0)
    agent = env.unwrapped._task.agent
    configs = agent._controller_configs
    assert "pd_joint_pos" in list(configs) and len(configs) == len(agent.supported_control_modes)
    first = configs["pd_joint_pos"]
    first["gripper"] = None
    first["arm"].joint_names.append("not a joint")
    second = agent._controller_configs["pd_joint_pos"]
    env.close()
    assert second is not first and "not a joint" not in second["arm"].joint_names
    assert second["gripper"] is not None


def test_a_rebuilt_scene_gets_the_same_floor_without_remaking_its_mesh(monkeypatch):
    """The floor's 100 x 100 m visual mesh is made once per process (~3 ms a rebuild in Python); a rebuilt scene's
    floor has the same vertices, triangles, uvs and texture, and the same collision plane."""
    import sapien
    from mani_skill.utils.building import ground

    from sugar_envs import ground as kept_ground

    made = []
    monkeypatch.setattr(kept_ground, "_FLOOR_SHAPES", {})
    monkeypatch.setattr(kept_ground, "build_ground", lambda *a, **k: made.append(1) or ground.build_ground(*a, **k))

    def floor(env):
        entity = env.unwrapped._task.table_scene.ground._objs[0]
        part = entity.find_component_by_type(sapien.render.RenderBodyComponent).render_shapes[0].parts[0]
        planes = entity.find_component_by_type(sapien.physx.PhysxRigidStaticComponent).collision_shapes
        return (part.vertices, part.triangles, part.get_vertex_uv(), part.material.base_color_texture.filename,
                [(type(p).__name__, *p.local_pose.p, *p.local_pose.q) for p in planes])

    env = gymnasium.make("SugarReachTarget-v0")
    env.reset(seed=0)
    first = floor(env)
    env.step(env.unwrapped.expert_keysteps()[0])
    env.reset(seed=1)  # rebuilt: the simulation stepped
    rebuilt = floor(env)
    env.close()
    assert len(made) == 1, f"the floor mesh was made {len(made)} times for two builds"
    for a, b in zip(first[:3], rebuilt[:3], strict=True):
        assert np.array_equal(a, b)
    assert first[3] == rebuilt[3] and first[4] == rebuilt[4] and len(first[4]) == 1


def test_closing_envs_inside_collection_deferred_collects_once(monkeypatch):
    """A task env's close runs a full collection (what the skipped rebuild collections left), except inside
    ``collection_deferred``, which runs one for all the envs closed in it."""
    import gc

    from sugar_envs.collection import collection_deferred

    envs = [gymnasium.make(task) for task in ("SugarReachTarget-v0", "SugarPushButton-v0", "SugarPickLift-v0")]
    for env in envs:
        env.reset(seed=0)
    collections = []
    monkeypatch.setattr(gc, "collect", lambda *args: collections.append(args) or 0)
    envs[0].close()
    assert len(collections) == 1
    with collection_deferred():
        envs[1].close()
        envs[2].close()
        assert len(collections) == 1
    assert len(collections) == 2
