import numpy as np
import pytest
import trimesh

pytest.importorskip("mani_skill")

from sugar_envs.robot import FULL_URDF, lowpoly_panda_urdf  # noqa: E402

pytestmark = pytest.mark.sim


def _visual_faces_and_colours(urdf_dir):
    faces, colours = 0, set()
    for glb in sorted((urdf_dir / "visual").glob("*.glb")):
        for mesh in trimesh.load(glb, force="scene").dump():
            faces += len(mesh.faces)
            colours.add(tuple(np.asarray(mesh.visual.material.baseColorFactor)[:3]))
    return faces, colours


def test_lowpoly_panda_is_small_keeps_colours_and_is_reused(tmp_path):
    urdf = lowpoly_panda_urdf(tmp_path)
    faces, colours = _visual_faces_and_colours(urdf.parent)
    assert faces < 10_000, faces
    assert {(230, 235, 237), (13, 13, 13)} <= colours  # the Panda's white and black survive
    text = urdf.read_text()
    assert "visual/link0.glb" in text and "meshes/collision/link0.stl" in text
    assert (urdf.parent / "franka_description/meshes/collision/link0.stl").exists()
    assert text.count("<link") == FULL_URDF.read_text().count("<link")
    mtime = urdf.stat().st_mtime
    assert lowpoly_panda_urdf(tmp_path) == urdf and urdf.stat().st_mtime == mtime
