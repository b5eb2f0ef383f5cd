"""A small synthetic pre-training corpus (no simulator): blobs of points on a plane, with instances, captions,
expressions and grasp labels, written in the corpus format under the sub-corpus names pre-training reads."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from sugar_envs.scenes.corpus import corpus_info, prepare_folder
from sugar_envs.scenes.generate import SceneOptions
from sugar_envs.scenes.shards import shard_path, write_shard

CATEGORIES = ("cube", "sphere", "cup", "cone")
COLOURS = {"red": (1.0, 0.0, 0.0), "blue": (0.0, 0.0, 1.0), "green": (0.0, 0.8, 0.0)}


def scene(rng: np.random.Generator, index: int, objects: int, points: int = 4096, plane: bool = True) -> dict:
    counts = rng.multinomial(points - (points // 4 if plane else 0), np.ones(objects) / objects)
    xyz, rgb, ids, described = [], [], [], []
    names = list(COLOURS)
    for i, count in enumerate(counts):
        centre = np.array([rng.uniform(-0.2, 0.2), rng.uniform(-0.2, 0.2), 0.03])
        xyz.append(centre + rng.normal(scale=0.015, size=(count, 3)))
        category, colour = CATEGORIES[int(rng.integers(len(CATEGORIES)))], names[int(rng.integers(len(names)))]
        rgb.append(np.tile(COLOURS[colour], (count, 1)))
        ids.append(np.full(count, i + 1))
        described.append({"instance_id": i + 1, "key": f"primitive/{category}/{colour}/small", "category": category,
                          "colour": colour, "size": "small", "description": f"a {colour} {category}",
                          "descriptions": [f"a {colour} {category}", f"the {category} is {colour}"],
                          "extents": [0.06, 0.06, 0.06], "position": centre.tolist(), "num_points": int(count)})
    if plane:
        rest = points - sum(counts)
        xyz.append(np.c_[rng.uniform(-0.3, 0.3, (rest, 2)), np.zeros(rest)])
        rgb.append(np.full((rest, 3), 0.5))
        ids.append(np.zeros(rest))
    xyz, rgb, ids = np.concatenate(xyz), np.concatenate(rgb), np.concatenate(ids).astype(np.int32)
    valid = (ids > 0) & (rng.random(points) < 0.3)
    pose = np.tile(np.eye(4, dtype=np.float32), (points, 1, 1))
    pose[valid, :3, 3] = xyz[valid] + 0.01
    widths = 0.005 + 0.005 * (np.arange(points) % 10)  # 0.5 to 5 cm, so a width filter has labels to drop
    kind = "single" if objects == 1 else "multi"
    return {"points": np.c_[xyz, rgb].astype(np.float32), "instance_id": ids, "objects": described,
            "expressions": [(f"the {o['colour']} {o['category']}", o["instance_id"]) for o in described][:2]
            if kind == "multi" else [],
            "caption": ", ".join(o["description"] for o in described) + " on a table",
            "grasps": {"valid": valid, "pose": pose, "width": np.where(valid, widths, 0).astype(np.float32)},
            "camera_poses": np.eye(4, dtype=np.float32)[None], "kind": kind, "split": "train", "index": index,
            "seed": 0}


def write_sub_corpus(root: Path, samples: list[dict], shard_size: int = 4) -> Path:
    root.mkdir(parents=True, exist_ok=True)
    info = corpus_info(SceneOptions(catalogue="primitives", kind=samples[0]["kind"]), 0, len(samples), shard_size)
    prepare_folder(root, info)
    for shard in range(-(-len(samples) // shard_size)):
        chunk = samples[shard * shard_size:(shard + 1) * shard_size]
        write_shard(shard_path(root, shard), shard, shard * shard_size, chunk)
    return root


def write_pretrain_corpus(root: Path, single: int = 8, multi: int = 8, val: int = 4, seed: int = 0) -> Path:
    rng = np.random.default_rng(seed)
    for name, count, objects in (("single", single, 1), ("multi", multi, 3), ("val-single", val, 1),
                                 ("val-multi", val, 3)):
        write_sub_corpus(root / name, [scene(rng, i, objects, plane=objects > 1) for i in range(count)])
    return root
