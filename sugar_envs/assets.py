"""Procedural task objects built from primitives: boxes and cylinders, each a convex collision part.

Cavities (slots, shelves, racks) are real: they are the space left between convex parts, so a held object can
slide into them. Every builder takes positions in the object's own frame; the task places the built actor.
"""

from __future__ import annotations

import sapien

from sugar_envs.geometry import yaw_quat
from sugar_envs.shapes import CYLINDER_UPRIGHT

GRIP_FRICTION = 1.0
"""Static and dynamic friction of objects the gripper holds (paper, glass, plastic handles)."""


def new_builder(scene, initial_position=(0.0, 0.0, 0.0)):
    """An actor builder with an initial pose set (ManiSkill warns without one)."""
    builder = scene.create_actor_builder()
    builder.initial_pose = sapien.Pose(p=list(initial_position))
    return builder


def grip_material() -> sapien.physx.PhysxMaterial:
    return sapien.physx.PhysxMaterial(static_friction=GRIP_FRICTION, dynamic_friction=GRIP_FRICTION,
                                      restitution=0.0)


def add_box(builder, half_size, position, rgb, density: float = 1000.0, quat=(1.0, 0.0, 0.0, 0.0),
            collision: bool = True, material=None) -> None:
    """A box part (collision and visual) centred at ``position`` in the object frame."""
    pose = sapien.Pose(p=list(position), q=list(quat))
    if collision:
        builder.add_box_collision(pose=pose, half_size=list(half_size), density=density, material=material)
    builder.add_box_visual(pose=pose, half_size=list(half_size),
                           material=sapien.render.RenderMaterial(base_color=[*rgb, 1.0]))


def add_vertical_cylinder(builder, radius: float, half_height: float, position, rgb, density: float = 1000.0,
                          material=None, collision: bool = True) -> None:
    """An upright cylinder part (collision and visual) centred at ``position``."""
    pose = sapien.Pose(p=list(position), q=list(CYLINDER_UPRIGHT))
    if collision:
        builder.add_cylinder_collision(pose=pose, radius=radius, half_length=half_height, density=density,
                                       material=material)
    builder.add_cylinder_visual(pose=pose, radius=radius, half_length=half_height,
                                material=sapien.render.RenderMaterial(base_color=[*rgb, 1.0]))


def yaw_pose(position, yaw: float) -> sapien.Pose:
    """Pose at ``position`` rotated by ``yaw`` (rad) about the world z axis."""
    return sapien.Pose(p=list(map(float, position)), q=list(yaw_quat(float(yaw))))
