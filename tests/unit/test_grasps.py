import importlib.util
import time
import warnings
from pathlib import Path

import numpy as np
import pytest
import trimesh
from trimesh.collision import CollisionManager

from sugar_envs.scenes import grasps
from sugar_envs.scenes.grasps import (
    DEFAULT_CLEARANCE,
    GraspSamplerConfig,
    GraspSet,
    collision_free_in_scene,
    grasp_library,
    gripper_outline,
    hand_boxes,
    hand_lowest_z,
    label_points,
    library_path,
    sample_antipodal_grasps,
)

CONFIG = GraspSamplerConfig()
COUNT = 60


def box(extents, centre=(0, 0, 0)) -> trimesh.Trimesh:
    return trimesh.creation.box(extents=extents, transform=trimesh.transformations.translation_matrix(centre))


def crossed_bars() -> trimesh.Trimesh:
    """Two overlapping convex parts in one mesh (faces of each inside the other)."""
    return trimesh.util.concatenate([box([0.04, 0.04, 0.08]), box([0.09, 0.02, 0.02])])


def stacked_halves() -> trimesh.Trimesh:
    """Two touching convex parts sharing a face: together the 4 x 5 x 6 cm box."""
    return trimesh.util.concatenate([box([0.04, 0.05, 0.03], (0, 0, -0.015)), box([0.04, 0.05, 0.03], (0, 0, 0.015))])


def open_box() -> trimesh.Trimesh:
    mesh = box([0.04, 0.05, 0.06])
    mesh.update_faces(mesh.face_normals[:, 2] < 0.5)  # no lid: not watertight
    assert not mesh.is_watertight
    return mesh


MESHES = {
    "box": lambda: box([0.04, 0.05, 0.06]),
    "cylinder": lambda: trimesh.creation.cylinder(radius=0.025, height=0.08, sections=24),
    "crossed_bars": crossed_bars,
    "stacked_halves": stacked_halves,
    "open_box": open_box,
}


def nearest_faces(mesh: trimesh.Trimesh, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Distance of each point to the nearest triangle, and that triangle (brute force: no spatial index needed)."""
    points = np.asarray(points, dtype=np.float64)
    triangles = np.repeat(mesh.triangles[None], len(points), axis=0).reshape(-1, 3, 3)
    repeated = np.repeat(points, len(mesh.faces), axis=0)
    nearest = trimesh.triangles.closest_point(triangles, repeated)
    distance = np.linalg.norm(nearest - repeated, axis=1).reshape(len(points), -1)
    return distance.min(axis=1), distance.argmin(axis=1)


def surface_distance(mesh: trimesh.Trimesh, points: np.ndarray) -> np.ndarray:
    return nearest_faces(mesh, points)[0]


def hand_collides(manager: CollisionManager, pose: np.ndarray, width: float) -> bool:
    return any(manager.in_collision_single(trimesh.creation.box(extents=extents), transform=pose @ local)
               for extents, local in hand_boxes(width))


def hand_corners(pose: np.ndarray, width: float) -> np.ndarray:
    corners = [trimesh.creation.box(extents=extents, transform=pose @ local).vertices
               for extents, local in hand_boxes(width)]
    return np.concatenate(corners)


def each_hand(found: GraspSet):
    return zip(found.poses.astype(np.float64), found.widths.astype(float), strict=True)


def hands_touching(manager: CollisionManager, found: GraspSet) -> np.ndarray:
    return np.array([hand_collides(manager, pose, width) for pose, width in each_hand(found)], dtype=bool)


def corner_range(found: GraspSet, axis: int) -> tuple[np.ndarray, np.ndarray]:
    """Lowest and highest coordinate along ``axis`` of each grasp's hand boxes."""
    corners = np.array([hand_corners(pose, width)[:, axis] for pose, width in each_hand(found)])
    return corners.min(axis=1), corners.max(axis=1)


@pytest.fixture(scope="module", params=sorted(MESHES))
def sampled(request):
    mesh = MESHES[request.param]()
    return request.param, mesh, sample_antipodal_grasps(mesh, COUNT, np.random.default_rng(0))


def test_config_checks_name_the_field():
    for field, value in [("friction", 0.0), ("max_width", 0.079), ("max_width", -0.01), ("rolls", 0),
                         ("depths", ()), ("depths", (0.05,)), ("surface_samples", 0), ("max_rounds", 0),
                         ("clearance", -0.001)]:
        with pytest.raises(ValueError, match=field):
            GraspSamplerConfig(**{field: value})
    assert GraspSamplerConfig(depths=[0.0, 0.005]).depths == (0.0, 0.005)


def test_sampled_grasps_touch_the_surface_at_two_antipodal_contacts(sampled):
    name, mesh, found = sampled
    assert len(found) == COUNT, name
    assert found.poses.dtype == found.widths.dtype == found.contacts.dtype == np.float32
    contacts = found.contacts.astype(np.float64)
    # (a) both contacts on the surface
    assert surface_distance(mesh, contacts.reshape(-1, 3)).max() < 1e-3
    # (b) width below the limit, equal to the contact distance
    line = contacts[:, 1] - contacts[:, 0]
    assert (found.widths < CONFIG.max_width).all()
    np.testing.assert_allclose(np.linalg.norm(line, axis=1), found.widths, atol=1e-5)
    # the contact line within both friction cones (single-part meshes: one face normal per contact)
    if name in ("box", "cylinder", "open_box"):
        normals = mesh.face_normals[nearest_faces(mesh, contacts.reshape(-1, 3))[1]].reshape(-1, 2, 3)
        unit = line / np.linalg.norm(line, axis=1, keepdims=True)
        cos_cone = np.cos(np.arctan(CONFIG.friction))
        assert (np.einsum("gi,gi->g", unit, -normals[:, 0]) >= cos_cone - 1e-6).all()
        assert (np.einsum("gi,gi->g", unit, normals[:, 1]) >= cos_cone - 1e-6).all()
    # (c) closing axis along the contact line; TCP over the contacts' midpoint, pushed one of the depths along z
    poses = found.poses.astype(np.float64)
    closing, approach, tcp = poses[:, :3, 1], poses[:, :3, 2], poses[:, :3, 3]
    np.testing.assert_allclose(np.einsum("gi,gi->g", closing, line / found.widths[:, None]), 1, atol=1e-5)
    offset = tcp - contacts.mean(axis=1)
    np.testing.assert_allclose(np.einsum("gi,gi->g", offset, closing), 0, atol=1e-5)
    depth = np.einsum("gi,gi->g", offset, approach)
    assert np.abs(depth[:, None] - np.asarray(CONFIG.depths)[None]).min(axis=1).max() < 1e-5
    np.testing.assert_allclose(np.linalg.norm(offset - depth[:, None] * approach, axis=1), 0, atol=1e-5)
    # (d) right-handed orthonormal rotations, x = y cross z
    rotations = poses[:, :3, :3]
    np.testing.assert_allclose(rotations.transpose(0, 2, 1) @ rotations, np.broadcast_to(np.eye(3), rotations.shape),
                               atol=1e-5)
    np.testing.assert_allclose(np.linalg.det(rotations), 1, atol=1e-5)
    np.testing.assert_allclose(np.cross(closing, approach), poses[:, :3, 0], atol=1e-5)
    np.testing.assert_allclose(poses[:, 3], np.broadcast_to([0, 0, 0, 1], (len(found), 4)))


def test_no_sampled_hand_touches_its_object(sampled):
    name, mesh, found = sampled
    manager = CollisionManager()
    manager.add_object("object", mesh)  # the whole mesh, as sampled: not split into parts
    assert np.flatnonzero(hands_touching(manager, found)).tolist() == [], name


def test_contacts_of_several_parts_lie_on_their_union_outer_surface(monkeypatch):
    # the contacts alone, without the hand test (which would also reject a finger buried in the other part)
    monkeypatch.setattr(grasps._Obstacles, "collides", lambda self, pose, width, clearance: False)
    monkeypatch.setattr(grasps._Obstacles, "surely_collide", lambda self, poses, widths, clearance:
                        np.zeros(len(poses), dtype=bool))
    mesh = crossed_bars()
    parts = [box([0.04, 0.04, 0.08]), box([0.09, 0.02, 0.02])]
    found = sample_antipodal_grasps(mesh, COUNT, np.random.default_rng(1))
    closing = found.poses[:, :3, 1].astype(np.float64)
    contacts = found.contacts.astype(np.float64)
    outside = np.concatenate([contacts[:, 0] - 1e-3 * closing, contacts[:, 1] + 1e-3 * closing])  # beyond pads
    inside = np.concatenate([contacts[:, 0] + 1e-3 * closing, contacts[:, 1] - 1e-3 * closing])
    assert not np.any([part.contains(outside) for part in parts])
    assert np.any([part.contains(inside) for part in parts], axis=0).all()
    # the shared face of two touching halves is inside the union: no contact on it
    halves = sample_antipodal_grasps(stacked_halves(), COUNT, np.random.default_rng(1))
    assert surface_distance(box([0.04, 0.05, 0.06]), halves.contacts.reshape(-1, 3)).max() < 1e-6


def test_a_pybullet_blob_of_convex_parts_gets_grasps_on_its_surface():
    spec = importlib.util.find_spec("pybullet_data")
    if spec is None or not spec.submodule_search_locations:
        pytest.skip("pybullet_data is not installed")
    path = Path(next(iter(spec.submodule_search_locations))) / "random_urdfs" / "000" / "000.obj"
    mesh = trimesh.load(path, force="mesh", process=False)  # as the catalogue loads it: repeated vertices
    mesh.apply_scale(0.06 / mesh.extents.max())
    found = sample_antipodal_grasps(mesh, 40, np.random.default_rng(0))
    assert len(found) == 40
    assert surface_distance(mesh, found.contacts.reshape(-1, 3)).max() < 1e-3
    manager = CollisionManager()
    manager.add_object("blob", mesh)
    assert not hands_touching(manager, found).any()


def test_too_wide_an_object_has_no_grasps_and_returns():
    start = time.perf_counter()
    found = sample_antipodal_grasps(box([0.2, 0.2, 0.2]), 50, np.random.default_rng(0))
    assert len(found) == 0 and found.poses.shape == (0, 4, 4) and found.contacts.shape == (0, 2, 3)
    assert time.perf_counter() - start < 10
    assert len(sample_antipodal_grasps(box([0.04, 0.05, 0.06]), 0, np.random.default_rng(0))) == 0


def test_fewer_rounds_return_what_they_found():
    config = GraspSamplerConfig(surface_samples=4, max_rounds=1, rolls=1, depths=(0.0,))
    found = sample_antipodal_grasps(box([0.04, 0.05, 0.06]), 1000, np.random.default_rng(0), config)
    assert 0 < len(found) <= 4


def test_same_seed_same_grasps_other_seed_other_grasps():
    mesh = trimesh.creation.cylinder(radius=0.025, height=0.08, sections=24)
    first = sample_antipodal_grasps(mesh, 20, np.random.default_rng(7))
    again = sample_antipodal_grasps(mesh, 20, np.random.default_rng(7))
    other = sample_antipodal_grasps(mesh, 20, np.random.default_rng(8))
    for field in ("poses", "widths", "contacts"):
        np.testing.assert_array_equal(getattr(first, field), getattr(again, field))
    assert not np.allclose(first.poses, other.poses)


def test_hand_boxes_put_the_fingers_outside_the_contacts_and_the_palm_behind():
    width = 0.04
    (left, left_pose), (right, right_pose), (palm, palm_pose) = hand_boxes(width)
    assert left_pose[1, 3] + left[1] / 2 == pytest.approx(-(width / 2 + DEFAULT_CLEARANCE))  # inner faces
    assert right_pose[1, 3] - right[1] / 2 == pytest.approx(width / 2 + DEFAULT_CLEARANCE)
    assert palm_pose[2, 3] + palm[2] / 2 == pytest.approx(left_pose[2, 3] - left[2] / 2)  # fingers start at palm
    assert left_pose[2, 3] + left[2] / 2 > 0  # fingertips beyond the TCP
    assert palm[1] > 2 * (width / 2 + DEFAULT_CLEARANCE + left[1])  # the palm spans both fingers
    pose = trimesh.transformations.rotation_matrix(0.3, [1, 2, 3])
    pose[:3, 3] = [0.1, -0.2, 0.3]
    outline = gripper_outline(pose, width)
    assert outline.shape == (7, 3)
    local = (outline - pose[:3, 3]) @ pose[:3, :3]
    np.testing.assert_allclose(local[[0, -1], 1], [-(width / 2 + DEFAULT_CLEARANCE), width / 2 + DEFAULT_CLEARANCE])
    np.testing.assert_allclose(local[:, 0], 0, atol=1e-12)


def test_lowest_hand_point_is_the_lowest_box_corner():
    """Against the corners of ``hand_boxes`` (trimesh boxes placed by the grasp pose), grasp by grasp."""
    rng = np.random.default_rng(3)
    poses = np.stack([trimesh.transformations.random_rotation_matrix(rng.random(3)) for _ in range(5)])
    poses[:, :3, 3] = rng.uniform(-0.1, 0.1, size=(5, 3))
    widths = rng.uniform(0.0, 0.07, size=5)
    lowest = hand_lowest_z(poses, widths)
    assert lowest.shape == (5,)
    for pose, width, value in zip(poses, widths, lowest, strict=True):
        corners = np.concatenate([trimesh.creation.box(extents=extents, transform=pose @ placed).vertices
                                  for extents, placed in hand_boxes(float(width))])
        assert value == pytest.approx(corners[:, 2].min(), abs=1e-12)
    down = np.eye(4)  # approach +z: the palm is below the TCP, at PALM_Z's back
    assert hand_lowest_z(down, [0.04], 0.0)[0] == pytest.approx(grasps.PALM_Z[0])


def test_grasp_set_transforms_subsets_and_concatenates():
    found = sample_antipodal_grasps(box([0.04, 0.05, 0.06]), 10, np.random.default_rng(0))
    transform = trimesh.transformations.rotation_matrix(1.1, [0, 1, 1])
    transform[:3, 3] = [0.3, 0.1, -0.2]
    moved = found.transformed(transform)
    # the contacts seen from the TCP do not change
    before = np.einsum("gji,gkj->gki", found.poses[:, :3, :3], found.contacts - found.poses[:, None, :3, 3])
    after = np.einsum("gji,gkj->gki", moved.poses[:, :3, :3], moved.contacts - moved.poses[:, None, :3, 3])
    np.testing.assert_allclose(before, after, atol=1e-5)
    np.testing.assert_array_equal(moved.widths, found.widths)
    np.testing.assert_allclose(moved.transformed(np.linalg.inv(transform)).poses, found.poses, atol=1e-5)
    with pytest.raises(ValueError, match="rigid"):
        found.transformed(np.diag([2.0, 2.0, 2.0, 1.0]))
    mask = np.arange(10) % 3 == 0
    assert len(found.subset(mask)) == 4 and len(found.subset([1, 2])) == 2
    np.testing.assert_array_equal(found.subset([2]).poses[0], found.poses[2])
    with pytest.raises(ValueError, match="mask"):
        found.subset(mask[:5])
    assert len(GraspSet.concatenate([found, GraspSet.empty(), found.subset(mask)])) == 14
    assert len(GraspSet.empty()) == 0


def resting(mesh: trimesh.Trimesh, x: float = 0.0, y: float = 0.0, yaw: float = 0.0) -> np.ndarray:
    """Pose putting ``mesh`` on the table (z = 0) at (x, y), turned by ``yaw``."""
    pose = trimesh.transformations.rotation_matrix(yaw, [0, 0, 1])
    pose[:3, 3] = [x, y, -mesh.bounds[0, 2]]
    return pose


def test_scene_filter_drops_grasps_into_an_obstacle_or_the_table_and_keeps_the_others():
    mesh = box([0.04, 0.05, 0.06])
    world = resting(mesh)
    found = sample_antipodal_grasps(mesh, 150, np.random.default_rng(3)).transformed(world)
    obstacle = box([0.03, 0.12, 0.08], (0.055, 0.0, 0.04))  # 1.5 cm beside the object's +x face
    scene = [mesh.copy().apply_transform(world), obstacle]
    free = collision_free_in_scene(found, scene)

    obstacle_only = CollisionManager()
    obstacle_only.add_object("obstacle", obstacle)
    into_obstacle = hands_touching(obstacle_only, found)
    into_table = corner_range(found, 2)[0] <= 0.002
    assert into_obstacle.sum() > 5 and into_table.sum() > 5 and (~into_obstacle & ~into_table).sum() > 5
    np.testing.assert_array_equal(free, ~into_obstacle & ~into_table)
    # the grasps whose hand stays on the far (-x) side and above the table are all kept
    far_side = corner_range(found, 0)[1] < 0.03
    assert free[far_side & ~into_table].all() and (far_side & ~into_table).any()
    # a top-down grasp across the object's y faces is kept; the same grasp from below goes into the table
    top_down = np.eye(4)
    top_down[:3, :3] = [[-1, 0, 0], [0, 1, 0], [0, 0, -1]]  # approach -z, closing along y
    top_down[:3, 3] = [0.0, 0.0, 0.055]
    from_below = top_down.copy()
    from_below[:3, :3] = np.eye(3)
    from_below[:3, 3] = [0.0, 0.0, 0.005]
    contacts = [[[0, -0.025, 0.055], [0, 0.025, 0.055]], [[0, -0.025, 0.005], [0, 0.025, 0.005]]]
    built = GraspSet(np.stack([top_down, from_below]), [0.05, 0.05], contacts)
    np.testing.assert_array_equal(collision_free_in_scene(built, scene), [True, False])
    np.testing.assert_array_equal(collision_free_in_scene(built, scene, table_z=-1.0), [True, True])
    assert collision_free_in_scene(GraspSet.empty(), scene).shape == (0,)


def test_isolated_objects_keep_their_grasps_that_clear_the_table():
    for name in ("cylinder", "crossed_bars"):
        mesh = MESHES[name]()
        world = resting(mesh, 0.2, -0.1, yaw=0.7)
        found = sample_antipodal_grasps(mesh, COUNT, np.random.default_rng(0)).transformed(world)
        free = collision_free_in_scene(found, [mesh.copy().apply_transform(world)])
        np.testing.assert_array_equal(free, corner_range(found, 2)[0] > 0.002, err_msg=name)


def test_points_get_the_nearest_grasp_of_their_own_object():
    meshes = [box([0.04, 0.05, 0.06]), trimesh.creation.cylinder(radius=0.02, height=0.06, sections=24)]
    poses = [resting(meshes[0]), resting(meshes[1], x=0.045)]  # 5 mm apart: each near the other's grasps
    world = [mesh.copy().apply_transform(pose) for mesh, pose in zip(meshes, poses, strict=True)]
    by_instance = {}
    for instance, (mesh, pose) in enumerate(zip(meshes, poses, strict=True), start=1):
        found = sample_antipodal_grasps(mesh, 80, np.random.default_rng(instance)).transformed(pose)
        by_instance[instance] = found.subset(collision_free_in_scene(found, world))
    by_instance[3] = GraspSet.empty()  # an object without grasps
    assert len(by_instance[1]) and len(by_instance[2])

    rng = np.random.default_rng(0)
    object_points = [trimesh.sample.sample_surface(mesh, 300, seed=rng)[0] for mesh in world]
    table = np.column_stack([rng.uniform(-0.1, 0.1, (50, 2)), np.zeros(50)])
    far = np.array([[0.5, 0.5, 0.5]])
    stray = np.array([[0.3, 0.0, 0.0]])  # instance 3's point
    xyz = np.concatenate(object_points + [table, far, stray])
    instance_id = np.concatenate([np.full(300, 1), np.full(300, 2), np.zeros(50), [1], [3]])
    valid, index, concatenated = label_points(xyz, instance_id, by_instance, max_distance=0.03)

    assert valid.shape == index.shape == (len(xyz),) and index.dtype == np.int32
    assert concatenated.shape == (len(by_instance[1]) + len(by_instance[2]), 4, 4)
    assert concatenated.dtype == np.float32
    assert not valid[600:].any() and (index[600:] == -1).all()  # table, far point, instance without grasps
    assert (index[~valid] == -1).all()
    offsets = {1: 0, 2: len(by_instance[1])}
    for instance in (1, 2):
        rows = np.flatnonzero(instance_id == instance)[:300]
        assert valid[rows].mean() > 0.5
        own = by_instance[instance]
        distance = np.linalg.norm(xyz[rows, None, None] - own.contacts[None].astype(np.float64), axis=3).min(axis=2)
        nearest = distance.min(axis=1)
        np.testing.assert_array_equal(valid[rows], nearest <= 0.03)
        labelled = rows[valid[rows]]
        local = index[labelled] - offsets[instance]
        assert ((local >= 0) & (local < len(own))).all()  # a grasp of its own instance
        np.testing.assert_allclose(distance[valid[rows]][np.arange(len(labelled)), local], nearest[valid[rows]],
                                   atol=1e-6)
        np.testing.assert_array_equal(concatenated[index[labelled]], own.poses[local])


def test_library_is_cached_keyed_by_mesh_and_config_and_recomputed_when_corrupt(tmp_path, monkeypatch):
    mesh = box([0.04, 0.05, 0.06])
    first = grasp_library("primitive/box/red", mesh, 30, seed=5, cache=tmp_path)
    path = library_path("primitive/box/red", mesh, 30, 5, cache=tmp_path)
    assert path.exists() and path.parent == tmp_path and path.name.startswith("primitive_box_red-")
    assert sorted(p.name for p in tmp_path.iterdir()) == [path.name]  # no temporary file left behind

    real_sampler = grasps.sample_antipodal_grasps

    def refuse(*args, **kwargs):
        raise AssertionError("sampled again instead of reading the cache")

    monkeypatch.setattr(grasps, "sample_antipodal_grasps", refuse)
    again = grasp_library("primitive/box/red", mesh, 30, seed=5, cache=tmp_path)
    for field in ("poses", "widths", "contacts"):
        np.testing.assert_array_equal(getattr(first, field), getattr(again, field))

    other_config = GraspSamplerConfig(rolls=4)
    assert library_path("primitive/box/red", mesh, 30, 5, other_config, tmp_path) != path
    assert library_path("primitive/box/red", box([0.04, 0.05, 0.061]), 30, 5, cache=tmp_path) != path
    assert library_path("primitive/box/red", mesh, 30, 6, cache=tmp_path) != path
    with pytest.raises(AssertionError, match="sampled again"):
        grasp_library("primitive/box/red", mesh, 30, seed=5, config=other_config, cache=tmp_path)

    monkeypatch.setattr(grasps, "sample_antipodal_grasps", real_sampler)
    path.write_bytes(b"not a zip file")
    with pytest.warns(UserWarning, match="unreadable"):
        recomputed = grasp_library("primitive/box/red", mesh, 30, seed=5, cache=tmp_path)
    np.testing.assert_array_equal(recomputed.poses, first.poses)
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # the rewritten file reads without a warning
        np.testing.assert_array_equal(grasp_library("primitive/box/red", mesh, 30, 5, cache=tmp_path).poses,
                                      first.poses)


def test_default_cache_is_under_the_package_cache(monkeypatch, tmp_path):
    monkeypatch.setenv("SUGAR_CACHE", str(tmp_path))
    assert library_path("x", box([0.04, 0.05, 0.06]), 1, 0).parent == tmp_path / "grasps"


def test_module_loads_no_simulator():
    import subprocess
    import sys

    code = ("import sys, sugar_envs.scenes.grasps\n"
            "print(sorted(m for m in sys.modules if m.split('.')[0] in ('sapien', 'mani_skill', 'mplib')))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == "[]"


def test_pretest_handles_candidates_that_all_surely_collide():
    from sugar_envs.scenes.grasps import _Obstacles

    cube = trimesh.creation.box(extents=[0.01] * 3)
    cube.apply_translation([0, 0, -0.08])  # inside the palm of a hand at the identity pose
    poses = np.tile(np.eye(4), (3, 1, 1))
    collide = _Obstacles([cube]).surely_collide(poses, np.full(3, 0.04), 0.002)
    assert collide.tolist() == [True, True, True]
