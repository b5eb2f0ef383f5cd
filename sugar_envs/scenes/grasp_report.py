"""``sugar-bc grasps``: compute every catalogue object's grasp library once, verify a sample of each by a simulated
close-and-lift, and write a report that every corpus made afterwards records in its catalogue manifest.

Libraries land in the grasp cache (``$SUGAR_CACHE/grasps`` by default), so the scene generator never pays for
them. The report is written as JSON lines while it runs (one object per line), so an interrupted run resumes
where it stopped.
"""

from __future__ import annotations

import hashlib
import json
import multiprocessing
import os
import time
from collections import defaultdict
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from sugar_envs.cache import cache_dir
from sugar_envs.observation import is_int
from sugar_envs.scenes.catalogue import CATALOGUES, CatalogueObject, load_catalogue


@dataclass(frozen=True)
class GraspsConfig:
    """Compute and verify the grasp library of every object of a catalogue (``sugar-bc grasps``)."""

    catalogue: str = "default"
    """``default`` (primitives + pybullet objects), ``primitives`` or ``libero`` (default + LIBERO objects)."""
    library_size: int = 500
    """Grasps sampled per object (the scene generator's ``--grasp-library-size`` must match to reuse them)."""
    verify: int = 8
    """Grasps per object tested by a simulated close-and-lift (0: none)."""
    workers: int = 1
    """Worker processes."""
    grasp_cache: str | None = None
    """Folder of the grasp libraries (default: $SUGAR_CACHE/grasps)."""

    def __post_init__(self) -> None:
        if self.catalogue not in CATALOGUES:
            raise ValueError(f"catalogue must be one of {CATALOGUES}, got {self.catalogue!r}")
        for name, low in (("library_size", 1), ("verify", 0), ("workers", 1)):
            value = getattr(self, name)
            if not (is_int(value) and value >= low):
                raise ValueError(f"{name} must be an int >= {low}, got {value!r}")


def grasp_folder(grasp_cache: str | Path | None) -> Path:
    return Path(grasp_cache) if grasp_cache else cache_dir() / "grasps"


def report_path(grasp_cache: str | Path | None, catalogue: str, library_size: int) -> Path:
    """Where the report of this catalogue name and library size lives."""
    return grasp_folder(grasp_cache) / f"report-{catalogue}-{library_size}.jsonl"


def object_digest(obj: CatalogueObject) -> str:
    """Hash of an object's manifest entry: a report line counts only for the object it was made for."""
    return hashlib.sha256(json.dumps(obj.manifest(), sort_keys=True).encode()).hexdigest()[:16]


def read_report(path: Path, objects=None) -> dict[str, dict]:
    """Object key -> its report line (a half-written last line from a kill is ignored; with ``objects``, only lines
    made for those objects as they are now)."""
    current = {o.key: object_digest(o) for o in objects} if objects is not None else None
    records = {}
    if path.exists():
        for line in path.read_text().splitlines():
            try:
                record = json.loads(line)
            except json.JSONDecodeError:
                continue
            if current is None or current.get(record["key"]) == record.get("object_digest"):
                records[record["key"]] = record
    return records


def check_object(job) -> dict:
    """Library and lift check of one object (runs in a worker)."""
    obj, library_size, verify, folder = job
    from sugar_envs.scenes.generate import library_seed, object_mesh
    from sugar_envs.scenes.grasps import grasp_library, library_path

    mesh, seed = object_mesh(obj), library_seed(obj.key)
    computed = not library_path(obj.key, mesh, library_size, seed, cache=folder).exists()
    start = time.perf_counter()
    library = grasp_library(obj.key, mesh, library_size, seed, cache=folder)
    library_seconds = time.perf_counter() - start
    record = {"key": obj.key, "object_digest": object_digest(obj), "source": obj.source, "category": obj.category,
              "split": obj.split, "grasps": len(library), "library_seconds": round(library_seconds, 3),
              "library_computed": computed}
    if verify:
        from sugar_envs.scenes.grasp_check import verify_library

        start = time.perf_counter()
        record["verified"] = verify_library(obj, library, verify, library_seed(obj.key))
        record["verify_seconds"] = round(time.perf_counter() - start, 3)
    return record


def run_grasps(config: GraspsConfig, progress: bool = True) -> dict[str, dict]:
    """Compute and verify every object's library; returns the report (object key -> record)."""
    from tqdm import tqdm

    folder = grasp_folder(config.grasp_cache)
    folder.mkdir(parents=True, exist_ok=True)
    path = report_path(config.grasp_cache, config.catalogue, config.library_size)
    objects = load_catalogue(config.catalogue).objects
    done = read_report(path, objects)
    todo: list[CatalogueObject] = [o for o in objects
                                   if o.key not in done or ("verified" not in done[o.key] and config.verify)]
    jobs = [(obj, config.library_size, config.verify, folder) for obj in todo]
    with open(path, "a") as report, tqdm(total=len(objects), initial=len(objects) - len(todo), unit="object",
                                         desc="grasps", disable=not progress) as bar:
        def record(line: dict) -> None:
            report.write(json.dumps(line) + "\n")
            report.flush()
            done[line["key"]] = line
            bar.update(1)

        if config.workers == 1:
            for job in jobs:
                record(check_object(job))
        else:
            os.environ.setdefault("OMP_NUM_THREADS", "1")
            with multiprocessing.get_context("spawn").Pool(config.workers) as pool:
                for line in pool.imap_unordered(check_object, jobs, chunksize=4):
                    record(line)
    return done


def summary_by_source(report: dict[str, dict]) -> str:
    """A table per source: objects, objects without grasps, grasps found, lift rate of the verified sample."""
    groups: dict[str, list[dict]] = defaultdict(list)
    for record in report.values():
        group = record["source"] if record["category"] != "blob" else "pybullet blobs"
        groups[group if group != "pybullet" else "pybullet named"].append(record)  # libero stays its own
    lines = [f"{'source':<16} {'objects':>7} {'no grasp':>8} {'grasps/object':>13} {'lifted':>14} "
             f"{'s/object':>8}"]  # seconds of the libraries this report computed (not read from the cache)
    for name in sorted(groups):
        records = groups[name]
        tested = sum(r.get("verified", {}).get("tested", 0) for r in records)
        lifted = sum(r.get("verified", {}).get("lifted", 0) for r in records)
        rate = f"{lifted}/{tested} {100 * lifted / tested:.0f}%" if tested else "not verified"
        computed = [r["library_seconds"] for r in records if r.get("library_computed")]
        seconds = f"{np.median(computed):>8.2f}" if computed else f"{'cached':>8}"
        lines.append(f"{name:<16} {len(records):>7} {sum(r['grasps'] == 0 for r in records):>8} "
                     f"{np.mean([r['grasps'] for r in records]):>13.0f} {rate:>14} {seconds}")
    return "\n".join(lines)


def manifest_with_report(manifest: list[dict], grasp_cache, catalogue: str, library_size: int) -> list[dict]:
    """The catalogue manifest with each object's grasp count and verified lift rate, where a report exists."""
    report = read_report(report_path(grasp_cache, catalogue, library_size), load_catalogue(catalogue).objects)
    out = []
    for entry in manifest:
        record = report.get(entry["key"])
        extra = {"grasps": record["grasps"], "grasps_verified": record.get("verified")} if record else {}
        out.append({**entry, **extra})
    return out
