"""The SAPIEN half of a pre-training sample: drop the objects in a fresh physics scene, render them in a kept one.

Physics runs in a new PhysX-only scene per sample (0.4 ms to make), so a sample never depends on what its worker
simulated before: the corpus is the same whatever the worker count. Rendering runs in one scene per process that
is never stepped: a camera's first picture in a new scene costs about 1.2 s on lavapipe (measured), its next ones
milliseconds, so the cameras, the table and every object's visual are built once and posed per sample; unused
objects are parked far below the table. The table is the benchmark's (ManiSkill's table scene: the same visual
mesh and pose, top at z = 0). Invisible walls hold the objects while they settle (spheres and capsules roll off
otherwise); they are physics-only, so they never appear in a cloud. Cameras use the benchmark's ``minimal`` shader
and picture formats (positions in millimetres), as ManiSkill sets them for the tasks.
"""

from __future__ import annotations

from collections import OrderedDict
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from sugar_envs.vulkan import configure_vulkan_for_cpu

configure_vulkan_for_cpu()

import sapien  # noqa: E402  (after the Vulkan configuration)
from transforms3d.euler import euler2quat  # noqa: E402

from sugar_envs.assets import grip_material  # noqa: E402
from sugar_envs.render_lut import skip_brdf_lut  # noqa: E402
from sugar_envs.scenes.catalogue import CatalogueObject, extents, mesh_path  # noqa: E402
from sugar_envs.shapes import CYLINDER_UPRIGHT, add_disc, add_tube, cone_mesh_file, tube_mesh_file  # noqa: E402

UPRIGHT = sapien.Pose(q=list(CYLINDER_UPRIGHT))
"""SAPIEN's cylinders and capsules lie along x; this turns them upright."""

TABLE_HALF_SIZE = (2.418 / 2, 1.209 / 2, 0.9196429 / 2)
TABLE_POSE = sapien.Pose(p=[-0.12, 0, -0.9196429], q=euler2quat(0, 0, np.pi / 2))
TABLE_SCALE = 1.75
"""ManiSkill's ``TableSceneBuilder``: a box collision and the ``table.glb`` visual, top at z = 0."""
MAX_CAMERAS = 3
POOL_SIZE = 512
"""Most object visuals kept built in the render scene (least recently used ones are removed)."""
MAX_ENTITY_ID = 30_000
"""Entity ids must fit the signed 16-bit segmentation channel of the ``minimal`` shader's pictures."""
PARK_DEPTH = -50.0
"""z (m) where unused pooled visuals wait, far outside every camera's view."""
DROP_CENTRE_LOW, DROP_CENTRE_HIGH = np.array([-0.15, -0.2]), np.array([0.2, 0.2])
"""Range of a scene's centre on the table (world xy, m): the benchmark's workspace."""
WALL_HEIGHT = 0.5
WALL_THICKNESS = 0.05
DROP_GAP = 0.01
WALL_CLEARANCE = 0.005
"""Metres between a dropped object's bounding sphere and the walls at the start."""
"""Metres between the bounding spheres of objects stacked for the drop."""
TIMESTEP = 1 / 100
SETTLED_SPEED, SETTLED_SPIN = 0.005, 0.05
"""m/s and rad/s: every object slower than both counts as settled (checked every ``SETTLE_CHECK_EVERY`` steps)."""
SETTLE_CHECK_EVERY = 20


def table_mesh_file() -> Path:
    import mani_skill

    return Path(mani_skill.__file__).parent / "utils" / "scene_builder" / "table" / "assets" / "table.glb"


@dataclass
class Rendered:
    """Camera points of one settled scene and the objects' poses."""

    xyz: np.ndarray
    """(M, 3) float32 world points of every camera pixel with geometry."""
    rgb: np.ndarray
    """(M, 3) uint8."""
    segmentation: np.ndarray
    """(M,) int32 SAPIEN entity id (never 0: pixels without geometry are dropped)."""
    entity_to_instance: dict[int, int]
    """Entity id -> instance id (1..K objects); everything else (the table) is 0."""
    poses: list[np.ndarray]
    """(4, 4) world pose per object, in the order given."""
    camera_poses: list[np.ndarray]
    """(4, 4) camera-to-world (OpenGL axes: x right, y up, z backward) per camera."""

    def instance_of(self, entity_ids: np.ndarray) -> np.ndarray:
        table = np.zeros(max([*self.entity_to_instance, int(entity_ids.max(initial=0))]) + 1, np.int32)
        for entity, instance in self.entity_to_instance.items():
            table[entity] = instance
        return table[entity_ids]


def table_builder(scene: sapien.Scene, visual: bool) -> sapien.ActorBuilder:
    builder = scene.create_actor_builder()
    if visual:
        builder.add_visual_from_file(str(table_mesh_file()), scale=[TABLE_SCALE] * 3,
                                     pose=sapien.Pose(q=euler2quat(0, 0, np.pi / 2)))
    else:
        builder.add_box_collision(pose=sapien.Pose(p=[0, 0, TABLE_HALF_SIZE[2]]), half_size=TABLE_HALF_SIZE)
    builder.initial_pose = TABLE_POSE
    return builder


def build_walls(scene: sapien.Scene, centre: np.ndarray, half_width: float) -> None:
    builder = scene.create_actor_builder()
    thickness = WALL_THICKNESS
    for axis in (0, 1):
        for sign in (-1, 1):
            offset = np.zeros(3)
            offset[axis] = sign * (half_width + thickness)
            half = [half_width + 2 * thickness] * 2 + [WALL_HEIGHT / 2]
            half[axis] = thickness
            builder.add_box_collision(pose=sapien.Pose(p=[centre[0] + offset[0], centre[1] + offset[1],
                                                          WALL_HEIGHT / 2]), half_size=half)
    builder.initial_pose = sapien.Pose()
    builder.build_static(name="walls")


def add_object_collision(builder: sapien.ActorBuilder, obj: CatalogueObject) -> None:
    """Collision shapes of ``obj`` in its own (bounding-box centred) frame."""
    shape, kind = obj.shape, obj.shape["kind"]
    physical = grip_material()
    if kind == "box":
        builder.add_box_collision(half_size=shape["half_size"], material=physical)
    elif kind == "cylinder":
        builder.add_cylinder_collision(pose=UPRIGHT, radius=shape["radius"], half_length=shape["half_height"],
                                       material=physical)
    elif kind == "capsule":
        builder.add_capsule_collision(pose=UPRIGHT, radius=shape["radius"], half_length=shape["half_length"],
                                      material=physical)
    elif kind == "sphere":
        builder.add_sphere_collision(radius=shape["radius"], material=physical)
    elif kind == "cone":
        builder.add_convex_collision_from_file(str(cone_mesh_file(shape["radius"], shape["height"])),
                                               pose=sapien.Pose(p=[0, 0, -shape["height"] / 2]), material=physical)
    elif kind == "tube":
        bottom = -shape["height"] / 2
        add_tube(builder, shape["inner_radius"], shape["outer_radius"], shape["height"], bottom=bottom,
                 physical_material=physical)
        add_disc(builder, shape["inner_radius"], shape["bottom"], bottom=bottom, physical_material=physical)
    elif kind == "mesh":
        builder.add_multiple_convex_collisions_from_file(str(mesh_path(obj, "collision")),
                                                         pose=sapien.Pose(p=shape["offset"]), scale=shape["scale"],
                                                         material=physical)
    else:
        raise ValueError(f"{obj.key}: unknown shape kind {kind!r}")


def add_object_visual(builder: sapien.ActorBuilder, obj: CatalogueObject) -> None:
    """Visual shapes of ``obj`` in its own (bounding-box centred) frame."""
    shape, kind = obj.shape, obj.shape["kind"]
    colour = sapien.render.RenderMaterial(base_color=[*obj.rgb, 1.0])
    if kind == "box":
        builder.add_box_visual(half_size=shape["half_size"], material=colour)
    elif kind == "cylinder":
        builder.add_cylinder_visual(pose=UPRIGHT, radius=shape["radius"], half_length=shape["half_height"],
                                    material=colour)
    elif kind == "capsule":
        builder.add_capsule_visual(pose=UPRIGHT, radius=shape["radius"], half_length=shape["half_length"],
                                   material=colour)
    elif kind == "sphere":
        builder.add_sphere_visual(radius=shape["radius"], material=colour)
    elif kind == "cone":
        builder.add_visual_from_file(str(cone_mesh_file(shape["radius"], shape["height"])),
                                     pose=sapien.Pose(p=[0, 0, -shape["height"] / 2]), material=colour)
    elif kind == "tube":
        height, bottom = shape["height"], -shape["height"] / 2
        builder.add_visual_from_file(str(tube_mesh_file(shape["inner_radius"], shape["outer_radius"], height)),
                                     pose=sapien.Pose(p=[0, 0, bottom]), material=colour)
        builder.add_cylinder_visual(pose=sapien.Pose(p=[0, 0, bottom + shape["bottom"] / 2], q=UPRIGHT.q),
                                    radius=shape["inner_radius"], half_length=shape["bottom"] / 2, material=colour)
    elif kind == "mesh":
        builder.add_visual_from_file(str(mesh_path(obj, "visual")), pose=sapien.Pose(p=shape["offset"]),
                                     scale=shape["scale"], material=None if obj.textured else colour)
    else:
        raise ValueError(f"{obj.key}: unknown shape kind {kind!r}")


def reach(obj: CatalogueObject) -> float:
    """Radius (m) of the object's bounding sphere: how far it can reach from its centre in any rotation."""
    return float(np.linalg.norm(extents(obj))) / 2


def spread_radius(objects: list[CatalogueObject]) -> float:
    """Half width (m) of the walled square the objects are dropped into: wider for more objects, and wide enough
    that the largest one starts clear of the walls."""
    return max(0.07 + 0.02 * len(objects), max(reach(o) for o in objects) + WALL_CLEARANCE)


def settle(scene: sapien.Scene, bodies: list, max_steps: int) -> None:
    for step in range(1, max_steps + 1):
        scene.step()
        if step % SETTLE_CHECK_EVERY == 0 and all(
            np.linalg.norm(b.linear_velocity) < SETTLED_SPEED and np.linalg.norm(b.angular_velocity) < SETTLED_SPIN
            for b in bodies
        ):
            return


def camera_points(camera) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """World xyz, uint8 rgb and entity ids of every pixel with geometry (``minimal`` shader: millimetres)."""
    camera.take_picture()
    position = camera.get_picture("PositionSegmentation")
    colour = camera.get_picture("Color")
    valid = position[..., 2] < 0  # geometry lies in front of the camera (OpenGL: -z)
    local = position[..., :3][valid].astype(np.float32) / 1000.0
    model = camera.get_model_matrix()
    world = local @ model[:3, :3].T + model[:3, 3]
    return world.astype(np.float32), as_uint8(colour[..., :3][valid]), position[..., 3][valid].astype(np.int32)


def as_uint8(colour: np.ndarray) -> np.ndarray:
    """Colour as uint8 (the picture format is r8g8b8a8unorm; a float picture is rounded from [0, 1])."""
    return colour if colour.dtype == np.uint8 else np.clip(colour * 255 + 0.5, 0, 255).astype(np.uint8)


def configure_physics() -> None:
    """Set PhysX's process-wide settings to SAPIEN's defaults before every drop. ManiSkill envs change them for
    the whole process (solver iterations, contact offsets, materials, gravity), and a sample must not depend on
    what else ran in its process (found when the test suite's envs ran before the corpus tests)."""
    physx = sapien.physx
    physx.set_scene_config(gravity=np.array([0.0, 0.0, -9.81], np.float32), bounce_threshold=2.0, enable_pcm=True,
                           enable_tgs=True, enable_ccd=False, enable_enhanced_determinism=False,
                           enable_friction_every_iteration=True, cpu_workers=0)
    physx.set_shape_config(contact_offset=0.01, rest_offset=0.0)
    physx.set_body_config(solver_position_iterations=10, solver_velocity_iterations=1, sleep_threshold=0.005)
    physx.set_default_material(static_friction=0.3, dynamic_friction=0.3, restitution=0.1)


def settled_poses(objects: list[CatalogueObject], rng: np.random.Generator, settle_steps: int,
                  centre: np.ndarray) -> list[np.ndarray]:
    """Drop ``objects`` around ``centre`` in a fresh physics scene and return their settled (4, 4) poses.

    They start one above the other, each clear of the previous one's bounding sphere: overlapping starts make
    PhysX push bodies apart hard enough to fling them through the walls."""
    from sugar_envs.scenes.generate import random_quaternion

    configure_physics()
    scene = sapien.Scene([sapien.physx.PhysxCpuSystem()])
    scene.set_timestep(TIMESTEP)
    table_builder(scene, visual=False).build_kinematic(name="table")
    half_width = spread_radius(objects)
    build_walls(scene, centre, half_width)
    entities, bodies = [], []
    height = DROP_GAP
    for index, obj in enumerate(objects):
        builder = scene.create_actor_builder()
        add_object_collision(builder, obj)
        room = max(0.0, half_width - reach(obj) - WALL_CLEARANCE)  # objects starting inside a wall get flung away
        xy = centre + rng.uniform(-room, room, size=2)
        height += reach(obj)
        builder.initial_pose = sapien.Pose(p=[*xy, height], q=list(random_quaternion(rng)))
        height += reach(obj) + DROP_GAP
        entity = builder.build(name=f"object_{index + 1}")
        entities.append(entity)
        bodies.append(entity.find_component_by_type(sapien.physx.PhysxRigidDynamicComponent))
    settle(scene, bodies, settle_steps)
    return [entity.pose.to_transformation_matrix() for entity in entities]


class RenderStage:
    """One render scene per process: the table, ``MAX_CAMERAS`` cameras and a pool of object visuals.

    The ``minimal`` shader writes each pixel's entity id into a signed 16-bit channel, and every entity built gets
    a new id, so a long-lived scene that keeps building visuals runs out of ids (after about 18k samples a worker
    saw no object at all). The scene is therefore rebuilt before an id would pass ``max_entity_id``; a picture
    depends only on the poses, so the samples stay the same."""

    def __init__(self, image_size: int, max_entity_id: int = MAX_ENTITY_ID):
        sapien.render.set_camera_shader_dir("minimal")
        sapien.render.set_picture_format("Color", "r8g8b8a8unorm")
        sapien.render.set_picture_format("PositionSegmentation", "r16g16b16a16sint")
        self.image_size = image_size
        self.max_entity_id = max_entity_id
        self.rebuilds = 0
        self._build_scene()

    def _build_scene(self) -> None:
        from sugar_envs.scenes.generate import SHOULDER_FOV

        self.scene = sapien.Scene()
        # ManiSkill's default lighting, which every benchmark task renders with
        self.scene.set_ambient_light([0.3, 0.3, 0.3])
        self.scene.add_directional_light([1, 1, -1], [1, 1, 1])
        self.scene.add_directional_light([0, 0, -1], [1, 1, 1])
        self.last_id = table_builder(self.scene, visual=True).build_kinematic(name="table").per_scene_id
        self.cameras = [self.scene.add_camera(f"camera_{k}", self.image_size, self.image_size, SHOULDER_FOV, 0.01,
                                              4.0) for k in range(MAX_CAMERAS)]
        for camera in self.cameras:
            skip_brdf_lut(camera)
        self.pool: OrderedDict[str, sapien.Entity] = OrderedDict()
        self.shown: list[sapien.Entity] = []
        """The visuals posed for the last picture (all others are parked)."""

    def prepare(self, objects: list[CatalogueObject]) -> None:
        """Rebuild the scene first if building the missing visuals could pass the id limit."""
        missing = sum(obj.key not in self.pool for obj in objects)
        if self.last_id + missing + MAX_CAMERAS >= self.max_entity_id:
            self._build_scene()
            self.rebuilds += 1

    def visual(self, obj: CatalogueObject) -> sapien.Entity:
        if obj.key in self.pool:
            self.pool.move_to_end(obj.key)
            return self.pool[obj.key]
        if len(self.pool) >= POOL_SIZE:
            _, oldest = self.pool.popitem(last=False)
            self.scene.remove_entity(oldest)
        builder = self.scene.create_actor_builder()
        add_object_visual(builder, obj)
        builder.initial_pose = sapien.Pose(p=[0, 0, PARK_DEPTH])
        entity = builder.build_kinematic(name=obj.key)
        self.last_id = max(self.last_id, entity.per_scene_id)
        self.pool[obj.key] = entity
        return entity

    def _pose(self, objects: list[CatalogueObject], poses: list[np.ndarray], camera_poses: list[np.ndarray]) -> list:
        """Show ``objects`` at ``poses`` (world 4x4) and place the first cameras; returns those cameras."""
        self.prepare(objects)
        for entity in self.shown:  # before building: an evicted visual leaves the scene then
            entity.set_pose(sapien.Pose(p=[0, 0, PARK_DEPTH]))
        shown = self.shown = [self.visual(obj) for obj in objects]  # new visuals are built parked
        for entity, pose in zip(shown, poses, strict=True):
            entity.set_pose(sapien.Pose(pose))
        cameras = self.cameras[:len(camera_poses)]
        for camera, pose in zip(cameras, camera_poses, strict=True):
            camera.entity.set_pose(sapien.Pose(pose))
        self.scene.update_render()
        return cameras

    def pictures(self, objects: list[CatalogueObject], poses: list[np.ndarray],
                 camera_poses: list[np.ndarray]) -> np.ndarray:
        """(C, H, W, 3) uint8 colour pictures of ``objects`` at ``poses`` from each camera pose (the image teacher's
        views)."""
        pictures = []
        for camera in self._pose(objects, poses, camera_poses):
            camera.take_picture()
            pictures.append(as_uint8(camera.get_picture("Color")[..., :3]))
        return np.stack(pictures)

    def render(self, objects: list[CatalogueObject], poses: list[np.ndarray],
               camera_poses: list[np.ndarray]) -> Rendered:
        cameras = self._pose(objects, poses, camera_poses)
        shown = self.shown
        parts = [camera_points(c) for c in cameras]
        return Rendered(
            xyz=np.concatenate([p[0] for p in parts]), rgb=np.concatenate([p[1] for p in parts]),
            segmentation=np.concatenate([p[2] for p in parts]),
            entity_to_instance={e.per_scene_id: i for i, e in enumerate(shown, start=1)},
            poses=[np.asarray(p, float) for p in poses], camera_poses=[c.get_model_matrix() for c in cameras])
