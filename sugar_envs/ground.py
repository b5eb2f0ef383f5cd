"""The table scene's floor, its visual mesh made once per process.

ManiSkill's ``build_ground`` computes a 100 x 100 m checkered mesh in Python every time a scene is built (~3 ms),
and the env rebuilds its scene at every reset after an episode (``KeystepEnv.reset``). The first floor of a process
is ManiSkill's own; later ones get a clone of its render shape (same vertices, texture and material) on the same
collision plane, so a rebuilt scene renders exactly as a fresh one."""

from __future__ import annotations

import contextlib
import importlib

import sapien
import sapien.render
from mani_skill.utils.building.ground import build_ground

# the module, not the class: ``mani_skill.utils.scene_builder`` re-exports names that shadow its submodules
_TABLE_MODULE = importlib.import_module("mani_skill.utils.scene_builder.table.scene_builder")
_FLOOR_SHAPES: dict[tuple[int, float], sapien.render.RenderShapeTriangleMesh] = {}
# what ManiSkill's build_ground uses for its collision plane (the plane's normal along +z)
_PLANE_ROTATION = [0.7071068, 0, -0.7071068, 0]


def _floor_with_kept_visual(scene, floor_width: int = 100, altitude: float = 0.0, **options):
    key = (floor_width, float(altitude))
    reusable = not options and not scene.parallel_in_single_scene and scene.can_render()
    if not reusable or key not in _FLOOR_SHAPES:
        actor = build_ground(scene, floor_width=floor_width, altitude=altitude, **options)
        if reusable:
            component = actor._objs[0].find_component_by_type(sapien.render.RenderBodyComponent)
            _FLOOR_SHAPES[key] = component.render_shapes[0].clone()  # unattached: keeps no scene alive
        return actor
    builder = scene.create_actor_builder()
    builder.add_plane_collision(sapien.Pose(p=[0, 0, altitude], q=_PLANE_ROTATION))
    builder.initial_pose = sapien.Pose()
    actor = builder.build_static(name="ground")
    for entity in actor._objs:
        component = sapien.render.RenderBodyComponent()
        component.attach(_FLOOR_SHAPES[key].clone())
        entity.add_component(component)
    return actor


@contextlib.contextmanager
def kept_floor_visual():
    """Within it, ManiSkill's table scene builds its floor with the process's kept visual mesh."""
    original = _TABLE_MODULE.build_ground
    _TABLE_MODULE.build_ground = _floor_with_kept_visual
    try:
        yield
    finally:
        _TABLE_MODULE.build_ground = original
