"""Pictures a person would rather look at: the three camera views and the fused point cloud of each task."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from sugar_envs.files import save_figure_atomic


def _draw_cloud(ax, pointcloud: np.ndarray, elev: float, azim: float, title: str) -> None:
    xyz, rgb = pointcloud[:, :3], np.clip(pointcloud[:, 3:6], 0, 1)
    ax.scatter(xyz[:, 0], xyz[:, 1], xyz[:, 2], c=rgb, s=1.5, depthshade=False, linewidths=0)
    ax.view_init(elev=elev, azim=azim)
    centre = xyz.mean(0)
    half = max(float(np.ptp(xyz, axis=0).max()) / 2, 0.05)
    for setter, c in zip((ax.set_xlim, ax.set_ylim, ax.set_zlim), centre, strict=True):
        setter(c - half, c + half)
    ax.set_box_aspect((1, 1, 1))
    ax.set_title(title, fontsize=8)
    ax.tick_params(labelsize=5)


def save_task_overview(rows: list[dict], path: str | Path) -> Path:
    """One row per task: left/right shoulder and wrist images, then the fused cloud from two viewpoints.

    Each row is ``{"title": str, "images": (H, 3W, 3) uint8, "pointcloud": (N, 6) float32}``.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig = plt.figure(figsize=(15, 3.1 * len(rows)))
    for r, row in enumerate(rows):
        images = row["images"]
        width = images.shape[1] // 3
        for c, name in enumerate(("left shoulder", "right shoulder", "wrist")):
            ax = fig.add_subplot(len(rows), 5, r * 5 + c + 1)
            ax.imshow(images[:, c * width:(c + 1) * width])
            ax.set_axis_off()
            ax.set_title(f"{row['title']}: {name}" if c == 0 else name, fontsize=8)
        _draw_cloud(fig.add_subplot(len(rows), 5, r * 5 + 4, projection="3d"), row["pointcloud"], 35, -160,
                    "fused cloud (from behind the robot)")
        _draw_cloud(fig.add_subplot(len(rows), 5, r * 5 + 5, projection="3d"), row["pointcloud"], 80, 180,
                    "fused cloud (top view)")
    fig.tight_layout()
    return save_figure_atomic(fig, path, dpi=110)
