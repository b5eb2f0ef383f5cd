"""Corpus files without a simulator: shard round trip, refusal of damaged or foreign files, the writer's lock and
its refusal to mix settings, the catalogue and its held-out split."""

import json

import numpy as np
import pytest

from sugar_envs.scenes.catalogue import HELDOUT_CATEGORIES, collision_mesh, extents, is_heldout, load_catalogue
from sugar_envs.scenes.corpus import ScenesConfig, corpus_info, prepare_folder, writer_lock
from sugar_envs.scenes.generate import SceneOptions
from sugar_envs.scenes.shards import CORPUS_FILE, CorpusError, read_shard, shard_path, write_shard
from sugar_policy.pretrain import read_samples


def synthetic_sample(rng, index, points=64):
    valid = rng.random(points) < 0.3
    pose = np.tile(np.eye(4, dtype=np.float32), (points, 1, 1))
    table = rng.normal(size=(3, 4, 4)).astype(np.float32)
    pose[valid] = table[rng.integers(0, 3, size=valid.sum())]
    return {
        "points": np.concatenate([rng.uniform(-0.5, 0.5, (points, 3)), rng.uniform(0, 1, (points, 3))], axis=1)
        .astype(np.float32),
        "instance_id": rng.integers(0, 5, points).astype(np.int32),
        "objects": [{"instance_id": 1, "category": "cup", "colour": "red", "description": "a red cup"}],
        "expressions": [("the red cup", 1)], "caption": "a red cup",
        "grasps": {"valid": valid, "pose": pose, "width": np.where(valid, 0.04, 0).astype(np.float32)},
        "camera_poses": np.eye(4, dtype=np.float32)[None], "kind": "multi", "split": "train", "index": index,
        "seed": 0,
    }


def write_corpus(root, samples, shard_size=2):
    info = corpus_info(SceneOptions(catalogue="primitives"), 0, len(samples), shard_size)
    prepare_folder(root, info)
    for shard in range(-(-len(samples) // shard_size)):
        chunk = samples[shard * shard_size:(shard + 1) * shard_size]
        write_shard(shard_path(root, shard), shard, shard * shard_size, chunk)


def test_shards_round_trip(tmp_path):
    rng = np.random.default_rng(0)
    samples = [synthetic_sample(rng, i) for i in range(5)]
    write_corpus(tmp_path, samples)
    read = list(read_samples(tmp_path))
    assert len(read) == 5
    for original, back in zip(samples, read, strict=True):
        np.testing.assert_allclose(back["points"], original["points"], atol=5e-4)  # float16 on disk
        assert back["points"].dtype == np.float32
        np.testing.assert_array_equal(back["instance_id"], original["instance_id"])
        np.testing.assert_array_equal(back["grasps"]["valid"], original["grasps"]["valid"])
        np.testing.assert_array_equal(back["grasps"]["pose"], original["grasps"]["pose"])
        np.testing.assert_array_equal(back["grasps"]["width"], original["grasps"]["width"])
        assert back["objects"] == original["objects"] and back["expressions"] == original["expressions"]
        assert back["index"] == original["index"]


def test_a_truncated_shard_is_refused_by_name(tmp_path):
    rng = np.random.default_rng(1)
    write_corpus(tmp_path, [synthetic_sample(rng, i) for i in range(4)])
    path = shard_path(tmp_path, 1)
    path.write_bytes(path.read_bytes()[: path.stat().st_size // 2])
    with pytest.raises(CorpusError, match="shard-00001.h5"):
        list(read_samples(tmp_path))


def test_foreign_and_missing_files_are_refused(tmp_path):
    with pytest.raises(CorpusError, match="no corpus.json"):
        list(read_samples(tmp_path))
    rng = np.random.default_rng(2)
    write_corpus(tmp_path, [synthetic_sample(rng, i) for i in range(4)])
    shard_path(tmp_path, 1).unlink()
    with pytest.raises(CorpusError, match="missing shard"):
        list(read_samples(tmp_path))
    import h5py

    foreign = tmp_path / "foreign.h5"
    with h5py.File(foreign, "w") as file:
        file.create_dataset("points", data=np.zeros(3))
    with pytest.raises(CorpusError, match="not a sugar-scenes shard"):
        list(read_shard(foreign))
    info = json.loads((tmp_path / CORPUS_FILE).read_text())
    (tmp_path / CORPUS_FILE).write_text(json.dumps({**info, "format_version": 99}))
    with pytest.raises(CorpusError, match="version 99"):
        list(read_samples(tmp_path))


def test_a_second_writer_is_refused(tmp_path):
    with writer_lock(tmp_path), pytest.raises(CorpusError, match="another process"), writer_lock(tmp_path):
        pass
    with writer_lock(tmp_path):  # released after the first writer finished
        pass


def test_resuming_with_other_settings_names_the_difference(tmp_path):
    prepare_folder(tmp_path, corpus_info(SceneOptions(catalogue="primitives"), 0, 10, 5))
    prepare_folder(tmp_path, corpus_info(SceneOptions(catalogue="primitives"), 0, 10, 5))  # same: accepted
    with pytest.raises(CorpusError, match="seed: on disk 0, now 1"):
        prepare_folder(tmp_path, corpus_info(SceneOptions(catalogue="primitives"), 1, 10, 5))
    with pytest.raises(CorpusError, match="options"):
        prepare_folder(tmp_path, corpus_info(SceneOptions(catalogue="primitives", kind="single"), 0, 10, 5))


def test_a_folder_with_other_files_is_not_used(tmp_path):
    (tmp_path / "notes.txt").write_text("mine")
    with pytest.raises(CorpusError, match="not empty"):
        prepare_folder(tmp_path, corpus_info(SceneOptions(catalogue="primitives"), 0, 10, 5))


@pytest.mark.parametrize("bad", [dict(kind="pile"), dict(cameras="2"), dict(min_objects=0),
                                 dict(min_objects=5, max_objects=3), dict(table_share=1.5), dict(voxel_size=-1),
                                 dict(num_points=True)])
def test_scene_options_refuse_bad_values(bad):
    with pytest.raises(ValueError):
        SceneOptions(**bad)


def test_scene_options_round_trip_and_refuse_unknown_keys():
    options = SceneOptions(kind="single", cameras="3")
    assert SceneOptions.from_dict(options.to_dict()) == options
    with pytest.raises(ValueError, match="unknown scene option"):
        SceneOptions.from_dict({"kinds": "single"})
    with pytest.raises(ValueError, match="count"):
        ScenesConfig(out="x", scene=options, count=0)


def test_primitive_catalogue_and_its_heldout_split():
    catalogue = load_catalogue("primitives")
    train, heldout = catalogue.split("train"), catalogue.split("heldout")
    assert len(train) + len(heldout) == len(catalogue.objects) == 8 * 20 * 3
    assert all(o.split == "heldout" for o in catalogue.objects if o.category in HELDOUT_CATEGORIES)
    assert not {(o.category, o.colour) for o in train} & {(o.category, o.colour) for o in heldout}
    assert {o.category for o in heldout} - {o.category for o in train}, "a whole category must be held out"
    assert 0.05 < sum(is_heldout(o.category, o.colour) for o in train + heldout) / len(catalogue.objects) < 0.4
    assert len({o.key for o in catalogue.objects}) == len(catalogue.objects)
    assert catalogue.digest() == load_catalogue("primitives").digest()
    for key in ("key", "source", "category", "colour", "size", "split", "licence", "shape"):
        assert key in catalogue.objects[0].manifest()


def test_primitive_collision_meshes_match_their_extents():
    for obj in load_catalogue("primitives").objects[::7]:
        mesh = collision_mesh(obj)
        np.testing.assert_allclose(mesh.extents, extents(obj), atol=2e-3, err_msg=obj.key)
        np.testing.assert_allclose(mesh.bounds.mean(axis=0), 0, atol=2e-3, err_msg=obj.key)


def test_default_catalogue_reads_pybullet_objects():
    pytest.importorskip("pybullet_data")
    catalogue = load_catalogue("default")
    blobs = [o for o in catalogue.objects if o.category == "blob"]
    assert len(blobs) == 999  # random_urdfs/168 has NaN vertices and is left out
    assert all(np.isfinite(extents(o)).all() for o in catalogue.objects if o.source == "pybullet")
    named = {o.category for o in catalogue.objects if o.source == "pybullet"} - {"blob"}
    assert {"duck", "mug", "teddy bear"} <= named
    for obj in [*blobs[::250], *(o for o in catalogue.objects if o.category in named)]:
        size = extents(obj)
        assert size.min() > 0.004 and size.max() < 0.13, (obj.key, size)
        np.testing.assert_allclose(collision_mesh(obj).bounds.mean(axis=0), 0, atol=1e-6, err_msg=obj.key)


def test_a_failed_draw_is_drawn_again_from_its_attempt_number(monkeypatch):
    from sugar_envs.scenes import generate

    calls = []

    def draw(options, seed, index, attempt, grasp_cache):
        calls.append(attempt)
        if attempt < 2:
            raise generate.SampleDrawError("every dropped object left the table")
        return {"index": index, "attempt": attempt}

    monkeypatch.setattr(generate, "draw_sample", draw)
    assert generate.make_sample(SceneOptions(), 0, 5) == {"index": 5, "attempt": 2} and calls == [0, 1, 2]
    monkeypatch.setattr(generate, "draw_sample", lambda *a: (_ for _ in ()).throw(generate.SampleDrawError("no")))
    with pytest.raises(RuntimeError, match="failed 5 draws"):
        generate.make_sample(SceneOptions(), 0, 5)


def test_libero_catalogue_without_its_packages_says_how_to_install(monkeypatch):
    from sugar_envs.scenes import catalogue, libero

    pytest.importorskip("pybullet_data")
    monkeypatch.setattr(libero, "libero_asset_dirs", lambda: [])
    catalogue.load_catalogue.cache_clear()
    try:
        with pytest.raises(RuntimeError, match=r"sugar-bench\[libero\]"):
            catalogue.load_catalogue("libero")
    finally:
        catalogue.load_catalogue.cache_clear()
