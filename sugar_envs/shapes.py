"""Procedural parts shared by task objects: hollow tubes from convex boxes, cones as convex meshes.

PhysX needs convex collision shapes, so a hollow object (a cup wall, an umbrella stand) is a ring of boxes
rather than one hull, which would fill the inside.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import sapien
from transforms3d.euler import euler2quat

from sugar_envs.cache import cache_dir
from sugar_envs.geometry import heading, yaw_quat

CYLINDER_UPRIGHT = euler2quat(0, -np.pi / 2, 0)
"""Rotation turning SAPIEN's cylinder / capsule / joint axis (local x) into the world z axis."""


def add_tube(builder, inner_radius: float, outer_radius: float, height: float, *, segments: int = 16,
             bottom: float = 0.0, material=None, physical_material=None, density: float = 1000.0) -> None:
    """Add an open vertical tube (``segments`` wall boxes) from z = ``bottom`` to ``bottom + height``.

    Each box spans the wall thickness and, tangentially, the outer circumference's chord, so neighbouring boxes
    overlap on the inside and the wall has no gaps. ``material`` is the render colour of box visuals (None: no
    visual; ``tube_mesh_file`` gives a smoother, single visual).
    """
    if not 0 < inner_radius < outer_radius:
        raise ValueError(f"need 0 < inner_radius < outer_radius, got {inner_radius}, {outer_radius}")
    half = [(outer_radius - inner_radius) / 2, outer_radius * np.tan(np.pi / segments), height / 2]
    radius = (inner_radius + outer_radius) / 2
    for index in range(segments):
        angle = 2 * np.pi * index / segments
        pose = sapien.Pose(p=[*(radius * heading(angle)), bottom + height / 2], q=yaw_quat(angle))
        builder.add_box_collision(pose, half, material=physical_material, density=density)
        if material is not None:
            builder.add_box_visual(pose, half, material=material)


def add_disc(builder, radius: float, thickness: float, *, bottom: float = 0.0, material=None,
             physical_material=None, density: float = 1000.0) -> None:
    """Add a horizontal disc (a short upright cylinder) from z = ``bottom`` to ``bottom + thickness``."""
    pose = sapien.Pose(p=[0, 0, bottom + thickness / 2], q=CYLINDER_UPRIGHT)
    builder.add_cylinder_collision(pose, radius, thickness / 2, material=physical_material, density=density)
    if material is not None:
        builder.add_cylinder_visual(pose, radius, thickness / 2, material=material)


def cone_mesh_file(radius: float, height: float, sections: int = 24) -> Path:
    """Path of a cached OBJ of an upright cone (base disc at z = 0, apex at ``height``)."""
    import trimesh

    return _cached_mesh(f"cone_r{radius:.4f}_h{height:.4f}_s{sections}",
                        lambda: trimesh.creation.cone(radius=radius, height=height, sections=sections))


def tube_mesh_file(inner_radius: float, outer_radius: float, height: float, sections: int = 32) -> Path:
    """Path of a cached OBJ of an open upright tube from z = 0 to ``height``: one visual instead of one box per
    wall segment, which renders faster."""
    import trimesh

    def make():
        mesh = trimesh.creation.annulus(r_min=inner_radius, r_max=outer_radius, height=height, sections=sections)
        mesh.apply_translation([0, 0, height / 2])
        return mesh

    return _cached_mesh(f"tube_r{inner_radius:.4f}_R{outer_radius:.4f}_h{height:.4f}_s{sections}", make)


def _cached_mesh(key: str, make) -> Path:
    """Write ``make()`` once per cache directory as ``shapes/<key>.obj`` and return the path."""
    path = cache_dir() / "shapes" / f"{key}.obj"
    if not path.exists():
        path.parent.mkdir(parents=True, exist_ok=True)
        temporary = path.with_suffix(f".{os.getpid()}.obj")
        make().export(temporary)
        temporary.replace(path)  # atomic: parallel processes never read a half-written file
    return path
