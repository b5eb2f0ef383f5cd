"""The scene corpus end to end: generator -> shards -> reader, labels checked against scene state, the same corpus
for 1 and 2 workers, and nothing lost when a run is interrupted or killed."""

import os
import signal
import subprocess
import sys
import time

import numpy as np
import pytest
import trimesh

from sugar_envs.colors import COLOURS
from sugar_envs.scenes.catalogue import load_catalogue
from sugar_envs.scenes.corpus import generate_corpus
from sugar_envs.scenes.expressions import SceneObject
from sugar_envs.scenes.generate import SceneOptions, make_sample, transformed_mesh
from sugar_envs.scenes.grasps import hand_boxes
from sugar_envs.scenes.shards import read_samples, shard_path
from tests.unit.test_expressions import satisfying

pytestmark = pytest.mark.sim

OPTIONS = SceneOptions(catalogue="primitives", grasp_library_size=40, max_objects=6)
COUNT, SHARD_SIZE = 6, 2


@pytest.fixture(scope="module")
def grasp_cache(tmp_path_factory):
    return tmp_path_factory.mktemp("grasps")


@pytest.fixture(scope="module")
def reference(tmp_path_factory, grasp_cache):
    root = tmp_path_factory.mktemp("reference")
    generate_corpus(root, OPTIONS, seed=3, count=COUNT, shard_size=SHARD_SIZE, grasp_cache=grasp_cache,
                    progress=False)
    return root


def same_samples(a, b):
    a, b = list(read_samples(a)), list(read_samples(b))
    assert len(a) == len(b) == COUNT
    for x, y in zip(a, b, strict=True):
        np.testing.assert_array_equal(x["points"], y["points"])
        np.testing.assert_array_equal(x["instance_id"], y["instance_id"])
        np.testing.assert_array_equal(x["grasps"]["pose"], y["grasps"]["pose"])
        assert x["objects"] == y["objects"] and x["expressions"] == y["expressions"]


def test_generator_file_reader_round_trip(reference, grasp_cache):
    read = list(read_samples(reference))
    assert [s["index"] for s in read] == list(range(COUNT))
    for sample in read[:2]:
        made = make_sample(OPTIONS, 3, sample["index"], grasp_cache=grasp_cache)
        np.testing.assert_allclose(sample["points"], made["points"], atol=5e-4)
        np.testing.assert_array_equal(sample["instance_id"], made["instance_id"])
        np.testing.assert_array_equal(sample["grasps"]["valid"], made["grasps"]["valid"])
        np.testing.assert_allclose(sample["grasps"]["pose"], made["grasps"]["pose"], atol=1e-6)
        np.testing.assert_array_equal(sample["grasps"]["width"], made["grasps"]["width"])
        assert sample["objects"] == made["objects"] and sample["expressions"] == made["expressions"]
        assert sample["points"].shape == (OPTIONS.num_points, 6) and sample["points"].dtype == np.float32


def test_labels_agree_with_scene_state(reference):
    catalogue = load_catalogue("primitives")
    by_key = catalogue.by_key()
    categories = sorted({o.category for o in catalogue.objects}, key=len, reverse=True)
    colours = [c.name for c in COLOURS]
    grasped = 0
    for sample in read_samples(reference):
        objects = sample["objects"]
        assert 2 <= len(objects) <= OPTIONS.max_objects
        assert set(np.unique(sample["instance_id"])) <= {0, *(o["instance_id"] for o in objects)}
        meshes = {}
        for o in objects:
            pose = np.eye(4)
            pose[:3, :3] = trimesh.transformations.quaternion_matrix(o["pose"][3:])[:3, :3]
            pose[:3, 3] = o["pose"][:3]
            meshes[o["instance_id"]] = transformed_mesh(by_key[o["key"]], pose)
            own = sample["points"][sample["instance_id"] == o["instance_id"], :3]
            low, high = np.asarray(o["position"]) - np.asarray(o["extents"]) / 2, np.asarray(o["position"]) + \
                np.asarray(o["extents"]) / 2
            assert np.all(own >= low - 0.01) and np.all(own <= high + 0.01), o["key"]  # points on their object
        scene = [SceneObject(o["instance_id"], o["category"], o["colour"], tuple(o["extents"]), tuple(o["position"]),
                             o["num_points"]) for o in objects]
        for text, target in sample["expressions"]:
            assert [m.instance_id for m in satisfying(text, scene, categories, colours)] == [target], text
        manager = trimesh.collision.CollisionManager()
        for instance, mesh in meshes.items():
            manager.add_object(str(instance), mesh)
        valid = sample["grasps"]["valid"]
        assert not valid[sample["instance_id"] == 0].any()
        rows = np.concatenate([sample["grasps"]["pose"][valid].reshape(-1, 16), sample["grasps"]["width"][valid, None]],
                              axis=1)
        distinct = np.unique(rows, axis=0)
        grasped += len(distinct)
        for row in distinct:
            pose, width = row[:16].reshape(4, 4), float(row[16])
            assert 0 < width < 0.075
            for box_extents, box_pose in hand_boxes(width):
                box = trimesh.creation.box(extents=box_extents, transform=pose @ box_pose)
                assert not manager.in_collision_single(box), "a kept grasp's hand touches the scene"
                assert box.bounds[0][2] > 0.0, "a kept grasp's hand reaches into the table"
    assert grasped > 0


def test_single_object_samples(tmp_path, grasp_cache):
    options = SceneOptions(kind="single", catalogue="primitives", grasp_library_size=40)
    for index in range(2):
        sample = make_sample(options, 0, index, grasp_cache=grasp_cache)
        assert len(sample["objects"]) == 1 and set(np.unique(sample["instance_id"])) == {1}
        assert sample["expressions"] == [] and len(sample["camera_poses"]) == 3
        assert sample["objects"][0]["description"].endswith(sample["objects"][0]["category"])


def test_one_and_two_workers_give_the_same_corpus(reference, tmp_path, grasp_cache):
    generate_corpus(tmp_path, OPTIONS, seed=3, count=COUNT, shard_size=SHARD_SIZE, workers=2,
                    grasp_cache=grasp_cache, progress=False)
    same_samples(reference, tmp_path)


def command(root, grasp_cache):
    return [sys.executable, "-m", "sugar_policy.cli", "scenes", "--out", str(root), "--count", str(COUNT),
            "--shard-size", str(SHARD_SIZE), "--seed", "3", "--catalogue", "primitives", "--grasp-library-size",
            "40", "--max-objects", "6", "--grasp-cache", str(grasp_cache)]


# The CLI, with the sample after the first shard's first one pausing the process (SIGSTOP), so the test stops it
# at a known point: shard 0 written, shard 1 half made. Polling for a shard instead raced the generator. A test run
# started in the background by a non-interactive shell inherits an ignored SIGINT, which Python then keeps: the run
# restores Python's own handler, so that SIGINT is a user's Ctrl-C in any case.
PAUSED_RUN = f"""
import os, signal, sys
signal.signal(signal.SIGINT, signal.default_int_handler)
import sugar_envs.scenes.corpus as corpus
from sugar_policy.cli import main
make_sample = corpus.make_sample
def paused(options, seed, index, **kwargs):
    if index == {SHARD_SIZE + 1}:
        os.kill(os.getpid(), signal.SIGSTOP)
    return make_sample(options, seed, index, **kwargs)
corpus.make_sample = paused
sys.exit(main(sys.argv[1:]))
"""


def wait_until_paused(process: subprocess.Popen, seconds: float) -> None:
    deadline = time.monotonic() + seconds
    while time.monotonic() < deadline:
        pid, status = os.waitpid(process.pid, os.WUNTRACED | os.WNOHANG)
        if pid:
            assert os.WIFSTOPPED(status), f"the run ended before its pause: {process.stderr.read()!r}"
            return
        time.sleep(0.02)
    raise AssertionError("the run did not reach its pause in time")


@pytest.mark.parametrize("stop", [signal.SIGINT, signal.SIGKILL])
def test_an_interrupted_or_killed_run_resumes_to_the_same_corpus(reference, tmp_path, grasp_cache, stop):
    process = subprocess.Popen([sys.executable, "-c", PAUSED_RUN, *command(tmp_path, grasp_cache)[3:]],
                               stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                               env={**os.environ, "PYTHONUNBUFFERED": "1"})
    wait_until_paused(process, 120)
    process.send_signal(stop)
    os.kill(process.pid, signal.SIGCONT)  # a pending SIGINT is handled once the process runs again
    process.communicate(timeout=60)
    finished = [k for k in range(COUNT // SHARD_SIZE) if shard_path(tmp_path, k).exists()]
    assert finished == [0]
    if stop == signal.SIGINT:
        assert process.returncode == 130
    assert not list((tmp_path / "shards").glob(".*.tmp-*")) or stop == signal.SIGKILL
    subprocess.run(command(tmp_path, grasp_cache), check=True, capture_output=True, timeout=300)
    same_samples(reference, tmp_path)


def test_inspect_writes_pictures_and_ply(reference, tmp_path):
    from sugar_policy.cli import main

    assert main(["scenes-inspect", str(reference), "--render", "--samples", "1", "--ply", "--out",
                 str(tmp_path)]) == 0
    assert (tmp_path / "multi_000000.png").stat().st_size > 10_000
    import open3d

    cloud = open3d.io.read_point_cloud(str(tmp_path / "multi_000000.ply"))
    assert len(cloud.points) == OPTIONS.num_points


def test_the_largest_object_alone_starts_inside_its_walls():
    from sugar_envs.scenes.simulate import settled_poses, spread_radius

    bowl = load_catalogue("primitives").by_key()["primitive/bowl/red/large"]
    for seed in range(5):  # its room to move is 0 up to rounding: never a negative range
        poses = settled_poses([bowl], np.random.default_rng(seed), 50, np.zeros(2))
        assert np.abs(poses[0][:2, 3]).max() <= spread_radius([bowl])


def test_render_scene_is_rebuilt_before_entity_ids_overflow(grasp_cache):
    from sugar_envs.scenes import generate
    from sugar_envs.scenes.simulate import RenderStage

    made = [make_sample(OPTIONS, 9, i, grasp_cache=grasp_cache) for i in range(4)]
    previous = generate._stages.get(OPTIONS.image_size)
    stage = generate._stages[OPTIONS.image_size] = RenderStage(OPTIONS.image_size, max_entity_id=16)
    try:
        again = [make_sample(OPTIONS, 9, i, grasp_cache=grasp_cache) for i in range(4)]
    finally:
        if previous is not None:
            generate._stages[OPTIONS.image_size] = previous
    assert stage.rebuilds >= 1
    for a, b in zip(made, again, strict=True):
        np.testing.assert_array_equal(a["points"], b["points"])
        np.testing.assert_array_equal(a["instance_id"], b["instance_id"])


def test_samples_do_not_depend_on_physx_settings_left_by_other_code(grasp_cache):
    import sapien

    before = make_sample(OPTIONS, 4, 0, grasp_cache=grasp_cache)
    # what a ManiSkill env does to the whole process when it builds its scene
    sapien.physx.set_body_config(solver_position_iterations=25, solver_velocity_iterations=3, sleep_threshold=0.01)
    sapien.physx.set_shape_config(contact_offset=0.02, rest_offset=0.0)
    sapien.physx.set_default_material(static_friction=0.9, dynamic_friction=0.9, restitution=0.0)
    after = make_sample(OPTIONS, 4, 0, grasp_cache=grasp_cache)
    np.testing.assert_array_equal(before["points"], after["points"])
    assert before["objects"] == after["objects"]


def test_views_re_render_a_sample_from_its_stored_poses(reference):
    from sugar_envs.scenes.views import sample_views

    size = OPTIONS.image_size
    views = dict(sample_views(reference, size, start=1))
    assert sorted(views) == list(range(1, COUNT))
    for sample in list(read_samples(reference))[1:3]:
        pictures = views[sample["index"]]
        assert pictures.dtype == np.uint8 and pictures.shape == (len(sample["camera_poses"]), size, size, 3)
        # the cloud's colours are pixels of the views it was fused from: the re-rendered views hold them again
        pixels = {tuple(p) for p in pictures.reshape(-1, 3)}
        colours = np.round(sample["points"][:, 3:6] * 255).astype(np.uint8)
        found = np.mean([tuple(c) in pixels for c in colours])
        assert found > 0.95, found


def test_image_teacher_command_embeds_every_sample(reference, tmp_path):
    from sugar_policy.cli import main
    from sugar_policy.pretrain.image_teacher import load_image_features
    from tests.unit.test_image_teacher import FEATURES, save_tiny_clip

    clip = save_tiny_clip(tmp_path / "clip")
    assert main(["image-teacher", "--data", str(reference), "--clip", str(clip), "--image-size", "32"]) == 0
    features = load_image_features(reference, clip, COUNT)
    assert features.shape == (COUNT, FEATURES) and np.isfinite(features).all()
    assert len({tuple(np.round(row, 3)) for row in features}) == COUNT  # every scene looks different
