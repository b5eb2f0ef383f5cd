"""Simulated close-and-lift verification of sampled grasps (``sugar_envs.scenes.grasp_check``): sampled antipodal
grasps of primitives lift, the same grasps moved off the object lift nothing, and ``verify_library`` counts
consistently and deterministically. PhysX only (no rendering); about 40 simulated grasps in all."""

import numpy as np
import pytest

from sugar_envs.scenes.catalogue import collision_mesh, extents, load_catalogue
from sugar_envs.scenes.grasp_check import LiftCheckConfig, lift_test, lift_trial, verify_library
from sugar_envs.scenes.grasps import GraspSet, collision_free_in_scene, hand_lowest_z, sample_antipodal_grasps

pytestmark = pytest.mark.sim

CUBE, CYLINDER = "primitive/cube/red/medium", "primitive/cylinder/blue/medium"
GRASPS_PER_OBJECT = 10


@pytest.fixture(scope="module")
def objects():
    catalogue = load_catalogue("primitives").by_key()
    return {key: catalogue[key] for key in (CUBE, CYLINDER)}


@pytest.fixture(scope="module")
def grasps(objects):
    return {key: sample_antipodal_grasps(collision_mesh(obj), GRASPS_PER_OBJECT, np.random.default_rng(0))
            for key, obj in objects.items()}


@pytest.fixture(scope="module")
def lifted(objects, grasps):
    return {key: lift_test(objects[key], grasps[key]) for key in objects}


def moved(grasps: GraspSet, offset_in_tcp) -> GraspSet:
    """The same grasps with each TCP moved by ``offset_in_tcp`` (its own frame's axes)."""
    poses = grasps.poses.astype(np.float64)
    poses[:, :3, 3] += poses[:, :3, :3] @ np.asarray(offset_in_tcp, dtype=np.float64)
    return GraspSet(poses, grasps.widths, grasps.contacts)


@pytest.mark.parametrize("key", [CUBE, CYLINDER])
def test_sampled_grasps_mostly_lift(key, grasps, lifted):
    assert len(grasps[key]) == GRASPS_PER_OBJECT
    assert lifted[key].dtype == bool and lifted[key].shape == (GRASPS_PER_OBJECT,)
    assert lifted[key].mean() >= 0.7, lifted[key]


def test_a_lifted_grasp_holds_the_object_between_the_pads(objects, grasps):
    """The TCP transform is right: the pads stop where the grasp's contacts are and the object rises with the
    hand (a wrong offset along the approach or a swapped closing axis would close on air or on another width)."""
    obj, grasp = objects[CUBE], grasps[CUBE]
    outcome = lift_trial(obj, grasp.poses[0], float(grasp.widths[0]))
    assert outcome.lifted
    assert outcome.closed_opening == pytest.approx(float(grasp.widths[0]), abs=2e-3)
    assert outcome.hand_rise == pytest.approx(LiftCheckConfig().lift_height, abs=5e-3)
    assert outcome.object_rise == pytest.approx(outcome.hand_rise, abs=5e-3)
    assert outcome.fingers_squeezing == 2


@pytest.mark.parametrize("key", [CUBE, CYLINDER])
def test_grasps_pulled_back_close_on_air(key, objects, grasps):
    """6 cm back along the approach the pads close in front of the object: it falls once gravity acts."""
    result = lift_test(objects[key], moved(grasps[key], [0.0, 0.0, -0.06]))
    assert result.sum() <= 1, result


@pytest.mark.parametrize("key", [CUBE, CYLINDER])
def test_grasps_moved_sideways_off_the_object_fail(key, objects, grasps):
    """Moved along the TCP's x (across both the closing axis and the approach), away from the object's centre,
    past its reach: the fingers close beside it."""
    selected = grasps[key].subset(np.arange(5))
    reach = float(np.linalg.norm(extents(objects[key]))) / 2 + 0.03
    poses = selected.poses.astype(np.float64)
    away = np.where(np.einsum("gi,gi->g", poses[:, :3, 0], poses[:, :3, 3]) < 0, -1.0, 1.0)
    poses[:, :3, 3] += reach * away[:, None] * poses[:, :3, 0]
    result = lift_test(objects[key], GraspSet(poses, selected.widths, selected.contacts))
    assert not result.any(), result


def resting_on_table(obj, yaw: float, xy=(0.05, -0.1)) -> np.ndarray:
    """A world pose with ``obj``'s lowest point on the table top (z = 0), turned by ``yaw`` about z."""
    pose = np.eye(4)
    pose[:2, :2] = [[np.cos(yaw), -np.sin(yaw)], [np.sin(yaw), np.cos(yaw)]]
    pose[:3, 3] = (*xy, -collision_mesh(obj).bounds[0][2])
    return pose


def test_on_the_table_a_clear_grasp_lifts_air_lifts_nothing_and_one_into_the_table_is_not_tried(objects, grasps):
    """The table variant runs in the world frame: a library grasp clear of the table lifts the cube off it; the
    same grasp 5 cm above the cube closes on air and the table holds the cube where it lay (floating, it would
    fall); a grasp from below reaches into the table and is failed without simulating."""
    obj, library = objects[CUBE], grasps[CUBE]
    resting = resting_on_table(obj, yaw=0.4)
    world = library.transformed(resting)
    clear = np.flatnonzero(collision_free_in_scene(world, [], table_z=0.0))
    lowest = hand_lowest_z(world.poses, world.widths)
    assert len(clear) and (lowest <= 0).any()
    grasp = world.poses[clear[0]].astype(np.float64)
    outcome = lift_trial(obj, grasp, float(world.widths[clear[0]]), resting_pose=resting)
    assert outcome.clear_of_table and outcome.lifted
    assert outcome.object_rise == pytest.approx(outcome.hand_rise, abs=5e-3)
    above = grasp.copy()
    above[2, 3] += 0.05
    on_air = lift_trial(obj, above, float(world.widths[clear[0]]), resting_pose=resting)
    assert on_air.clear_of_table and not on_air.lifted
    assert abs(on_air.object_rise) < 2e-3 and on_air.final_opening < 1e-3
    into = int(np.argmin(lowest))
    failed = lift_trial(obj, world.poses[into].astype(np.float64), float(world.widths[into]), resting_pose=resting)
    assert not failed.clear_of_table and not failed.lifted


def test_verify_library_counts_and_is_deterministic(objects, grasps, lifted):
    obj, library = objects[CUBE], grasps[CUBE]
    first = verify_library(obj, library, count=4, seed=3)
    assert first == verify_library(obj, library, count=4, seed=3)
    assert first["tested"] == 4 and 0 <= first["lifted"] <= 4
    assert first["rate"] == pytest.approx(first["lifted"] / 4)
    # asking for more than the library tests each grasp once, each in a fresh scene: the same as lift_test
    everything = verify_library(obj, library, count=len(library) + 5, seed=0)
    assert everything["tested"] == len(library)
    assert everything["lifted"] == int(lifted[CUBE].sum())


def test_verify_library_without_grasps(objects):
    obj = objects[CUBE]
    assert verify_library(obj, GraspSet.empty(), count=5, seed=0) == {"tested": 0, "lifted": 0, "rate": None}
    assert verify_library(obj, GraspSet.empty(), count=0, seed=0)["rate"] is None
    assert lift_test(obj, GraspSet.empty()).shape == (0,)
    with pytest.raises(ValueError, match="count"):
        verify_library(obj, GraspSet.empty(), count=-1, seed=0)


@pytest.mark.parametrize("field, value", [
    ("lift_height", 0.0), ("timestep", -0.01), ("close_steps", 0), ("hold_steps", -1), ("lift_steps", 2.5),
    ("solver_iterations", 0), ("finger_force", 0.0), ("object_density", -1.0), ("min_lift_fraction", 1.5),
    ("open_margin", 0.05), ("object_friction", -0.1),
])
def test_config_rejects_bad_values(field, value):
    with pytest.raises(ValueError, match=field):
        LiftCheckConfig(**{field: value})


def test_config_rejects_a_close_too_short_to_reach_the_object():
    with pytest.raises(ValueError, match="close_steps"):
        LiftCheckConfig(close_steps=2)
