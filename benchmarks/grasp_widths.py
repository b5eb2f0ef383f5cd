"""Which library grasps lift: random antipodal library grasps of catalogue objects, tried in the simulated
close-and-lift, by the width between their two contacts. Prints a table and writes JSON.

    python benchmarks/grasp_widths.py [--objects 60] [--grasps-per-object 16] [--split train]
        [--out outputs/bench/grasp_widths.json]

The grasp labels of pre-training are these library grasps; ``sugar-bc pretrain --grasp-min-width`` drops the
narrow ones. The objects are drawn from the catalogue's ``split`` (``train``: the objects training draws, so a
width chosen on them says nothing about the held-out ones). Each object's library is the one the corpus uses
(``--library-size``, seeded by the object), and the trial is ``pretrain-eval``'s floating lift.
"""

from __future__ import annotations

from collections import Counter
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import tyro
from tqdm import tqdm

from sugar_envs.files import write_json_atomic

DEFAULT_EDGES = (0.01, 0.015, 0.02, 0.025, 0.03)
"""Bin edges (m) of the table's width bins; the first bin starts at 0 and the last has no upper end."""


@dataclass(frozen=True)
class GraspWidthConfig:
    """Lift rates of random library grasps by contact width."""

    catalogue: str = "default"
    """Object catalogue (as ``sugar-bc scenes --catalogue``)."""
    split: str = "train"
    """Catalogue split the objects are drawn from: ``train`` or ``heldout``."""
    objects: int = 60
    """Objects drawn (without replacement) from the split."""
    grasps_per_object: int = 16
    """Random library grasps tried per object (fewer where the library is smaller)."""
    library_size: int = 500
    """Grasps per object library (the corpus's ``grasp_library_size``)."""
    edges: tuple[float, ...] = DEFAULT_EDGES
    """Width bin edges in m, increasing."""
    seed: int = 0
    """Draw of the objects and grasps."""
    out: str = "outputs/bench/grasp_widths.json"
    """JSON file to write."""

    def __post_init__(self) -> None:
        if self.split not in ("train", "heldout"):
            raise ValueError(f"split must be 'train' or 'heldout', got {self.split!r}")
        for name in ("objects", "grasps_per_object", "library_size"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or value < 1:
                raise ValueError(f"{name} must be an int >= 1, got {value!r}")
        steps = zip(self.edges, self.edges[1:], strict=False)
        if not self.edges or self.edges[0] <= 0 or any(b <= a for a, b in steps):
            raise ValueError(f"edges must be positive and increasing, got {self.edges}")
        if not self.out.endswith(".json"):
            raise ValueError(f"out must be a .json file, got {self.out!r}")


def width_table(trials: list[dict], edges: tuple[float, ...]) -> list[dict]:
    """Per width bin ``[lo, hi)`` (``width_max_m`` None: no upper end): trials, lifts, lift rate with its Wilson 95%
    interval, and the categories."""
    from sugar_policy.bc.evaluate import wilson_interval

    bounds = [0.0, *edges, float("inf")]
    rows = []
    for lo, hi in zip(bounds, bounds[1:], strict=False):
        inside = [t for t in trials if lo <= t["width"] < hi]
        lifts = sum(t["lifted"] for t in inside)
        rows.append({"width_min_m": lo, "width_max_m": None if hi == float("inf") else hi, "trials": len(inside),
                     "lifts": lifts,
                     "rate": lifts / len(inside) if inside else None,
                     "interval": list(wilson_interval(lifts, len(inside))) if inside else None,
                     "categories": dict(Counter(t["category"] for t in inside).most_common())})
    return rows


def lift_trials(config: GraspWidthConfig) -> tuple[list[dict], list[str]]:
    """(one row per trial: object key, category, the grasp's library index, its width (m) and whether it lifted;
    the keys of the drawn objects whose library is empty, such as those too wide for the hand)."""
    from sugar_envs.scenes.catalogue import load_catalogue
    from sugar_envs.scenes.generate import library_seed, object_mesh
    from sugar_envs.scenes.grasp_check import lift_trial
    from sugar_envs.scenes.grasps import PANDA_MAX_OPENING, grasp_library

    candidates = [o for o in load_catalogue(config.catalogue).objects if o.split == config.split]
    if len(candidates) < config.objects:
        raise ValueError(f"the {config.catalogue!r} catalogue has {len(candidates)} {config.split} objects, fewer "
                         f"than --objects {config.objects}")
    rng = np.random.default_rng(config.seed)
    trials, without = [], []
    for i in tqdm(rng.choice(len(candidates), size=config.objects, replace=False), desc="objects", unit="object"):
        obj = candidates[int(i)]
        library = grasp_library(obj.key, object_mesh(obj), config.library_size, library_seed(obj.key))
        if not len(library):
            without.append(obj.key)
            continue
        for g in rng.choice(len(library), size=min(config.grasps_per_object, len(library)), replace=False):
            outcome = lift_trial(obj, library.poses[g].astype(np.float64), PANDA_MAX_OPENING)
            trials.append({"key": obj.key, "category": obj.category, "grasp": int(g),
                           "width": float(library.widths[g]), "lifted": bool(outcome.lifted)})
    return trials, without


def format_table(rows: list[dict]) -> str:
    lines = ["| width (cm) | trials | lift rate (95% CI) | categories |", "|---|---|---|---|"]
    for row in rows:
        hi = "" if row["width_max_m"] is None else f"{100 * row['width_max_m']:.1f}"
        span = f"{100 * row['width_min_m']:.1f} - {hi}" if hi else f">= {100 * row['width_min_m']:.1f}"
        rate = "" if row["rate"] is None else (f"{row['rate']:.2f} [{row['interval'][0]:.2f}, "
                                               f"{row['interval'][1]:.2f}]")
        cats = ", ".join(f"{name} {count}" for name, count in row["categories"].items())
        lines.append(f"| {span} | {row['trials']} | {rate} | {cats} |")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> dict:
    config = tyro.cli(GraspWidthConfig, args=argv, description=__doc__.split("\n\n")[0])
    trials, without = lift_trials(config)
    rows = width_table(trials, config.edges)
    print(format_table(rows))
    print(f"{len(trials)} trials on {config.objects - len(without)} objects; {len(without)} drawn objects have no "
          f"library grasp")
    report = {"config": asdict(config), "bins": rows,
              "lift_rate": float(np.mean([t["lifted"] for t in trials])) if trials else None,
              "objects_without_grasps": without, "trials": trials}
    write_json_atomic(Path(config.out), report)
    return report


if __name__ == "__main__":
    main()
