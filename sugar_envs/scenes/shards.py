"""The corpus on disk: a folder of HDF5 shards with a format version, and the reader that needs no simulator.

Layout of a corpus folder::

    corpus.json          format, version, generator options, seed, count, shard size, catalogue name and hash,
                         package version, commit
    catalogue.json       the manifest of every object the generator could draw
    shards/shard-00000.h5 ...   samples [k * shard_size, (k + 1) * shard_size)

A shard holds, for its S samples of N points: ``points`` (S, N, 6) float16 (xyz in metres: 0.5 mm steps below
1 m; rgb in [0, 1]), ``instance_id`` (S, N) uint8, ``grasp_index`` (S, N) int32 (-1: no grasp) into
``grasp_poses`` (G, 4, 4) float32 and ``grasp_widths`` (G,), ``grasp_offsets`` (S + 1,) where sample s's grasps
start, and ``metadata`` (S,) JSON: objects, expressions, caption, camera poses, kind, split, index, seed.
Shards are written to a temporary file and renamed, so a shard on disk is complete or absent.
"""

from __future__ import annotations

import json
import os
from collections.abc import Iterator
from pathlib import Path

import numpy as np

FORMAT = "sugar-scenes"
FORMAT_VERSION = 1
CORPUS_FILE = "corpus.json"
CATALOGUE_FILE = "catalogue.json"
SHARD_DIR = "shards"


class CorpusError(ValueError):
    """A folder or file that is not a readable corpus of this format."""


def shard_name(shard: int) -> str:
    return f"shard-{shard:05d}.h5"


def shard_path(root: Path, shard: int) -> Path:
    return Path(root) / SHARD_DIR / shard_name(shard)


def pack_grasps(samples: list[dict]) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Per-point grasps as an index into one table of distinct (pose, width) rows per sample: index (S, N),
    poses (G, 4, 4), widths (G,), offsets (S + 1,)."""
    indices, tables, offsets = [], [], [0]
    for sample in samples:
        grasps = sample["grasps"]
        valid = grasps["valid"]
        index = np.full(len(valid), -1, np.int32)
        rows = np.concatenate([grasps["pose"][valid].reshape(-1, 16), grasps["width"][valid, None]], axis=1)
        table, inverse = np.unique(rows, axis=0, return_inverse=True)
        index[valid] = offsets[-1] + inverse.reshape(-1)
        tables.append(table.astype(np.float32))
        offsets.append(offsets[-1] + len(table))
        indices.append(index)
    table = np.concatenate(tables)
    return np.stack(indices), table[:, :16].reshape(-1, 4, 4), table[:, 16], np.asarray(offsets, np.int64)


def metadata_of(sample: dict) -> str:
    return json.dumps({
        "objects": sample["objects"], "expressions": [list(e) for e in sample["expressions"]],
        "caption": sample["caption"], "camera_poses": np.asarray(sample["camera_poses"]).tolist(),
        "kind": sample["kind"], "split": sample["split"], "index": sample["index"], "seed": sample["seed"],
        "attempt": sample.get("attempt", 0),
    })


def write_shard(path: Path, shard: int, first_index: int, samples: list[dict]) -> None:
    """Write ``samples`` as one shard, atomically (temporary file in the same folder, then rename)."""
    import h5py

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    temporary = path.with_name(f".{path.name}.tmp-{os.getpid()}")
    grasp_index, grasp_poses, grasp_widths, grasp_offsets = pack_grasps(samples)
    try:
        with h5py.File(temporary, "w") as file:
            file.attrs.update(format=FORMAT, format_version=FORMAT_VERSION, shard=shard, first_index=first_index,
                              count=len(samples))
            file.create_dataset("points", data=np.stack([s["points"] for s in samples]).astype(np.float16),
                                compression="lzf")
            file.create_dataset("instance_id", data=np.stack([s["instance_id"] for s in samples]).astype(np.uint8),
                                compression="lzf")
            file.create_dataset("grasp_index", data=grasp_index, compression="lzf")
            file.create_dataset("grasp_poses", data=grasp_poses)
            file.create_dataset("grasp_widths", data=grasp_widths)
            file.create_dataset("grasp_offsets", data=grasp_offsets)
            file.create_dataset("metadata", data=[metadata_of(s) for s in samples], dtype=h5py.string_dtype())
        os.replace(temporary, path)
    finally:
        temporary.unlink(missing_ok=True)


def shard_is_complete(path: Path, shard: int, count: int) -> bool:
    """Whether ``path`` is a readable shard ``shard`` of ``count`` samples (a resumed run skips it)."""
    try:
        with _open_shard(path) as file:
            return int(file.attrs["shard"]) == shard and int(file.attrs["count"]) == count
    except CorpusError:
        return False


def _open_shard(path: Path):
    import h5py

    try:
        file = h5py.File(path, "r")
    except OSError as error:
        raise CorpusError(f"{path}: not a readable shard (truncated, or not an HDF5 file): {error}") from None
    try:
        if file.attrs.get("format") != FORMAT:
            raise CorpusError(f"{path}: not a {FORMAT} shard (format {file.attrs.get('format')!r})")
        if int(file.attrs.get("format_version", -1)) != FORMAT_VERSION:
            raise CorpusError(f"{path}: shard format version {file.attrs.get('format_version')} is not the "
                              f"version {FORMAT_VERSION} this package reads")
        missing = [k for k in ("points", "instance_id", "grasp_index", "grasp_poses", "grasp_widths",
                               "grasp_offsets", "metadata") if k not in file]
        if missing:
            raise CorpusError(f"{path}: shard lacks {missing}")
    except CorpusError:
        file.close()
        raise
    return file


def read_corpus_info(root: Path) -> dict:
    """The ``corpus.json`` of a corpus folder; a clear error for anything else."""
    path = Path(root) / CORPUS_FILE
    if not path.exists():
        raise CorpusError(f"{root}: no {CORPUS_FILE} (not a corpus made by `sugar-bc scenes`)")
    try:
        info = json.loads(path.read_text())
    except json.JSONDecodeError as error:
        raise CorpusError(f"{path}: not valid JSON ({error})") from None
    if info.get("format") != FORMAT:
        raise CorpusError(f"{path}: not a {FORMAT} corpus (format {info.get('format')!r})")
    if info.get("format_version") != FORMAT_VERSION:
        raise CorpusError(f"{path}: corpus format version {info.get('format_version')} is not the version "
                          f"{FORMAT_VERSION} this package reads")
    return info


def read_shard(path: Path) -> Iterator[dict]:
    """Every sample of one shard, as the generator made it (points back in float32)."""
    with _open_shard(path) as file:
        try:
            count = int(file.attrs["count"])
            points = file["points"][()].astype(np.float32)
            instance_id = file["instance_id"][()].astype(np.int32)
            grasp_index = file["grasp_index"][()]
            grasp_poses = file["grasp_poses"][()]
            grasp_widths = file["grasp_widths"][()]
            metadata = [m.decode() if isinstance(m, bytes) else m for m in file["metadata"][()]]
        except (OSError, KeyError) as error:
            raise CorpusError(f"{path}: damaged shard ({error})") from None
    if not (len(points) == len(instance_id) == len(grasp_index) == len(metadata) == count):
        raise CorpusError(f"{path}: shard holds inconsistent sample counts")
    identity = np.eye(4, dtype=np.float32)
    for s in range(count):
        meta = json.loads(metadata[s])
        valid = grasp_index[s] >= 0
        pose = np.tile(identity, (len(valid), 1, 1))
        pose[valid] = grasp_poses[grasp_index[s][valid]]
        width = np.zeros(len(valid), np.float32)
        width[valid] = grasp_widths[grasp_index[s][valid]]
        yield {
            "points": points[s], "instance_id": instance_id[s], "objects": meta["objects"],
            "expressions": [(text, int(instance)) for text, instance in meta["expressions"]],
            "grasps": {"valid": valid, "pose": pose, "width": width}, "caption": meta["caption"],
            "camera_poses": np.asarray(meta["camera_poses"], np.float32), "kind": meta["kind"],
            "split": meta["split"], "index": meta["index"], "seed": meta["seed"], "attempt": meta["attempt"],
        }


def read_samples(root: Path | str) -> Iterator[dict]:
    """Every sample of the corpus in ``root``, in index order, one at a time (no simulator needed).

    Each is a dict: ``points`` (N, 6) float32, ``instance_id`` (N,) int32 (0 = table), ``objects`` (dicts with
    ``instance_id``, ``category``, ``colour``, ``description``s, ...), ``expressions`` [(text, instance_id)],
    ``grasps`` {``valid`` (N,) bool, ``pose`` (N, 4, 4) float32, ``width`` (N,) m}, ``split``, ``kind`` and more
    (``sugar_envs.scenes.generate``). Raises ``CorpusError`` naming the file for a missing, truncated or foreign
    shard."""
    root = Path(root)
    info = read_corpus_info(root)
    shard_size, count = int(info["shard_size"]), int(info["count"])
    for shard in range(-(-count // shard_size)):
        path = shard_path(root, shard)
        if not path.exists():
            raise CorpusError(f"{path}: missing shard (the corpus is unfinished: re-run `sugar-bc scenes` with the "
                              f"same options to complete it)")
        yield from read_shard(path)
