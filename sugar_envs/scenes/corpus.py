"""``sugar-bc scenes``: make a corpus of samples in shards, resumable, locked, the same for any worker count.

Sample ``i`` depends only on ``(options, seed, i)`` (``generate.make_sample``), and shard ``k`` holds samples
``[k * shard_size, (k + 1) * shard_size)``, so a shard's content does not depend on which worker made it or when.
A re-run with the same options skips the shards on disk and makes the rest: Ctrl-C or a kill loses at most the
shards in progress. A second writer on the same folder is refused while the first holds its lock.
"""

from __future__ import annotations

import fcntl
import json
import multiprocessing
import os
import subprocess
import time
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Annotated

import numpy as np
import tyro

from sugar_envs.files import write_json_atomic
from sugar_envs.observation import is_int
from sugar_envs.scenes.catalogue import load_catalogue
from sugar_envs.scenes.generate import SceneOptions, make_sample
from sugar_envs.scenes.grasp_report import manifest_with_report
from sugar_envs.scenes.shards import (
    CATALOGUE_FILE,
    CORPUS_FILE,
    FORMAT,
    FORMAT_VERSION,
    SHARD_DIR,
    CorpusError,
    shard_is_complete,
    shard_path,
    write_shard,
)

LOCK_FILE = ".lock"
RESUME_KEYS = ("format", "format_version", "options", "seed", "count", "shard_size", "catalogue")
"""What a re-run must agree on with the corpus on disk (package version and commit may differ: they are noted)."""


@dataclass(frozen=True)
class ScenesConfig:
    """Make a pre-training corpus of generated scenes (``sugar-bc scenes``)."""

    out: str
    """Corpus folder (made if missing; a re-run with the same options completes it)."""
    scene: Annotated[SceneOptions, tyro.conf.arg(name="")]
    count: int = 1000
    """Number of samples."""
    seed: int = 0
    """Corpus seed: sample i depends only on (options, seed, i)."""
    workers: int = 1
    """Worker processes (the result is the same for any count)."""
    shard_size: int = 64
    """Samples per shard file (the unit of resuming)."""
    grasp_cache: str | None = None
    """Folder of the per-object grasp libraries (default: $SUGAR_CACHE/grasps, shared by every corpus)."""

    def __post_init__(self) -> None:
        for name in ("count", "workers", "shard_size"):
            value = getattr(self, name)
            if not (is_int(value) and value >= 1):
                raise ValueError(f"{name} must be an int >= 1, got {value!r}")
        if not is_int(self.seed) or self.seed < 0:
            raise ValueError(f"seed must be an int >= 0, got {self.seed!r}")


@dataclass
class ShardStats:
    """What one finished shard reports back for the summary."""

    shard: int
    samples: int
    seconds: float
    objects: int
    expressions: int
    grasp_points: int
    points: int


def package_version() -> str:
    from importlib.metadata import PackageNotFoundError, version

    try:
        return version("sugar-bench")
    except PackageNotFoundError:
        return "unknown"


def source_commit() -> str:
    """The git commit of this package's source, or ``unknown`` outside a checkout."""
    try:
        return subprocess.run(["git", "rev-parse", "HEAD"], cwd=Path(__file__).parent, capture_output=True,
                              text=True, timeout=10, check=True).stdout.strip()
    except (OSError, subprocess.SubprocessError):
        return "unknown"


def corpus_info(options: SceneOptions, seed: int, count: int, shard_size: int) -> dict:
    catalogue = load_catalogue(options.catalogue)
    return {"format": FORMAT, "format_version": FORMAT_VERSION, "options": options.to_dict(), "seed": seed,
            "count": count, "shard_size": shard_size, "catalogue": {"name": catalogue.name,
                                                                   "digest": catalogue.digest()},
            "package_version": package_version(), "commit": source_commit()}


@contextmanager
def writer_lock(root: Path):
    """Hold ``root/.lock`` for the duration; a second writer gets a clear error instead of a mixed corpus."""
    root.mkdir(parents=True, exist_ok=True)
    handle = open(root / LOCK_FILE, "a+")  # noqa: SIM115 (held until the generator finishes)
    try:
        fcntl.flock(handle, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        handle.seek(0)
        holder = handle.read().strip() or "unknown"
        handle.close()
        raise CorpusError(f"{root} is being written by another process (pid {holder}); wait for it or stop "
                          f"it") from None
    handle.seek(0)
    handle.truncate()
    handle.write(str(os.getpid()))
    handle.flush()
    try:
        yield
    finally:
        fcntl.flock(handle, fcntl.LOCK_UN)
        handle.close()


def prepare_folder(root: Path, info: dict, grasp_cache: Path | None = None) -> None:
    """Write the corpus metadata, or check that the corpus already there was made with the same options; then
    (re)write the catalogue manifest with the latest grasp report (``sugar-bc grasps`` may have run since)."""
    path = root / CORPUS_FILE
    if path.exists():
        existing = json.loads(path.read_text())
        differing = [k for k in RESUME_KEYS if existing.get(k) != info.get(k)]
        if differing:
            details = "; ".join(f"{k}: on disk {existing.get(k)!r}, now {info.get(k)!r}" for k in differing)
            raise CorpusError(f"{root} holds a corpus made with other settings ({details}); use another --out")
    elif {p.name for p in root.iterdir()} - {LOCK_FILE}:
        raise CorpusError(f"{root} is not empty and holds no corpus; use an empty or new folder")
    else:
        write_json_atomic(path, info)
    options = info["options"]
    manifest = manifest_with_report(load_catalogue(options["catalogue"]).manifest(), grasp_cache,
                                    options["catalogue"], options["grasp_library_size"])
    write_json_atomic(root / CATALOGUE_FILE, manifest)


def remove_stale_temporaries(root: Path) -> None:
    for stale in (root / SHARD_DIR).glob(".*.tmp-*") if (root / SHARD_DIR).is_dir() else []:
        stale.unlink(missing_ok=True)


def shard_range(shard: int, shard_size: int, count: int) -> range:
    return range(shard * shard_size, min((shard + 1) * shard_size, count))


def make_shard(root: Path, options: SceneOptions, seed: int, shard: int, indices: range,
               grasp_cache: Path | None) -> ShardStats:
    start = time.perf_counter()
    samples = [make_sample(options, seed, i, grasp_cache=grasp_cache) for i in indices]
    write_shard(shard_path(root, shard), shard, indices.start, samples)
    return ShardStats(
        shard=shard, samples=len(samples), seconds=time.perf_counter() - start,
        objects=sum(len(s["objects"]) for s in samples), expressions=sum(len(s["expressions"]) for s in samples),
        grasp_points=int(sum(s["grasps"]["valid"].sum() for s in samples)),
        points=sum(len(s["points"]) for s in samples))


def _make_shard_job(job) -> ShardStats:
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    return make_shard(*job)


def generate_corpus(root: Path | str, options: SceneOptions, *, seed: int, count: int, workers: int = 1,
                    shard_size: int = 64, grasp_cache: Path | None = None, progress: bool = True) -> list[ShardStats]:
    """Make (or complete) the corpus in ``root``; returns the stats of the shards made by this call."""
    if not (isinstance(count, int) and count >= 1):
        raise ValueError(f"count must be an int >= 1, got {count!r}")
    if not (isinstance(workers, int) and workers >= 1):
        raise ValueError(f"workers must be an int >= 1, got {workers!r}")
    if not (isinstance(shard_size, int) and shard_size >= 1):
        raise ValueError(f"shard_size must be an int >= 1, got {shard_size!r}")
    root = Path(root)
    info = corpus_info(options, seed, count, shard_size)
    with writer_lock(root):
        prepare_folder(root, info, grasp_cache)
        remove_stale_temporaries(root)
        shards = range(-(-count // shard_size))
        todo = [k for k in shards
                if not shard_is_complete(shard_path(root, k), k, len(shard_range(k, shard_size, count)))]
        for k in todo:
            if shard_path(root, k).exists():
                print(f"warning: {shard_path(root, k)} is unreadable or incomplete; making it again")
        jobs = [(root, options, seed, k, shard_range(k, shard_size, count), grasp_cache) for k in todo]
        done = count - sum(len(job[4]) for job in jobs)
        return _run(jobs, workers, done, count, progress)


def _run(jobs: list, workers: int, done: int, count: int, progress: bool) -> list[ShardStats]:
    from tqdm import tqdm

    stats: list[ShardStats] = []
    with tqdm(total=count, initial=done, unit="sample", disable=not progress, desc="scenes") as bar:
        if workers == 1 or len(jobs) <= 1:
            for job in jobs:
                stats.append(make_shard(*job))
                bar.update(stats[-1].samples)
            return stats
        # SAPIEN's render device does not survive a fork: workers start fresh interpreters
        context = multiprocessing.get_context("spawn")
        with context.Pool(min(workers, len(jobs))) as pool:
            for result in pool.imap_unordered(_make_shard_job, jobs):
                stats.append(result)
                bar.update(result.samples)
    return stats


def summary_rows(stats: list[ShardStats]) -> list[tuple[str, str]]:
    samples = sum(s.samples for s in stats)
    if not samples:
        return [("samples made", "0 (the corpus was already complete)")]
    seconds = sum(s.seconds for s in stats)
    return [
        ("samples made", str(samples)),
        ("objects per sample", f"{sum(s.objects for s in stats) / samples:.2f}"),
        ("expressions per sample", f"{sum(s.expressions for s in stats) / samples:.2f}"),
        ("points with a grasp", f"{100 * sum(s.grasp_points for s in stats) / sum(s.points for s in stats):.1f}%"),
        ("worker seconds per sample", f"{seconds / samples:.3f}"),
        ("median shard seconds", f"{np.median([s.seconds for s in stats]):.1f}"),
    ]
