"""The task overview and the demo render: a complete PNG of the documented size, drawn from the data given."""

import numpy as np
import pytest
from matplotlib.image import imread

from sugar_envs.visualize import save_task_overview
from sugar_policy.bc.inspect_demos import render_episode
from tests.unit.test_demo_format import make_episode


def only_png_left(directory, name):
    return sorted(p.name for p in directory.iterdir()) == [name]


def test_the_demo_render_has_one_panel_per_keystep(tmp_path):
    episode = make_episode(3, steps=3, n=64)
    episode.actions[:, 3:7] = [1.0, 0.0, 0.0, 0.0]  # a valid quaternion for the drawn gripper
    path = render_episode(episode, tmp_path / "demo.png", "SugarPickLift-v0 (seed 3)")
    image = imread(path)
    assert image.shape[:2] == (440, 1200)  # 4.4 in high, 4 in per keystep, at 100 dpi
    assert only_png_left(tmp_path, "demo.png")
    assert image[..., :3].std() > 0.05  # something is drawn, not a blank canvas


def test_the_task_overview_has_a_row_per_task(tmp_path):
    rng = np.random.default_rng(0)
    rows = [{"title": f"task {i}", "images": rng.integers(0, 256, (32, 96, 3), dtype=np.uint8),
             "pointcloud": rng.uniform(0, 1, (200, 6)).astype(np.float32)} for i in range(2)]
    path = save_task_overview(rows, tmp_path / "pictures" / "tasks_overview.png")
    image = imread(path)
    assert image.shape[:2] == (pytest.approx(682, abs=1), 1650)  # 3.1 in per row and 15 in wide, at 110 dpi
    assert only_png_left(tmp_path / "pictures", "tasks_overview.png")


def test_a_failed_save_keeps_the_previous_picture(tmp_path, monkeypatch):
    episode = make_episode(4, steps=2, n=32)
    episode.actions[:, 3:7] = [1.0, 0.0, 0.0, 0.0]
    path = render_episode(episode, tmp_path / "demo.png", "first")
    before = path.read_bytes()

    import matplotlib.figure

    def broken_savefig(self, target, **kwargs):
        with open(target, "wb") as handle:
            handle.write(b"\x89PNG half")
        raise OSError("disk full")

    monkeypatch.setattr(matplotlib.figure.Figure, "savefig", broken_savefig)
    with pytest.raises(OSError, match="disk full"):
        render_episode(episode, path, "second")
    assert path.read_bytes() == before and only_png_left(tmp_path, "demo.png")
