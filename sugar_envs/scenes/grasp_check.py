"""Grasp verification by simulation: close a free-floating Panda hand on the object, lift it, see whether it holds.

The antipodal sampler (``grasps.py``) checks geometry only (friction cones, a box model of the hand). Like ACRONYM,
a sample of each object's library is verified here in physics: ``lift_test`` runs one close-and-lift per grasp and
``verify_library`` reports the verified rate of a seeded random sample.

Per grasp, a fresh PhysX-only SAPIEN scene (no renderer; fresh so a grasp's result never depends on the ones
before it) holds the object at the identity pose (grasps are in the object frame) and the Panda hand with its TCP
at the grasp pose. Physics choices:

- **Gravity** acts on the object only once the fingers have closed (as in ACRONYM): nothing supports the object
  before, and an object falling during the close would fail every grasp. The hand never feels gravity: its six
  base joints hold it where their drives say (a free-floating hand, not an arm).
- **Hand**: ManiSkill's ``panda_v2_gripper.urdf`` loaded with SAPIEN's URDF loader (visuals dropped): the Franka
  hand's collision mesh and the URDF's finger boxes (pads, diagonal parts, screw mounts), the fingers coupled by
  the URDF's mimic joint as the real hand's are. Its root is fixed at the hand's starting pose with the six base
  joints (x, y, z slides then x, y, z hinges, axes of the root frame) at zero, so a lift of ``h`` along world +z is
  the slide target ``R_hand^T (0, 0, h)`` and no Euler angles are needed. The parsed URDF is kept per process and
  rebuilt in every scene (0.6 ms instead of 6 ms to parse).
- **Closing**: the finger drives are velocity drives (target speed ``close_speed``, force capped at
  ``finger_force`` per finger): the fingers move at that speed until they touch and then squeeze with that force,
  like the real hand's force-controlled grasp. The object and the hand get ``solver_iterations`` PhysX position
  iterations (40, not PhysX's 10): with 10 the squeezed fingers sink up to 2 mm into light, thin objects and
  squeeze them out, failing good grasps; at 1/120 s steps with 40 iterations the rates match 1/960 s steps.
- **Success**: after lift and hold, the object rose at least ``min_lift_fraction`` of the height the hand rose
  (and the hand rose at least that fraction of ``lift_height``), and both fingers still squeeze it: each touches
  it with a contact normal within 60 degrees of the closing axis (an object riding on closed fingertips, as when
  a grasp from below closes on air, touches them along the approach and does not count).

URDF frames vs. the grasp convention (numbers from ``panda_v2_gripper.urdf``): ``panda_hand_tcp`` is
``panda_hand`` translated by +0.1034 m along its z with the same axes, so the TCP frame's axes are the hand's:
z points out of the palm between the fingers (the approach), the fingers slide along y (``panda_finger_joint1``:
left finger along +y, ``panda_finger_joint2``: right finger along -y, each 0..0.04 m, origins at hand z 0.0584),
x = y x z. Each rubber pad's inner face lies at finger y = 0 (box centre 7.58e-3, thickness 15.2e-3), so the pads
are ``q1 + q2`` apart and the right finger is the grasp's -y finger; the pads span hand z 0.0944..0.1129 (TCP z
-0.0090..+0.0095). Hence hand pose = grasp pose @ translation(0, 0, -0.1034). Below the pads the real fingers
recede (the URDF's diagonal parts), unlike the sampler's flat finger boxes: contacts deeper than TCP z -0.009
(``GraspSamplerConfig.depths`` 0.01 and 0.02) are not on the pads, and such grasps fail more often here (measured
on thirteen pybullet objects, 20 library grasps each: depth 0 lifted 152/153, 0.01 65/65, 0.02 33/42).
"""

from __future__ import annotations

import importlib.util
import numbers
from dataclasses import dataclass
from functools import cache
from pathlib import Path

import numpy as np
import sapien  # the package's __init__ configured Vulkan before this (unused here anyway: PhysX only)

from sugar_envs.fusion import TABLE_TOP_Z
from sugar_envs.scenes.catalogue import CatalogueObject
from sugar_envs.scenes.grasps import PANDA_MAX_OPENING, GraspSet, hand_lowest_z
from sugar_envs.scenes.simulate import add_object_collision, configure_physics, table_builder

TCP_IN_HAND = 0.1034
"""z (m) of the TCP in the ``panda_hand`` link frame (``panda_hand_tcp_joint``); the axes are the same."""
BASE_JOINTS = ("root_x_axis_joint", "root_y_axis_joint", "root_z_axis_joint", "root_x_rot_joint",
               "root_y_rot_joint", "root_z_rot_joint")
"""The six joints between the URDF's fixed root and ``panda_hand``: slides along and hinges about the root axes."""
FINGER_JOINTS = ("panda_finger_joint1", "panda_finger_joint2")
"""Left (+y) and right (-y) finger slides, 0..0.04 m each."""
FINGER_LINKS = ("panda_leftfinger", "panda_rightfinger")
_CONTACT_SEPARATION = 1e-3  # m: a contact point closer than this counts as touching
_SQUEEZE_COSINE = 0.5  # a finger squeezes where its contact normal is within 60 degrees of the closing axis


def hand_urdf_path() -> Path:
    """ManiSkill's free-floating Panda hand (six base joints, two mimic-coupled fingers); found without importing
    ManiSkill (seconds: it imports torch)."""
    spec = importlib.util.find_spec("mani_skill")
    if spec is None or not spec.submodule_search_locations:
        raise RuntimeError("the lift test needs the Panda hand URDF of the 'mani_skill' package, not installed")
    package = Path(next(iter(spec.submodule_search_locations)))
    return package / "assets" / "robots" / "panda" / "panda_v2_gripper.urdf"


@dataclass(frozen=True)
class LiftCheckConfig:
    """How ``lift_test`` simulates a grasp's close, lift and hold, and what counts as a lift."""

    lift_height: float = 0.15
    """How far (m) the hand moves up (world +z) after closing."""
    timestep: float = 1 / 120
    """Physics step (s). With ``solver_iterations`` 40 it gives the lift rates of 1/960 s steps (within a grasp
    in twenty on thin pybullet objects) at a sixth of the cost."""
    solver_iterations: int = 40
    """PhysX position iterations of the object and the hand: with PhysX's default 10 a squeezing finger sinks up
    to 2 mm into a light object, and thin ones (dominoes, flat blobs) pop out."""
    close_steps: int = 30
    """Steps the fingers close for (gravity off for the object): ``close_speed * close_steps * timestep`` must
    cover ``open_margin`` so the fingers reach the object."""
    lift_steps: int = 45
    """Steps the hand takes to rise by ``lift_height`` along a smoothstep (defaults: 0.375 s, peak speed 0.6 m/s,
    peak acceleration 6.4 m/s^2: a brisk lift that also shakes out marginal grasps), gravity on."""
    hold_steps: int = 30
    """Steps the hand stays at the top before the check."""
    open_margin: float = 0.01
    """Each finger starts this much (m) farther out than its contact (``width / 2 + open_margin``, at most 0.04)."""
    close_speed: float = 0.1
    """Finger speed (m/s) while closing, until they touch (the Franka hand's is up to about 0.1)."""
    finger_force: float = 20.0
    """Most force (N) each finger's drive exerts: the squeeze once closed (the Franka hand: up to 70 N; at 40 N
    the fingers sink into light objects at the default step and iterations)."""
    finger_friction: float = 1.0
    """Static and dynamic friction of the fingers (PhysX combines a pair by the average)."""
    object_friction: float = 1.0
    """Static and dynamic friction of the object (replaces the catalogue's material in this test)."""
    object_density: float = 1000.0
    """Density (kg/m^3) of the object's collision shapes (solid: convex parts are filled)."""
    hand_stiffness: float = 1e5
    """Stiffness of the six base joints' drives (N/m for the slides; N m/rad for the hinges)."""
    hand_damping: float = 2e3
    """Damping of the six base joints' drives (N s/m; N m s/rad)."""
    min_lift_fraction: float = 0.8
    """Success: the object rose at least this fraction of the hand's rise (and the hand of ``lift_height``)."""

    def __post_init__(self):
        positive = ("lift_height", "timestep", "close_speed", "finger_force", "object_density", "hand_stiffness")
        for name in positive:
            if not getattr(self, name) > 0:
                raise ValueError(f"{name} must be > 0, got {getattr(self, name)}")
        for name, low in (("close_steps", 1), ("lift_steps", 1), ("hold_steps", 0), ("solver_iterations", 1)):
            value = getattr(self, name)
            if not (isinstance(value, numbers.Integral) and not isinstance(value, bool) and value >= low):
                raise ValueError(f"{name} must be an integer >= {low}, got {value!r}")
        if self.solver_iterations > 255:
            raise ValueError(f"solver_iterations must be at most 255 (PhysX), got {self.solver_iterations}")
        if not self.timestep <= 0.02:
            raise ValueError(f"timestep must be at most 0.02 s (contacts get unstable), got {self.timestep}")
        if not 0 <= self.open_margin <= PANDA_MAX_OPENING / 2:
            raise ValueError(f"open_margin must be in [0, {PANDA_MAX_OPENING / 2}] m, got {self.open_margin}")
        for name in ("finger_friction", "object_friction", "hand_damping"):
            if not getattr(self, name) >= 0:
                raise ValueError(f"{name} must be >= 0, got {getattr(self, name)}")
        if not 0 < self.min_lift_fraction <= 1:
            raise ValueError(f"min_lift_fraction must be in (0, 1], got {self.min_lift_fraction}")
        if self.close_speed * self.close_steps * self.timestep < self.open_margin:
            raise ValueError(f"close_steps: {self.close_steps} steps at {self.close_speed} m/s do not close the "
                             f"fingers by open_margin {self.open_margin} m")


@cache
def _hand_builder(finger_friction: float):
    """The parsed hand URDF, visuals dropped (a PhysX-only scene has no render system), finger material set; kept
    per process and rebuilt in each scene."""
    scene = sapien.Scene([sapien.physx.PhysxCpuSystem()])
    loader = scene.create_urdf_loader()
    loader.fix_root_link = True
    for link in FINGER_LINKS:
        loader.set_link_material(link, finger_friction, finger_friction, 0.0)
    builder = loader.load_file_as_articulation_builder(str(hand_urdf_path()))
    for link in builder.link_builders:
        link.visual_records.clear()
    return builder


def _object_body(scene: sapien.Scene, obj: CatalogueObject, config: LiftCheckConfig, pose: np.ndarray):
    builder = scene.create_actor_builder()
    add_object_collision(builder, obj)
    material = sapien.physx.PhysxMaterial(static_friction=config.object_friction,
                                          dynamic_friction=config.object_friction, restitution=0.0)
    for record in builder.collision_records:
        record.material = material
        record.density = config.object_density
    builder.initial_pose = sapien.Pose(np.asarray(pose, dtype=np.float32))
    entity = builder.build(name="object")
    return entity, entity.find_component_by_type(sapien.physx.PhysxRigidDynamicComponent)


def _build_hand(scene: sapien.Scene, tcp_pose: np.ndarray, width: float, config: LiftCheckConfig):
    builder = _hand_builder(float(config.finger_friction))
    builder.set_scene(scene)
    hand_pose = np.asarray(tcp_pose, dtype=np.float64) @ _translation(0.0, 0.0, -TCP_IN_HAND)
    builder.initial_pose = sapien.Pose(hand_pose.astype(np.float32))
    hand = builder.build()
    for link in hand.links:
        link.disable_gravity = True
    joints = {joint.name: joint for joint in hand.active_joints}
    for name in BASE_JOINTS:
        joints[name].set_drive_properties(config.hand_stiffness, config.hand_damping)
        joints[name].set_drive_target(0.0)
        joints[name].set_friction(0.0)
    opening = _finger_opening(width, config)
    for name in FINGER_JOINTS:
        # a velocity drive: close at close_speed while free, squeeze with finger_force once blocked
        joints[name].set_drive_properties(0.0, 10 * config.finger_force / config.close_speed, config.finger_force)
        joints[name].set_friction(0.0)
        joints[name].set_drive_target(0.0)
        joints[name].set_drive_velocity_target(0.0)
    qpos = np.zeros(hand.dof, dtype=np.float32)
    for index, joint in enumerate(hand.active_joints):
        if joint.name in FINGER_JOINTS:
            qpos[index] = opening
    hand.set_qpos(qpos)
    return hand, joints


def _finger_opening(width: float, config: LiftCheckConfig) -> float:
    """Each finger's starting slide (m): ``open_margin`` outside its contact, at most fully open."""
    return min(width / 2 + config.open_margin, PANDA_MAX_OPENING / 2)


def _translation(x: float, y: float, z: float) -> np.ndarray:
    transform = np.eye(4)
    transform[:3, 3] = (x, y, z)
    return transform


def _squeezing(scene: sapien.Scene, body, links, closing_axis: np.ndarray) -> set[str]:
    """Names of ``links`` touching ``body`` (a contact point closer than ``_CONTACT_SEPARATION``) with a contact
    normal within 60 degrees of the world ``closing_axis``. Bodies are told apart by their entities' names: the
    object's is "object", each link's entity has the link's name."""
    names = {link.entity.name for link in links}
    found = set()
    for contact in scene.get_contacts():
        pair = [component.entity.name for component in contact.bodies]
        if body.entity.name not in pair:
            continue
        other = pair[1] if pair[0] == body.entity.name else pair[0]
        if other in names and any(point.separation < _CONTACT_SEPARATION
                                  and abs(float(np.dot(point.normal, closing_axis))) >= _SQUEEZE_COSINE
                                  for point in contact.points):
            found.add(other)
    return found


@dataclass(frozen=True)
class LiftOutcome:
    """What one simulated close-lift-hold measured (``lift_trial``)."""

    closed_opening: float
    """Distance (m) between the finger pads when the close ended (0: they closed on nothing)."""
    final_opening: float
    """Distance (m) between the finger pads after the hold."""
    hand_rise: float
    """How far (m) the palm rose from the end of the close to the end of the hold."""
    object_rise: float
    """How far (m) the object's origin rose over the same time."""
    fingers_squeezing: int
    """Fingers (0, 1 or 2) squeezing the object after the hold: touching it with a contact normal within 60
    degrees of the closing axis."""
    lifted: bool
    """The success criterion (``min_lift_fraction``, both fingers squeezing)."""
    clear_of_table: bool = True
    """False where the open hand's boxes reach into the table (a trial on the table only): not simulated, the
    other fields are 0."""


def _opening(hand) -> float:
    qpos = hand.get_qpos()
    return float(sum(qpos[i] for i, joint in enumerate(hand.active_joints) if joint.name in FINGER_JOINTS))


def lift_trial(obj: CatalogueObject, tcp_pose: np.ndarray, width: float,
               config: LiftCheckConfig = LiftCheckConfig(), resting_pose: np.ndarray | None = None) -> LiftOutcome:
    """Simulate one grasp (4x4 TCP pose, contact distance ``width`` m) in a fresh scene.

    Without ``resting_pose`` the object floats at the identity pose, ``tcp_pose`` is in the object frame and
    gravity starts once the fingers have closed. With ``resting_pose`` (4x4, the object's world pose on the
    benchmark's table, as a scene sample stores it) the trial is in the world frame: the table's collision box
    (top at ``TABLE_TOP_Z``) holds the object up, gravity acts from the start, and a grasp whose open hand boxes
    reach below the table top fails unsimulated (``clear_of_table`` False), as a planner would never execute it."""
    on_table = resting_pose is not None
    opening = 2 * _finger_opening(width, config)
    if on_table and hand_lowest_z(tcp_pose, [opening], clearance=0.0)[0] <= TABLE_TOP_Z:
        return LiftOutcome(0.0, 0.0, 0.0, 0.0, 0, False, clear_of_table=False)
    configure_physics()  # the same PhysX settings whatever ran before in this process
    scene = sapien.Scene([sapien.physx.PhysxCpuSystem()])
    scene.set_timestep(config.timestep)
    if on_table:
        table_builder(scene, visual=False).build_static(name="table")
    _, body = _object_body(scene, obj, config, resting_pose if on_table else np.eye(4))
    body.disable_gravity = not on_table  # floating: until the fingers have closed
    hand, joints = _build_hand(scene, tcp_pose, width, config)
    body.set_solver_position_iterations(config.solver_iterations)
    hand.set_solver_position_iterations(config.solver_iterations)
    fingers = [link for link in hand.links if link.name in FINGER_LINKS]
    palm = next(link for link in hand.links if link.name == "panda_hand")
    for name in FINGER_JOINTS:
        joints[name].set_drive_velocity_target(-config.close_speed)
    for _ in range(config.close_steps):
        scene.step()
    closed_opening = _opening(hand)
    body.disable_gravity = False
    body.wake_up()
    start_object = float(body.entity_pose.p[2])
    start_hand = float(palm.entity_pose.p[2])
    # the slides are along the root (= starting hand) axes: world +z is R^T e_z = the third row of R in them
    up = np.asarray(tcp_pose, dtype=np.float64)[2, :3]
    slides = [joints[name] for name in BASE_JOINTS[:3]]
    for step in range(1, config.lift_steps + 1):
        s = step / config.lift_steps
        height = config.lift_height * s * s * (3 - 2 * s)  # smoothstep: no jerk at either end
        for slide, component in zip(slides, up, strict=True):
            slide.set_drive_target(float(height * component))
        scene.step()
    for _ in range(config.hold_steps):
        scene.step()
    hand_rise = float(palm.entity_pose.p[2]) - start_hand
    object_rise = float(body.entity_pose.p[2]) - start_object
    closing_axis = palm.entity_pose.to_transformation_matrix()[:3, 1]
    touching = len(_squeezing(scene, body, fingers, closing_axis))
    final_opening = _opening(hand)
    lifted = (hand_rise >= config.min_lift_fraction * config.lift_height
              and object_rise >= config.min_lift_fraction * hand_rise and touching == len(FINGER_LINKS))
    return LiftOutcome(closed_opening, final_opening, hand_rise, object_rise, touching, bool(lifted))


def lift_test(obj: CatalogueObject, grasps: GraspSet, config: LiftCheckConfig = LiftCheckConfig()) -> np.ndarray:
    """(G,) bool: whether each grasp (object frame) lifts ``obj`` in a simulated close-lift-hold, each in its own
    fresh scene (see the module docstring for the physics)."""
    results = np.zeros(len(grasps), dtype=bool)
    for index in range(len(grasps)):
        results[index] = lift_trial(obj, grasps.poses[index], float(grasps.widths[index]), config).lifted
    return results


def verify_library(obj: CatalogueObject, grasps: GraspSet, count: int, seed: int,
                   config: LiftCheckConfig = LiftCheckConfig()) -> dict:
    """Lift-test ``count`` grasps of ``obj``'s library drawn without replacement (all of them if fewer) with
    ``np.random.default_rng(seed)``: ``{"tested": n, "lifted": k, "rate": k / n}`` (rate None when n = 0)."""
    if count < 0:
        raise ValueError(f"count must be >= 0, got {count}")
    rng = np.random.default_rng(seed)
    chosen = np.sort(rng.choice(len(grasps), size=min(count, len(grasps)), replace=False))
    lifted = int(lift_test(obj, grasps.subset(chosen), config).sum()) if len(chosen) else 0
    tested = int(len(chosen))
    return {"tested": tested, "lifted": lifted, "rate": lifted / tested if tested else None}

