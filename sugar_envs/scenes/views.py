"""Colour pictures of stored corpus samples (sim): each sample's objects at their recorded poses, seen from its
recorded cameras, in the generator's render scene. They are the views an image teacher (``sugar-bc
image-teacher``) embeds; the corpus keeps no pictures, only what re-renders them."""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

import numpy as np

from sugar_envs.scenes.catalogue import load_catalogue
from sugar_envs.scenes.generate import pose_matrix
from sugar_envs.scenes.shards import CorpusError, read_corpus_info, read_samples

# columns: OpenGL's camera axes (x right, y up, z backward) in SAPIEN's camera frame (x forward, y left, z up)
OPENGL_IN_SAPIEN = np.array([[0.0, 0.0, -1.0], [-1.0, 0.0, 0.0], [0.0, 1.0, 0.0]])


def camera_entity_pose(model_matrix: np.ndarray) -> np.ndarray:
    """The camera entity's 4x4 pose whose OpenGL model matrix (what a sample stores) is ``model_matrix``."""
    pose = np.array(model_matrix, dtype=np.float64)
    pose[:3, :3] = pose[:3, :3] @ OPENGL_IN_SAPIEN.T
    return pose


def sample_views(root: Path | str, image_size: int, start: int = 0) -> Iterator[tuple[int, np.ndarray]]:
    """(index, (C, image_size, image_size, 3) uint8 pictures) of every sample of the corpus in ``root`` from
    ``start`` on, in index order."""
    from sugar_envs.scenes.simulate import RenderStage

    if isinstance(image_size, bool) or not isinstance(image_size, int) or image_size < 8:
        raise ValueError(f"image_size must be an int >= 8, got {image_size!r}")
    info = read_corpus_info(Path(root))
    objects = load_catalogue(info["options"]["catalogue"]).by_key()
    stage = RenderStage(image_size)
    for sample in read_samples(root):
        if sample["index"] < start:
            continue
        try:
            chosen = [objects[record["key"]] for record in sample["objects"]]
        except KeyError as error:
            raise CorpusError(f"{root}: sample {sample['index']} holds object {error} that the catalogue "
                              f"{info['options']['catalogue']!r} of this package lacks") from None
        poses = [pose_matrix(record["pose"]) for record in sample["objects"]]
        cameras = [camera_entity_pose(matrix) for matrix in sample["camera_poses"]]
        yield sample["index"], stage.pictures(chosen, poses, cameras)
