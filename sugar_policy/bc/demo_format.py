"""The demonstration format: one HDF5 file per task, ``<task_id>.h5`` (no simulator import here).

File attributes: ``format`` (``FORMAT_NAME``), ``format_version``, ``task_id``, ``task_version``, ``env_options``
(JSON of the keystep env's ``EnvOptions``; files whose JSON lacks newer fields read them as their defaults),
``package_version``, ``git_commit``,
``created`` (UTC ISO time). One group per episode under ``episodes/``, named ``seed_<seed>``:

==================  ==================  ========  =========================================================
dataset             shape               dtype     meaning
==================  ==================  ========  =========================================================
``xyz``             (T + 1, N, 3)       float16   fused cloud at keysteps 0..T (world frame, m)
``rgb``             (T + 1, N, 3)       uint8     colours (0..255)
``instance_id``     (T + 1, N)          int16     per-point entity ids
``gripper``         (T + 1, 8)          float32   gripper state at each keystep: tool pose (7) + open (1)
``actions``         (T, 8)              float32   the keystep actions; ``actions[t]`` was taken at keystep t
==================  ==================  ========  =========================================================

Episode attributes: ``seed``, ``variation``, ``success``, ``instruction`` (the one shown at collection),
``instruction_index`` (its paraphrase index), ``instructions`` (JSON list of every paraphrase).

Writing never loses data: each finished episode first goes to its own part file in ``.<task_id>.parts/``
(written under a temporary name, then renamed); ``consolidate`` merges the main file and the parts into a new
temporary file and moves it into place. A lock file refuses a second writer.
"""

from __future__ import annotations

import fcntl
import json
import os
from collections.abc import Iterator
from dataclasses import dataclass
from datetime import datetime, timezone
from pathlib import Path

import h5py
import numpy as np

from sugar_envs.options import EnvOptions

FORMAT_NAME = "sugar-bench-demos"
FORMAT_VERSION = 1
EPISODE_DATASETS = ("xyz", "rgb", "instance_id", "gripper", "actions")
FILE_ATTRS = ("format", "format_version", "task_id", "task_version", "env_options", "package_version",
              "git_commit", "created")
COMPRESSION = dict(compression="gzip", compression_opts=4, shuffle=True)


class DemoFormatError(ValueError):
    """A demo file that is corrupt, truncated, of another format, or does not match what was asked for."""


@dataclass(frozen=True)
class Episode:
    """One recorded expert episode, in memory."""

    seed: int
    variation: int
    instruction: str
    instruction_index: int
    instructions: tuple[str, ...]
    xyz: np.ndarray
    rgb: np.ndarray
    instance_id: np.ndarray
    gripper: np.ndarray
    actions: np.ndarray
    success: bool = True

    @property
    def num_keysteps(self) -> int:
        return len(self.actions)

    def validate(self) -> None:
        steps = self.num_keysteps
        n = self.xyz.shape[1] if self.xyz.ndim == 3 else -1
        expected = {"xyz": (steps + 1, n, 3), "rgb": (steps + 1, n, 3), "instance_id": (steps + 1, n),
                    "gripper": (steps + 1, 8), "actions": (steps, 8)}
        for name, shape in expected.items():
            if getattr(self, name).shape != shape:
                raise DemoFormatError(f"episode seed {self.seed}: {name} has shape {getattr(self, name).shape}, "
                                      f"expected {shape}")
        if steps < 1:
            raise DemoFormatError(f"episode seed {self.seed} has no keysteps")


def demo_path(directory: str | Path, task_id: str) -> Path:
    return Path(directory) / f"{task_id}.h5"


def parts_dir(directory: str | Path, task_id: str) -> Path:
    return Path(directory) / f".{task_id}.parts"


def file_metadata(task_id: str, env_options: EnvOptions, package_version: str, git_commit: str) -> dict:
    return {
        "format": FORMAT_NAME, "format_version": FORMAT_VERSION, "task_id": task_id,
        "task_version": int(task_id.rsplit("-v", 1)[1]),
        "env_options": json.dumps(env_options.to_dict(), sort_keys=True),
        "package_version": package_version, "git_commit": git_commit,
        "created": datetime.now(timezone.utc).isoformat(timespec="seconds"),
    }


def _write_episode(group: h5py.Group, episode: Episode) -> None:
    if episode.instance_id.size and (episode.instance_id.max() > np.iinfo(np.int16).max
                                     or episode.instance_id.min() < 0):
        raise DemoFormatError(f"episode seed {episode.seed}: instance ids outside int16")
    group.create_dataset("xyz", data=episode.xyz.astype(np.float16), **COMPRESSION)
    group.create_dataset("rgb", data=episode.rgb.astype(np.uint8), **COMPRESSION)
    group.create_dataset("instance_id", data=episode.instance_id.astype(np.int16), **COMPRESSION)
    group.create_dataset("gripper", data=episode.gripper.astype(np.float32))
    group.create_dataset("actions", data=episode.actions.astype(np.float32))
    group.attrs.update(seed=episode.seed, variation=episode.variation, success=episode.success,
                       instruction=episode.instruction, instruction_index=episode.instruction_index,
                       instructions=json.dumps(list(episode.instructions)))


def _read_episode(group: h5py.Group) -> Episode:
    try:
        attrs = group.attrs
        return Episode(
            seed=int(attrs["seed"]), variation=int(attrs["variation"]), success=bool(attrs["success"]),
            instruction=str(attrs["instruction"]), instruction_index=int(attrs["instruction_index"]),
            instructions=tuple(json.loads(attrs["instructions"])),
            **{name: group[name][()] for name in EPISODE_DATASETS},
        )
    except (KeyError, OSError, ValueError) as error:
        raise DemoFormatError(f"episode {group.name} is incomplete or corrupt: {error}") from error


def _fsync_replace(tmp: Path, final: Path) -> None:
    with open(tmp, "rb") as handle:
        os.fsync(handle.fileno())
    os.replace(tmp, final)


def write_part(directory: str | Path, task_id: str, metadata: dict, episode: Episode) -> Path:
    """Write one finished episode as its own small file (atomically); returns its path."""
    episode.validate()
    folder = parts_dir(directory, task_id)
    folder.mkdir(parents=True, exist_ok=True)
    final = folder / f"seed_{episode.seed}.h5"
    tmp = folder / f".seed_{episode.seed}.h5.tmp{os.getpid()}"
    try:
        with h5py.File(tmp, "w") as handle:
            handle.attrs.update(metadata)
            _write_episode(handle.create_group("episodes").create_group(f"seed_{episode.seed}"), episode)
        _fsync_replace(tmp, final)
    finally:
        tmp.unlink(missing_ok=True)
    return final


class DemoFile:
    """Read access to a demo file, checked on open: ``DemoFile(path, task_id=..., env_options=...)``."""

    def __init__(self, path: str | Path, task_id: str | None = None, env_options: EnvOptions | None = None):
        self.path = Path(path)
        if not self.path.exists():
            raise FileNotFoundError(f"no demo file {self.path}")
        try:
            self._handle = h5py.File(self.path, "r")
        except OSError as error:
            raise DemoFormatError(f"{self.path} is not a readable HDF5 file (truncated or corrupt?): {error}") \
                from error
        try:
            self.metadata = self._check_metadata(task_id, env_options)
            self.seeds = sorted(int(name.split("_", 1)[1]) for name in self._handle["episodes"])
        except (DemoFormatError, KeyError, OSError) as error:
            self._handle.close()
            if isinstance(error, DemoFormatError):
                raise
            raise DemoFormatError(f"{self.path}: corrupt demo file: {error}") from error

    def _check_metadata(self, task_id: str | None, env_options: EnvOptions | None) -> dict:
        attrs = self._handle.attrs
        missing = [key for key in FILE_ATTRS if key not in attrs]
        if missing or attrs.get("format") != FORMAT_NAME:
            raise DemoFormatError(f"{self.path} is not a {FORMAT_NAME} file (missing attributes {missing})")
        if int(attrs["format_version"]) != FORMAT_VERSION:
            raise DemoFormatError(f"{self.path} has format version {attrs['format_version']}, this code reads "
                                  f"{FORMAT_VERSION}")
        metadata = {key: attrs[key] for key in FILE_ATTRS}
        try:
            self.env_options = EnvOptions.from_dict(json.loads(metadata["env_options"]))
        except (ValueError, TypeError) as error:
            raise DemoFormatError(f"{self.path}: unreadable env options: {error}") from error
        metadata["env_options"] = self.env_options.to_dict()
        if task_id is not None and metadata["task_id"] != task_id:
            raise DemoFormatError(f"{self.path} holds demos of {metadata['task_id']}, not {task_id}")
        if env_options is not None and self.env_options != env_options:
            recorded, asked = self.env_options.to_dict(), env_options.to_dict()
            diff = {k: (recorded[k], asked[k]) for k in recorded if recorded[k] != asked[k]}
            raise DemoFormatError(f"{self.path} was recorded with other env options (file, asked): {diff}")
        return metadata

    @property
    def task_id(self) -> str:
        return str(self.metadata["task_id"])

    def __len__(self) -> int:
        return len(self.seeds)

    def episode(self, seed: int) -> Episode:
        return _read_episode(self._handle["episodes"][f"seed_{seed}"])

    def episodes(self) -> Iterator[Episode]:
        for seed in self.seeds:
            yield self.episode(seed)

    def close(self) -> None:
        self._handle.close()

    def __enter__(self) -> DemoFile:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def pending_parts(directory: str | Path, task_id: str) -> list[Path]:
    folder = parts_dir(directory, task_id)
    return sorted(folder.glob("seed_*.h5")) if folder.exists() else []


def consolidate(directory: str | Path, task_id: str, metadata: dict, keep_seeds: set[int] | None = None) -> int:
    """Merge the main file and its finished parts into a new main file (atomic); returns the episode count.

    ``keep_seeds`` limits the merged file to those seeds (parts beyond the requested number of demos).
    """
    final = demo_path(directory, task_id)
    sources: list[Path] = ([final] if final.exists() else []) + pending_parts(directory, task_id)
    tmp = final.with_name(f".{final.name}.tmp{os.getpid()}")
    options = EnvOptions.from_dict(json.loads(metadata["env_options"]))
    count = 0
    try:
        with h5py.File(tmp, "w") as out:
            attrs = dict(metadata)
            if final.exists():  # keep the original creation record of an extended file
                with DemoFile(final, task_id=task_id, env_options=options) as old:
                    attrs["created"] = old.metadata["created"]
            out.attrs.update(attrs)
            episodes = out.create_group("episodes")
            for source in sources:
                with DemoFile(source, task_id=task_id, env_options=options) as demo:
                    for seed in demo.seeds:
                        name = f"seed_{seed}"
                        if name in episodes or (keep_seeds is not None and seed not in keep_seeds):
                            continue
                        demo._handle.copy(demo._handle["episodes"][name], episodes, name=name)
                        count += 1
        _fsync_replace(tmp, final)
    finally:
        tmp.unlink(missing_ok=True)
    for part in pending_parts(directory, task_id):
        part.unlink()
    folder = parts_dir(directory, task_id)
    if folder.exists() and not any(folder.iterdir()):
        folder.rmdir()
    return count


class WriterLock:
    """Exclusive, non-blocking lock of one task's demo file; a second writer gets a clear error."""

    def __init__(self, directory: str | Path, task_id: str):
        self.path = Path(directory) / f".{task_id}.lock"
        self._handle = None

    def __enter__(self) -> WriterLock:
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._handle = open(self.path, "a+")
        try:
            fcntl.flock(self._handle, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            self._handle.close()
            raise RuntimeError(f"another process is writing {demo_path(self.path.parent, self.path.stem[1:])} "
                               f"(lock {self.path}); wait for it or stop it") from None
        return self

    def __exit__(self, *exc) -> None:
        fcntl.flock(self._handle, fcntl.LOCK_UN)
        self._handle.close()
