"""``sugar-bc inspect DIR [--render]``: what a demo directory holds, and a picture of an episode."""

from __future__ import annotations

from pathlib import Path

import numpy as np
from transforms3d.quaternions import quat2mat

from sugar_envs.files import save_figure_atomic
from sugar_policy.bc.demo_format import DemoFile, Episode, pending_parts

GRIPPER_DRAW_LENGTH = 0.06
"""Length (m) of the drawn gripper axes."""


def summarise(directory: str | Path) -> str:
    """A table of the task files in ``directory``: demos, keysteps, variations, points, size, metadata."""
    directory = Path(directory)
    files = sorted(directory.glob("*.h5"))
    if not files:
        raise FileNotFoundError(f"no demo files (*.h5) in {directory}")
    lines = [f"{'task':<24} {'demos':>5} {'keysteps':>9} {'variations':<12} {'points':>6} {'MB':>7}  created / commit"]
    for path in files:
        with DemoFile(path) as demo:
            episodes = list(demo.episodes())
            steps = sorted({e.num_keysteps for e in episodes})
            variations = sorted({e.variation for e in episodes})
            shown = ",".join(map(str, variations)) if len(variations) <= 4 else f"{len(variations)} distinct"
            meta = demo.metadata
            lines.append(f"{demo.task_id:<24} {len(demo):>5} {'/'.join(map(str, steps)):>9} {shown:<12} "
                         f"{episodes[0].xyz.shape[1]:>6} {path.stat().st_size / 1e6:>7.2f}  "
                         f"{meta['created']} / {str(meta['git_commit'])[:10]}")
            pending = pending_parts(directory, demo.task_id)
            if pending:
                lines.append(f"  + {len(pending)} finished episodes not merged yet (re-run collect to merge)")
    return "\n".join(lines)


def _draw_gripper(ax, action: np.ndarray) -> None:
    """The commanded tool pose: approach axis (z) black, closing axis (y) magenta, open = dot hollow."""
    position, rotation = action[:3], quat2mat(action[3:7] / np.linalg.norm(action[3:7]))
    for axis, colour in ((2, "black"), (1, "magenta")):
        tip = position + GRIPPER_DRAW_LENGTH * rotation[:, axis]
        ax.plot(*zip(position, tip, strict=True), color=colour, linewidth=2)
    ax.scatter(*position, s=40, facecolors="none" if action[7] >= 0.5 else "black", edgecolors="black")


def render_episode(episode: Episode, path: str | Path, title: str) -> Path:
    """PNG: the fused cloud at each keystep with the next keystep's gripper pose drawn in."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    steps = episode.num_keysteps
    fig = plt.figure(figsize=(4 * steps, 4.4))
    for t in range(steps):
        ax = fig.add_subplot(1, steps, t + 1, projection="3d")
        xyz, rgb = episode.xyz[t].astype(np.float32), episode.rgb[t] / 255.0
        ax.scatter(xyz[:, 0], xyz[:, 1], xyz[:, 2], c=rgb, s=1, depthshade=False, linewidths=0)
        _draw_gripper(ax, episode.actions[t])
        centre, half = xyz.mean(0), max(float(np.ptp(xyz, axis=0).max()) / 2, 0.05)
        for setter, c in zip((ax.set_xlim, ax.set_ylim, ax.set_zlim), centre, strict=True):
            setter(c - half, c + half)
        ax.set_box_aspect((1, 1, 1))
        ax.view_init(elev=35, azim=-160)
        ax.tick_params(labelsize=5)
        state = "open" if episode.actions[t][7] >= 0.5 else "close"
        ax.set_title(f"keystep {t}: next pose ({state})", fontsize=9)
    fig.suptitle(f"{title}\n\"{episode.instruction}\" (variation {episode.variation}, seed {episode.seed})",
                 fontsize=10)
    fig.tight_layout()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    return save_figure_atomic(fig, path, dpi=100)
