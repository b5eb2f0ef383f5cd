"""``sugar-bc scenes-inspect DIR [--render]``: what a corpus holds, and pictures of its samples.

A picture shows one sample twice from above at an angle: the cloud in its own colours with the points that one
object's place phrases name (pre-training's place task), then by instance with a few grasps drawn as gripper
outlines; the caption, some referring expressions and those place phrases are written below. ``--ply``
also exports each drawn sample as a ``.ply`` (open3d) that any point-cloud viewer opens.
"""

from __future__ import annotations

import json
import textwrap
from collections import Counter
from itertools import islice
from pathlib import Path

import numpy as np

from sugar_envs.scenes.expressions import objects_of, place_expressions
from sugar_envs.scenes.shards import CATALOGUE_FILE, SHARD_DIR, read_corpus_info, read_samples

GRASPS_DRAWN = 6
EXPRESSIONS_WRITTEN = 4


def summarise_corpus(root: Path | str) -> str:
    """A table of the corpus in ``root``: options, counts by kind and split, objects, expressions, grasps."""
    root = Path(root)
    info = read_corpus_info(root)
    shards = sorted((root / SHARD_DIR).glob("shard-*.h5"))
    size = sum(p.stat().st_size for p in shards)
    objects, expressions, grasp_points, points, samples = Counter(), 0, 0, 0, 0
    cameras = Counter()
    for sample in read_samples(root) if len(shards) * info["shard_size"] >= info["count"] else []:
        samples += 1
        objects.update(o["category"] for o in sample["objects"])
        expressions += len(sample["expressions"])
        grasp_points += int(sample["grasps"]["valid"].sum())
        points += len(sample["points"])
        cameras[len(sample["camera_poses"])] += 1
    options = info["options"]
    lines = [
        f"corpus      {root}  ({info['count']} samples, {len(shards)} shards, {size / 1e6:.1f} MB)",
        f"made with   kind={options['kind']} cameras={options['cameras']} catalogue={options['catalogue']} "
        f"split={options['split']} seed={info['seed']}  (sugar-bench {info['package_version']}, commit "
        f"{str(info['commit'])[:10]})",
    ]
    if not samples:
        lines.append("unfinished: re-run `sugar-bc scenes` with the same options to complete it")
        return "\n".join(lines)
    lines += [
        f"objects     {sum(objects.values()) / samples:.2f} per sample; by category: "
        + ", ".join(f"{c} {n}" for c, n in objects.most_common()),
        "cameras     " + ", ".join(f"{k} camera(s): {n}" for k, n in sorted(cameras.items())),
        f"expressions {expressions / samples:.2f} per sample",
        f"grasps      {100 * grasp_points / max(points, 1):.1f}% of points have one",
    ]
    manifest = root / CATALOGUE_FILE
    if manifest.exists():
        catalogue = json.loads(manifest.read_text())
        by_split = Counter(o["split"] for o in catalogue)
        lines.append("catalogue   " + ", ".join(f"{s} {n}" for s, n in sorted(by_split.items())))
    return "\n".join(lines)


def instance_colours(instance_id: np.ndarray) -> np.ndarray:
    """(N, 3) a distinct colour per instance, grey for the table (0)."""
    import matplotlib

    palette = matplotlib.colormaps["tab20"]
    colours = np.array([palette(i % 20)[:3] for i in range(int(instance_id.max(initial=0)) + 1)])
    colours[0] = (0.8, 0.8, 0.8)
    return colours[instance_id]


def draw_sample(sample: dict, out: Path) -> Path:
    """Write the picture of one sample to ``out`` (PNG)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from sugar_envs.scenes.grasps import gripper_outline

    xyz, rgb = sample["points"][:, :3], sample["points"][:, 3:]
    every_place = place_expressions(objects_of(sample["objects"])) if sample["kind"] == "multi" else []
    places = [p for p in every_place if p.objects == every_place[0].objects] if every_place else []  # one landmark's
    figure = plt.figure(figsize=(11, 6.2))
    panels = [("colour", rgb), ("instance + grasps", instance_colours(sample["instance_id"]))]
    for column, (title, colours) in enumerate(panels, start=1):
        ax = figure.add_subplot(1, 2, column, projection="3d")
        ax.scatter(xyz[:, 0], xyz[:, 1], xyz[:, 2], c=np.clip(colours, 0, 1), s=1.5, depthshade=False)
        ax.set_title(title)
        ax.view_init(elev=45, azim=200)
        if column == 1 and places:
            marks = np.array([place.point for place in places])
            ax.scatter(marks[:, 0], marks[:, 1], marks[:, 2], c="red", marker="x", s=140, linewidths=2.5,
                       depthshade=False)
        if column == 2:
            draw_grasps(ax, sample, gripper_outline)
        low, high = xyz.min(axis=0), xyz.max(axis=0)
        half = (high - low).max() / 2
        middle = (low + high) / 2
        ax.set_xlim(middle[0] - half, middle[0] + half)
        ax.set_ylim(middle[1] - half, middle[1] + half)
        ax.set_zlim(middle[2] - half / 3, middle[2] + half)
        ax.set_xlabel("x")
        ax.set_ylabel("y")
    written = [f"{text}  -> {instance}" for text, instance in sample["expressions"][:EXPRESSIONS_WRITTEN]]
    written += [f"{text}  -> x ({', '.join(f'{v:.2f}' for v in point)})" for text, point, _, _ in places[:2]]
    title = f"{sample['kind']} sample {sample['index']} ({sample['split']}): {sample['caption']}"
    lines = [*textwrap.wrap(title, 130), *written]
    figure.text(0.02, 0.02, "\n".join(lines), fontsize=9, family="monospace", va="bottom")
    figure.subplots_adjust(bottom=0.05 + 0.035 * len(lines))
    out.parent.mkdir(parents=True, exist_ok=True)
    figure.savefig(out, dpi=110)
    plt.close(figure)
    return out


def draw_grasps(ax, sample: dict, gripper_outline) -> None:
    valid = np.flatnonzero(sample["grasps"]["valid"])
    if not len(valid):
        return
    rows = np.concatenate([sample["grasps"]["pose"][valid].reshape(-1, 16), sample["grasps"]["width"][valid, None]],
                          axis=1)
    distinct = np.unique(rows, axis=0)
    rng = np.random.default_rng(0)
    for row in distinct[rng.permutation(len(distinct))[:GRASPS_DRAWN]]:
        line = gripper_outline(row[:16].reshape(4, 4), float(row[16]))
        ax.plot(line[:, 0], line[:, 1], line[:, 2], color="black", linewidth=1.2)


def export_ply(sample: dict, out: Path) -> Path:
    """The sample's coloured cloud as a ``.ply`` (open3d writes the format every viewer reads)."""
    import open3d

    cloud = open3d.geometry.PointCloud()
    cloud.points = open3d.utility.Vector3dVector(sample["points"][:, :3].astype(np.float64))
    cloud.colors = open3d.utility.Vector3dVector(np.clip(sample["points"][:, 3:], 0, 1).astype(np.float64))
    out.parent.mkdir(parents=True, exist_ok=True)
    if not open3d.io.write_point_cloud(str(out), cloud):
        raise RuntimeError(f"open3d could not write {out}")
    return out


def render_samples(root: Path | str, count: int, out: Path | None = None, ply: bool = False) -> list[Path]:
    """Pictures (and ``.ply`` files) of the first ``count`` samples, in ``out`` (default ROOT/inspect)."""
    root = Path(root)
    out = Path(out) if out else root / "inspect"
    written = []
    for sample in islice(read_samples(root), count):
        stem = f"{sample['kind']}_{sample['index']:06d}"
        written.append(draw_sample(sample, out / f"{stem}.png"))
        if ply:
            written.append(export_ply(sample, out / f"{stem}.ply"))
    return written
