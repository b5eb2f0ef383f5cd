"""Where policies live on disk: the saved-policy directory and the training-run layout.

A saved policy (``SugarPolicy.save_pretrained``) is a directory with

- ``policy.json``: format and version, the model and text configs, the env options, tasks and step, the package
  version;
- ``model.safetensors``: the weights (safetensors: loading needs no pickle and runs no code).

A training run (``RunLayout``) is ``config.json`` (the resolved configs of the job), ``checkpoints/step_XXXXXXX/``
(a saved policy plus ``trainer_state.pt``, which only resuming reads), ``checkpoints/latest`` (the name of the
newest complete checkpoint), ``metrics.csv`` and ``tb/``. ``load_policy`` accepts any of the three: a policy
directory, a checkpoint directory, or a run. Checkpoints written before this layout (``checkpoints/last.pt``)
are refused with the ``sugar-bc convert`` command that turns them into a saved policy.
"""

from __future__ import annotations

import json
import os
import shutil
from pathlib import Path

import torch
from safetensors.torch import load_model, save_model

from sugar_envs.files import write_json_atomic
from sugar_envs.options import EnvOptions
from sugar_policy.model.config import ModelConfig, TextConfig
from sugar_policy.model.policy import OFFSET_ROWS

POLICY_FILE = "policy.json"
PRETRAINED_FILE = "pretrained.json"
"""Marks a pre-training checkpoint (``sugar_policy.pretrain``): the encoder, decoder and heads' weights."""
MARKER_FILES = (POLICY_FILE, PRETRAINED_FILE)
"""A checkpoint directory is complete once one of these is written (after the weights)."""
WEIGHTS_FILE = "model.safetensors"
FORMAT_NAME = "sugar-policy"
FORMAT_VERSION = 1
POLICY_KEYS = {"format", "format_version", "model", "text", "env_options", "tasks", "step", "package_version"}
LEGACY_CHECKPOINT = "last.pt"


class LegacyCheckpointError(ValueError):
    """A checkpoint in the layout of sugar-bench before saved policies (``checkpoints/*.pt``)."""


class RunLayout:
    """The files of one training run directory."""

    CONFIG = "config.json"
    TRAINER_STATE = "trainer_state.pt"

    def __init__(self, root: str | Path):
        self.root = Path(root)

    @property
    def config(self) -> Path:
        return self.root / self.CONFIG

    @property
    def checkpoints(self) -> Path:
        return self.root / "checkpoints"

    @property
    def metrics(self) -> Path:
        return self.root / "metrics.csv"

    @property
    def tensorboard(self) -> Path:
        return self.root / "tb"

    def step_dir(self, step: int) -> Path:
        return self.checkpoints / f"step_{step:07d}"

    def latest(self) -> Path | None:
        """The newest complete checkpoint directory, or None."""
        pointer = self.checkpoints / "latest"
        if not pointer.exists():
            return None
        path = self.checkpoints / pointer.read_text().strip()
        if not any((path / marker).exists() for marker in MARKER_FILES):
            raise FileNotFoundError(f"{pointer} names {path.name}, which is not a complete checkpoint")
        return path

    def training_seconds(self) -> float | None:
        """Training time over all segments to the last logged step (``metrics.csv``'s last ``seconds``), or None
        before the first row."""
        if not self.metrics.exists():
            return None
        header, *rows = self.metrics.read_text().splitlines() or [""]
        if not rows or header.split(",")[-1] != "seconds":
            return None
        return float(rows[-1].rsplit(",", 1)[-1])

    def mark_latest(self, step_dir: Path) -> None:
        """Point ``checkpoints/latest`` at ``step_dir`` (atomically: a reader sees the old or the new name)."""
        tmp = self.checkpoints / ".latest.tmp"
        tmp.write_text(step_dir.name + "\n")
        tmp.replace(self.checkpoints / "latest")

    def intact_checkpoints(self) -> list[Path]:
        """Complete checkpoint directories (weights and policy file present), oldest first."""
        if not self.checkpoints.exists():
            return []
        return sorted(p for p in self.checkpoints.glob("step_*")
                      if any((p / m).exists() for m in MARKER_FILES) and (p / WEIGHTS_FILE).exists()
                      and (p / self.TRAINER_STATE).exists())

    def clear_unfinished(self) -> None:
        """Remove what a run killed before its first checkpoint left (metrics, events, partial checkpoints)."""
        if self.latest() is not None:
            raise FileExistsError(f"{self.root} holds checkpoints; it is not an unfinished run")
        for path in (self.metrics, self.root / "init_report.json", self.root / "ddp_sync.json"):
            path.unlink(missing_ok=True)
        for folder in (self.tensorboard, self.checkpoints):
            shutil.rmtree(folder, ignore_errors=True)

    def is_legacy(self) -> bool:
        return (self.checkpoints / LEGACY_CHECKPOINT).exists() and not (self.checkpoints / "latest").exists()


def policy_metadata(policy) -> dict:
    from sugar_policy import __version__

    return {"format": FORMAT_NAME, "format_version": FORMAT_VERSION, "model": policy.config.to_dict(),
            "text": policy.text_config.to_dict(), "env_options": policy.env_options.to_dict(),
            "tasks": list(policy.tasks), "step": policy.step, "package_version": __version__}


def save_policy(policy, directory: str | Path) -> Path:
    """Write ``policy`` into ``directory`` (created; the weights first, the JSON that marks it complete last)."""
    directory = Path(directory)
    directory.mkdir(parents=True, exist_ok=True)
    tmp = directory / f".{WEIGHTS_FILE}.tmp"
    save_model(policy, str(tmp))  # save_model (not save_file): the encoder and decoder share their final norm
    tmp.replace(directory / WEIGHTS_FILE)
    write_json_atomic(directory / POLICY_FILE, policy_metadata(policy))
    return directory


def read_policy_file(directory: Path) -> dict:
    payload = json.loads((directory / POLICY_FILE).read_text())
    unknown = sorted(set(payload) - POLICY_KEYS)
    if payload.get("format") != FORMAT_NAME or unknown:
        raise ValueError(f"{directory / POLICY_FILE} is not a {FORMAT_NAME} file (unknown keys {unknown})")
    if payload["format_version"] != FORMAT_VERSION:
        raise ValueError(f"{directory / POLICY_FILE} has format version {payload['format_version']}, this code "
                         f"reads {FORMAT_VERSION}")
    return payload


def resolve_policy_dir(path: str | Path) -> Path:
    """The saved-policy directory that ``path`` (a policy, checkpoint or run directory) stands for."""
    path = Path(path)
    if (path.is_file() and path.suffix == ".pt") or RunLayout(path).is_legacy():
        raise LegacyCheckpointError(
            f"{path} is a checkpoint of sugar-bench before saved policies (a .pt file); convert it once with "
            f"`sugar-bc convert {path} --out NEW_DIR` and load NEW_DIR")
    if (path / POLICY_FILE).exists():
        return path
    if not path.exists():
        raise FileNotFoundError(f"no policy, checkpoint or run at {path}")
    latest = RunLayout(path).latest()
    if latest is None:
        raise FileNotFoundError(f"{path} holds no saved policy ({POLICY_FILE}) and no checkpoint yet "
                                f"(checkpoints/latest)")
    return latest


def run_root(policy_dir: Path) -> Path:
    """The run a checkpoint directory belongs to, or the saved-policy directory itself."""
    return policy_dir.parent.parent if policy_dir.parent.name == "checkpoints" else policy_dir


def load_policy(path: str | Path, device: str | torch.device = "cpu"):
    """The ``SugarPolicy`` saved at ``path`` (see ``resolve_policy_dir``), in eval mode on ``device``."""
    from sugar_policy.model.policy import SugarPolicy
    from sugar_policy.trainer import resolve_device

    directory = resolve_policy_dir(path)
    payload = read_policy_file(directory)
    policy = SugarPolicy(ModelConfig.from_dict(payload["model"]), TextConfig.from_dict(payload["text"]),
                         EnvOptions.from_dict(payload["env_options"]), tuple(payload["tasks"]), payload["step"])
    load_model(policy, str(directory / WEIGHTS_FILE), strict=True)
    policy.source = directory
    return policy.to(resolve_device(str(device)) if isinstance(device, str) else device).eval()


def resolve_weights_dir(source: str | Path) -> Path:
    """The directory of weights that ``--init`` names: a shipped checkpoint by name (``sugar-cpu``), a
    pre-training run or checkpoint, or a saved policy, checkpoint or training run."""
    from sugar_policy.pretrain.shipped import SHIPPED, shipped_dir

    if str(source) in SHIPPED:
        return shipped_dir(str(source))
    path = Path(source)
    if (path / PRETRAINED_FILE).exists() and (path / WEIGHTS_FILE).exists():
        return path
    if not path.exists():
        raise FileNotFoundError(f"no policy, checkpoint, run or shipped checkpoint named {source} (shipped: "
                                f"{', '.join(sorted(SHIPPED))})")
    latest = RunLayout(path).latest() if path.is_dir() else None
    if latest is not None and (latest / PRETRAINED_FILE).exists():
        return latest
    return resolve_policy_dir(path)


SHARED_MODULES = (("encoder.norm", "decoder.norm"),)
"""Modules that are one module under two names (the prompt decoder applies the encoder's final norm); a weights
file holds each shared tensor under one of them."""


def weight_names(source: str | Path) -> list[str]:
    """The tensor names in the weights at ``source`` (``resolve_weights_dir``), without loading them, with the
    other names of shared tensors (``SHARED_MODULES``)."""
    from safetensors import safe_open

    with safe_open(str(resolve_weights_dir(source) / WEIGHTS_FILE), "pt") as weights:
        names = list(weights.keys())
    for pair in SHARED_MODULES:
        for held, other in (pair, pair[::-1]):
            names += [other + name[len(held):] for name in names if under_prefix(name, (held,))
                      and other + name[len(held):] not in names]
    return names


def under_prefix(name: str, prefixes: tuple[str, ...]) -> bool:
    """Whether the dotted ``name`` is one of ``prefixes`` or inside one (``decoder`` holds ``decoder.norm.weight``)."""
    return any(name == prefix or name.startswith(prefix + ".") for prefix in prefixes)


def are_dotted_prefixes(prefixes: tuple[str, ...]) -> bool:
    """Whether every entry is a non-empty parameter-name prefix without a leading or trailing dot."""
    return all(isinstance(prefix, str) and prefix and prefix.strip(".") == prefix for prefix in prefixes)


def unmatched_prefixes(names, prefixes: tuple[str, ...]) -> list[str]:
    """The ``prefixes`` that hold none of ``names`` (``under_prefix``): a typo there would select nothing."""
    names = list(names)
    return [prefix for prefix in prefixes if not any(under_prefix(name, (prefix,)) for name in names)]


def load_matching_parameters(model: torch.nn.Module, source: str | Path, skip: tuple[str, ...] = ()) -> dict:
    """Load every parameter of the weights at ``source`` (``resolve_weights_dir``) whose name and shape match
    (pre-trained weights), except those under a ``skip`` prefix and the tensors they share, which keep their fresh
    values; report what loaded and what not."""
    from safetensors.torch import load_file

    directory = resolve_weights_dir(source)
    state = load_file(str(directory / WEIGHTS_FILE))
    own = model.state_dict()
    # the file holds one name per shared tensor (the decoder's final norm is the encoder's): read it under both
    by_storage = {own[k].data_ptr(): k for k in state if k in own}
    for name, tensor in own.items():
        if name not in state and by_storage.get(tensor.data_ptr()) is not None:
            state[name] = state[by_storage[tensor.data_ptr()]]
    # a tensor shared between names (that norm) stays fresh when any of its names is skipped
    fresh_storage = {tensor.data_ptr() for name, tensor in own.items() if under_prefix(name, skip)}
    loaded = {k: v for k, v in state.items()
              if k in own and own[k].shape == v.shape and own[k].data_ptr() not in fresh_storage}
    model.load_state_dict(loaded, strict=False)
    return {
        "checkpoint": str(directory),
        "loaded": sorted(loaded),
        "skipped": sorted(k for k in state if k in own and under_prefix(k, skip)),
        "shape_mismatch": sorted(k for k, v in state.items() if k in own and own[k].shape != v.shape),
        "not_in_model": sorted(k for k in state if k not in own),
        "not_in_checkpoint": sorted(k for k in own if k not in state),
    }


PLACE_HEAD = ("place_token", "place_pos", "place_offset.0.weight", "place_offset.0.bias", "place_offset.2.weight",
              "place_offset.2.bias")
"""The pre-training's place head (``SugarPretrainModel.locate``): a [place] token, its position, and the offset MLP."""


def require_place_head(source: str | Path) -> None:
    """ValueError when the weights at ``source`` lack a tensor of ``PLACE_HEAD`` (a pre-training without places)."""
    names = set(weight_names(source))
    missing = [name for name in PLACE_HEAD if name not in names]
    if missing:
        raise ValueError(f"{source} has no place head (missing {missing}): pre-train with --places-per-scene")


def load_place_head(policy: torch.nn.Module, source: str | Path) -> list[str]:
    """Start the policy's [act] token and position head as the pre-training's place head, which finds a point the
    same way (softmax over the groups' cosine similarity with its token's output, weighted centre, then an offset
    MLP of that output and the weighted feature): ``act_token`` <- ``place_token``, the [act] prompt position <-
    ``place_pos``, the head's hidden layer <- ``place_offset.0`` and its offset rows <- ``place_offset.2``. The
    rotation and openness rows keep their fresh values. Returns the policy tensors written."""
    from safetensors import safe_open

    require_place_head(source)
    with safe_open(str(resolve_weights_dir(source) / WEIGHTS_FILE), "pt") as weights:
        place = {name: weights.get_tensor(name).float() for name in PLACE_HEAD}
    hidden, out = policy.head[0], policy.head[2]
    rows = f"[{OFFSET_ROWS.start}:{OFFSET_ROWS.stop}]"
    targets = {"act_token": (policy.act_token.data, place["place_token"]),
               "prompt_pos[0]": (policy.prompt_pos.data[:, :1], place["place_pos"]),
               "head.0.weight": (hidden.weight.data, place["place_offset.0.weight"]),
               "head.0.bias": (hidden.bias.data, place["place_offset.0.bias"]),
               f"head.2.weight{rows}": (out.weight.data[OFFSET_ROWS], place["place_offset.2.weight"]),
               f"head.2.bias{rows}": (out.bias.data[OFFSET_ROWS], place["place_offset.2.bias"])}
    for target, value in targets.values():
        if target.shape != value.shape:
            raise ValueError(f"the place head of {source} has shape {tuple(value.shape)} where the policy has "
                             f"{tuple(target.shape)} (another model size?)")
    with torch.no_grad():
        for target, value in targets.values():
            target.copy_(value)
    return list(targets)


def write_checkpoint_dir(final: Path, write) -> Path:
    """Create the directory ``final`` through a temporary sibling that ``write(tmp)`` fills, then a rename."""
    tmp = final.with_name(f".{final.name}.tmp{os.getpid()}")
    shutil.rmtree(tmp, ignore_errors=True)
    tmp.mkdir(parents=True)
    write(tmp)
    if final.exists():  # a re-run after a kill between this rename and the latest pointer
        shutil.rmtree(final)
    tmp.replace(final)
    return final


def convert_legacy(source: str | Path, out: str | Path) -> Path:
    """Turn a checkpoint of the earlier layout (a run directory or its ``checkpoints/*.pt``) into a saved policy."""
    from sugar_policy.model.policy import SugarPolicy

    source = Path(source)
    checkpoint = source if source.is_file() else source / "checkpoints" / LEGACY_CHECKPOINT
    if not checkpoint.exists():
        raise FileNotFoundError(f"no earlier-layout checkpoint at {checkpoint}")
    state = torch.load(checkpoint, map_location="cpu", weights_only=True)
    train = state["train_config"]
    text = TextConfig(backend=train.get("text_backend", "minilm"), checkpoint=train.get("text_checkpoint"),
                      model_name=train.get("text_model_name"), feature_dim=train.get("text_feature_dim"))
    policy = SugarPolicy(ModelConfig.from_dict(state["model_config"]), text,
                         EnvOptions.from_dict(state["env_options"]), tuple(train["tasks"]), int(state["step"]))
    policy.load_state_dict(state["model"])
    return save_policy(policy, out)
