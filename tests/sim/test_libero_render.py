"""LIBERO objects in SAPIEN (optional extra): the cached visual renders with its texture under the benchmark's
``minimal`` shader, and the cached collision file gives one convex shape per MJCF collision geom. Skipped where no
LIBERO asset package is installed."""

import json

import numpy as np
import pytest

from sugar_envs.scenes import libero

pytestmark = pytest.mark.sim

if not libero.libero_asset_dirs():
    pytest.skip("no LIBERO asset package installed (the optional 'libero' extra)", allow_module_level=True)

TEXTURED = ("libero/ketchup", "libero/alphabet_soup")
"""Objects whose labels have many colours; a flat material gives a handful of shades only."""


@pytest.fixture(scope="module")
def render():
    from sugar_envs.vulkan import configure_vulkan_for_cpu

    configure_vulkan_for_cpu()
    import sapien

    sapien.render.set_camera_shader_dir("minimal")
    sapien.render.set_picture_format("Color", "r8g8b8a8unorm")
    sapien.render.set_picture_format("PositionSegmentation", "r16g16b16a16sint")
    scene = sapien.Scene()
    scene.set_ambient_light([0.3, 0.3, 0.3])
    scene.add_directional_light([1, 1, -1], [1, 1, 1])
    scene.add_directional_light([0, 0, -1], [1, 1, 1])
    camera = scene.add_camera("camera", 128, 128, 0.9, 0.01, 4.0)
    position = np.array([0.24, 0.0, 0.18])  # SAPIEN camera axes: x forward, y left, z up
    forward = -position / np.linalg.norm(position)
    left = np.cross([0, 0, 1], forward)
    left /= np.linalg.norm(left)
    pose = np.eye(4)
    pose[:3, :3] = np.stack([forward, left, np.cross(forward, left)], axis=1)
    pose[:3, 3] = position
    camera.entity.set_pose(sapien.Pose(pose))

    def picture(obj, flat: bool):
        """(object pixels' rgb (P, 3) uint8, number of collision shapes) of ``obj`` at the origin."""
        builder = scene.create_actor_builder()
        shape = obj.shape
        material = sapien.render.RenderMaterial(base_color=[*obj.rgb, 1.0]) if flat else None
        builder.add_visual_from_file(str(libero.resolve(obj, "visual")), pose=sapien.Pose(p=shape["offset"]),
                                     scale=shape["scale"], material=material)
        builder.add_multiple_convex_collisions_from_file(str(libero.resolve(obj, "collision")),
                                                         pose=sapien.Pose(p=shape["offset"]), scale=shape["scale"])
        builder.initial_pose = sapien.Pose()
        entity = builder.build_kinematic(name=obj.key)
        try:
            scene.update_render()
            camera.take_picture()
            rgb = camera.get_picture("Color")[..., :3]
            segmentation = camera.get_picture("PositionSegmentation")[..., 3]
            body = entity.find_component_by_type(sapien.physx.PhysxRigidDynamicComponent)
            return rgb[segmentation == entity.per_scene_id], len(body.get_collision_shapes())
        finally:
            scene.remove_entity(entity)

    return picture


def shades(pixels: np.ndarray) -> int:
    return len(np.unique(pixels.astype(int) // 16, axis=0))


@pytest.mark.parametrize("key", TEXTURED)
def test_visual_renders_with_its_texture(render, key):
    objects = {o.key: o for o in libero.libero_objects()}
    if key not in objects:
        pytest.skip(f"{key} is not in the installed packages")
    obj = objects[key]
    assert obj.textured
    textured, shapes = render(obj, flat=False)
    flat, _ = render(obj, flat=True)
    assert len(textured) > 300 and len(flat) == len(textured)  # the same geometry, well inside the picture
    assert shades(textured) >= max(20, 3 * shades(flat)), (shades(textured), shades(flat))
    entry = json.loads((libero.resolve(obj, "collision").parent / "entry.json").read_text())
    assert shapes == entry["collision_parts"] > 1
