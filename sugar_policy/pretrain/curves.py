"""``curves.png`` of a pre-training run: each task's training loss (``metrics.csv``) above its validation metric
(``validation.csv``), against the step."""

from __future__ import annotations

import csv
from pathlib import Path

LOSS_PANELS = (("mpm", "masked points (Chamfer + colour)"), ("cml", "cross-modal (SmoothL1)"),
               ("ins", "instances (BCE + Dice + obj + feature)"), ("reg", "grounding (BCE + Dice)"),
               ("gps", "grasps (BCE + pose)"))
VALIDATION_PANELS = (("single_mpm_xyz", "val: Chamfer xyz, single"), ("recognition_top1", "val: recognition top-1"),
                     ("instances_iou", "val: instance mIoU"), ("grounding_acc_50", "val: grounding Acc@0.5"),
                     ("grasp_precision_at_10", "val: grasp precision@10"))
PLACE_PANELS = (("pla", "places (distance)"), ("place_error_cm", "val: place error (cm)"))
"""A sixth column where the run grounds places."""


def read_columns(path: Path) -> dict[str, list[tuple[int, float]]]:
    """Column -> [(step, value)] of the non-empty cells of a metrics CSV."""
    columns: dict[str, list[tuple[int, float]]] = {}
    if not path.exists():
        return columns
    with open(path, newline="") as handle:
        for row in csv.DictReader(handle):
            for name, cell in row.items():
                if name != "step" and cell not in ("", None):
                    columns.setdefault(name, []).append((int(row["step"]), float(cell)))
    return columns


def stage2_start(run: Path) -> int | None:
    """The first step of stage 2, from the run's config (None when unknown or 0)."""
    import json

    try:
        config = json.loads((run / "config.json").read_text())["pretrain"]
        return round(config["stage1_share"] * config["trainer"]["steps"]) or None
    except (OSError, KeyError, ValueError):
        return None


def plot_curves(run: str | Path) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    run = Path(run)
    losses, validation = read_columns(run / "metrics.csv"), read_columns(run / "validation.csv")
    stage2 = stage2_start(run)
    loss_panels, validation_panels = LOSS_PANELS, VALIDATION_PANELS
    if "pla" in losses:
        loss_panels, validation_panels = (*LOSS_PANELS, PLACE_PANELS[0]), (*VALIDATION_PANELS, PLACE_PANELS[1])
    figure, axes = plt.subplots(2, len(loss_panels), figsize=(4 * len(loss_panels), 6.5), squeeze=False)
    for column, ((loss, loss_title), (metric, metric_title)) in enumerate(zip(loss_panels, validation_panels,
                                                                              strict=True)):
        for axis, series, title in ((axes[0, column], losses.get(loss, []), loss_title),
                                    (axes[1, column], validation.get(metric, []), metric_title)):
            if series:
                steps, values = zip(*series, strict=True)
                axis.plot(steps, values, marker="o" if axis is axes[1, column] else None, markersize=3)
            else:  # a task of weight 0 (or a metric not validated) says so instead of showing empty axes
                axis.text(0.5, 0.5, "not in this run", ha="center", va="center", transform=axis.transAxes,
                          color="grey")
            if stage2:
                axis.axvline(stage2, color="grey", linestyle=":", linewidth=1)
            axis.set_title(title, fontsize=9)
            axis.set_xlabel("step", fontsize=8)
            axis.grid(alpha=0.3)
        if losses.get(loss):
            axes[0, column].set_yscale("log")
    figure.suptitle(f"pre-training {run.name}" + (f" (dotted: stage 2 from step {stage2})" if stage2 else ""),
                    fontsize=11)
    figure.tight_layout()
    out = run / "curves.png"
    figure.savefig(out, dpi=90)
    plt.close(figure)
    return out
