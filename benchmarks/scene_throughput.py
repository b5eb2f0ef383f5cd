"""Scene corpus throughput: seconds per sample in one warm process for primitives and the default mix, with one
and three cameras, and single-object samples; then a real two-worker corpus run (start-up included); then grasp
library seconds per object by source from the ``sugar-bc grasps`` report (the objects whose library it computed);
and the fusion's voxel selection with packed numpy keys against open3d's on one scene's camera points. Prints
tables and writes JSON.

    sugar-bc grasps --catalogue default --workers 2          # libraries first, as the corpus recipe does
    python benchmarks/scene_throughput.py --samples 30 --out outputs/bench/scene_throughput.json

Grasp libraries are read from the grasp cache; objects whose library is missing are computed on the fly and
counted (``libraries_made``), so a cold cache shows up in the numbers instead of hiding in them.
"""

from __future__ import annotations

import argparse
import platform
import statistics
import tempfile
import time
from pathlib import Path

import numpy as np

from sugar_envs.files import write_json_atomic
from sugar_envs.scenes.corpus import generate_corpus
from sugar_envs.scenes.generate import SceneOptions, make_sample
from sugar_envs.scenes.grasp_report import grasp_folder, read_report, report_path

VARIANTS = (
    ("primitives, 1 camera", dict(catalogue="primitives", cameras="1")),
    ("primitives, 3 cameras", dict(catalogue="primitives", cameras="3")),
    ("default mix, 1 camera", dict(catalogue="default", cameras="1")),
    ("default mix, 3 cameras", dict(catalogue="default", cameras="3")),
    ("default mix, mixed cameras", dict(catalogue="default", cameras="mixed")),
    ("single objects, default mix", dict(catalogue="default", kind="single")),
)
FIRST_INDEX = 100_000
"""Timed samples start here (the warm-up uses indices below), so no timed sample was rendered before."""


def libraries_on_disk(folder: Path) -> int:
    return len(list(folder.glob("*.npz"))) if folder.is_dir() else 0


def measure_variant(name: str, fields: dict, samples: int, warmup: int, cache: Path) -> dict:
    options = SceneOptions(**fields)
    for index in range(warmup):  # render scene, shader compilation, first visuals
        make_sample(options, 1, index, grasp_cache=cache)
    before = libraries_on_disk(cache)
    seconds = []
    for index in range(FIRST_INDEX, FIRST_INDEX + samples):
        start = time.perf_counter()
        make_sample(options, 1, index, grasp_cache=cache)
        seconds.append(time.perf_counter() - start)
    mean = statistics.mean(seconds)
    return {"variant": name, **fields, "samples": samples, "median_s": statistics.median(seconds), "mean_s": mean,
            "samples_per_hour_one_core": 3600 / mean, "libraries_made": libraries_on_disk(cache) - before}


def measure_corpus(count: int, workers: int, cache: Path) -> dict:
    with tempfile.TemporaryDirectory() as root:
        start = time.perf_counter()
        stats = generate_corpus(root, SceneOptions(), seed=7, count=count, workers=workers, shard_size=16,
                                grasp_cache=cache, progress=False)
        wall = time.perf_counter() - start
    first = min(s.seconds for s in stats)
    return {"samples": count, "workers": workers, "wall_s": wall, "samples_per_hour": 3600 * count / wall,
            "median_shard_s": statistics.median(s.seconds for s in stats), "fastest_shard_s": first,
            "samples_per_hour_warm": 3600 * workers * 16 / statistics.median(s.seconds for s in stats)}


def rendered_points() -> np.ndarray:
    """World xyz of every camera pixel of one three-camera scene of six objects, cropped as the generator does."""
    from sugar_envs.fusion import crop_mask
    from sugar_envs.scenes.catalogue import load_catalogue
    from sugar_envs.scenes.generate import camera_eyes, crop_box, draw_objects, look_at, render_stage, transformed_mesh
    from sugar_envs.scenes.simulate import settled_poses

    rng = np.random.default_rng(0)
    objects = draw_objects(load_catalogue("default").split("train"), 6, rng)
    poses = settled_poses(objects, rng, 300, np.zeros(2))
    low, high = crop_box([transformed_mesh(o, p) for o, p in zip(objects, poses, strict=True)], 0.05)
    target = np.array([*(low[:2] + high[:2]) / 2, 0.03])
    cameras = [look_at(eye, target) for eye in camera_eyes(3, target, rng, (0.55, 0.95))]
    rendered = render_stage(128).render(objects, poses, cameras)
    return rendered.xyz[crop_mask(rendered.xyz, low, high)]


def open3d_first_indices(xyz: np.ndarray, voxel: float) -> np.ndarray:
    """The first point of each voxel through open3d's ``voxel_down_sample_and_trace`` (same voxel grid)."""
    import open3d

    cloud = open3d.geometry.PointCloud(open3d.utility.Vector3dVector(xyz.astype(np.float64)))
    low = np.floor(xyz.min(axis=0) / voxel) * voxel
    _, _, members = cloud.voxel_down_sample_and_trace(voxel, low, xyz.max(axis=0) + voxel)
    return np.sort([min(m) for m in members])


def measure_voxels(repeats: int) -> dict:
    """Seconds per voxel selection of one scene's camera points: packed numpy keys (what the fusion uses) against
    open3d, alternated; and whether they keep the same points."""
    from sugar_envs.fusion import voxel_first_indices

    xyz = rendered_points()
    seconds = {"numpy": [], "open3d": []}
    for _ in range(repeats):
        for name, pick in (("numpy", voxel_first_indices), ("open3d", open3d_first_indices)):
            start = time.perf_counter()
            pick(xyz, 0.005)
            seconds[name].append(time.perf_counter() - start)
    same = bool(np.array_equal(voxel_first_indices(xyz, 0.005), open3d_first_indices(xyz, 0.005)))
    return {"points": len(xyz), "numpy_s": statistics.median(seconds["numpy"]),
            "open3d_s": statistics.median(seconds["open3d"]), "same_points": same}


def library_costs(cache_arg: str | None, catalogue: str, library_size: int) -> list[dict]:
    from sugar_envs.scenes.catalogue import load_catalogue

    report = read_report(report_path(cache_arg, catalogue, library_size), load_catalogue(catalogue).objects)
    groups: dict[str, list[dict]] = {}
    for record in report.values():
        source = "pybullet blobs" if record["category"] == "blob" else (
            "pybullet named" if record["source"] == "pybullet" else record["source"])
        groups.setdefault(source, []).append(record)
    groups = {source: [r for r in records if r.get("library_computed")] for source, records in groups.items()}
    return [{"source": source, "objects": len(records),
             "median_library_s": statistics.median(r["library_seconds"] for r in records),
             "mean_grasps": statistics.mean(r["grasps"] for r in records)}
            for source, records in sorted(groups.items()) if records]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--samples", type=int, default=30, help="timed samples per variant")
    parser.add_argument("--warmup", type=int, default=3, help="untimed samples per variant first")
    parser.add_argument("--corpus-samples", type=int, default=128, help="samples of the two-worker corpus run")
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--grasp-cache", default=None, help="grasp library folder (default $SUGAR_CACHE/grasps)")
    parser.add_argument("--out", default="outputs/bench/scene_throughput.json")
    args = parser.parse_args()
    cache = grasp_folder(args.grasp_cache)
    rows = [measure_variant(name, fields, args.samples, args.warmup, cache) for name, fields in VARIANTS]
    print(f"{'variant':<30} {'median s':>9} {'mean s':>8} {'samples/h/core':>15} {'libraries made':>15}")
    for row in rows:
        print(f"{row['variant']:<30} {row['median_s']:>9.3f} {row['mean_s']:>8.3f} "
              f"{row['samples_per_hour_one_core']:>15.0f} {row['libraries_made']:>15}")
    voxels = measure_voxels(20)
    print(f"\nvoxel selection of {voxels['points']} camera points: numpy {1000 * voxels['numpy_s']:.1f} ms, "
          f"open3d {1000 * voxels['open3d_s']:.1f} ms, same points: {voxels['same_points']}")
    corpus = measure_corpus(args.corpus_samples, args.workers, cache)
    print(f"\ncorpus run (default mix, mixed cameras): {corpus['samples']} samples with {corpus['workers']} workers "
          f"in {corpus['wall_s']:.1f} s = {corpus['samples_per_hour']:.0f} samples/h (start-up included), "
          f"{corpus['samples_per_hour_warm']:.0f} samples/h from the median shard")
    libraries = library_costs(args.grasp_cache, "default", SceneOptions().grasp_library_size)
    if libraries:
        print(f"\n{'grasp library source':<22} {'objects':>7} {'median s/object':>16} {'mean grasps':>12}")
        for row in libraries:
            print(f"{row['source']:<22} {row['objects']:>7} {row['median_library_s']:>16.2f} "
                  f"{row['mean_grasps']:>12.0f}")
    write_json_atomic(Path(args.out), {"machine": platform.processor() or platform.machine(), "variants": rows,
                                       "corpus": corpus, "voxels": voxels,
                                       "grasp_libraries": libraries})
    print(f"\nwrote {args.out}")


if __name__ == "__main__":
    main()
