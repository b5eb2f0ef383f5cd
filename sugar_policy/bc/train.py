"""Multi-task behaviour cloning of the SUGAR policy (``sugar-bc train``), single process or under torchrun.

A run directory holds ``config.json`` (the resolved train and model configs, reloaded strictly),
``checkpoints/step_XXXXXXX.pt`` and ``checkpoints/last.pt`` (model, optimiser, schedule, RNG states and the
configs), ``metrics.csv`` and TensorBoard events in ``tb/``. ``--resume`` continues a run from ``last.pt``.
"""

from __future__ import annotations

import csv
import json
import math
import os
import random
import time
from dataclasses import asdict, dataclass, replace
from pathlib import Path

import numpy as np
import torch
import torch.distributed as dist
from torch.nn.parallel import DistributedDataParallel
from torch.utils.data import DataLoader, DistributedSampler
from tqdm import tqdm

from sugar_policy.bc.dataset import KeystepDataset, collate_keysteps, forward_batch
from sugar_policy.files import write_json_atomic
from sugar_policy.model.config import PRESETS, ModelConfig
from sugar_policy.model.policy import SugarPolicy, policy_loss
from sugar_policy.model.text import build_text_encoder
from sugar_policy.strict import reject_unknown_keys

CONFIG_FILE = "config.json"
LAST_CHECKPOINT = "last.pt"


@dataclass(frozen=True)
class TrainConfig:
    """Everything a training run depends on (saved as ``config.json``)."""

    tasks: tuple[str, ...]
    """Task ids trained together (one multi-task policy)."""
    out: str
    """Run directory."""
    demos: int = 10
    """Demonstrations per task."""
    preset: str = "cpu"
    """Model preset (``cpu`` or ``paper``)."""
    steps: int = 3000
    """Optimiser steps."""
    batch_size: int = 8
    """Samples per step (per process under torchrun)."""
    lr: float = 1e-4
    """Peak learning rate (SUGAR: 5e-5 from scratch, 2e-5 pretrained, for 200k steps; 1e-4 did best of
    1e-4 / 5e-4 in 10-demo runs of 1.5-4k steps)."""
    weight_decay: float = 0.05
    """AdamW weight decay (not on biases, norms, tokens or embeddings)."""
    warmup_steps: int = 100
    """Linear warm-up steps before the cosine decay."""
    grad_clip: float = 1.0
    """Gradient norm clip."""
    offset_penalty: float = 0.0
    """Weight of a penalty on the head's squared position offset (0 = SUGAR's loss); 0.01 kept a 10-demo run
    from fitting its targets through the offset with the heatmap off the target."""
    yaw_augmentation: float = 0.0
    """Turn each training scene rigidly by a uniform angle in [-a, a] rad about the vertical (0 = off)."""
    seed: int = 0
    """Seed of initialisation, sampling and augmentation."""
    data: str | None = None
    """Demo directory; None collects the demos into the cache (``$SUGAR_CACHE/demos``) first."""
    variations: str = "0"
    """Variations of the demos collected when ``data`` is None."""
    init: str | None = None
    """Checkpoint whose parameters are loaded by name and shape before training (pre-trained weights)."""
    text_backend: str = "minilm"
    """Text encoder: ``minilm`` (offline, shipped) or ``openclip`` (needs ``text_checkpoint``)."""
    text_checkpoint: str | None = None
    """Weights of the text encoder (a directory for minilm, a file for openclip); None = the shipped MiniLM."""
    text_model_name: str | None = None
    """OpenCLIP model name (e.g. ViT-B-32)."""
    text_feature_dim: int | None = None
    """OpenCLIP text feature size (e.g. 512)."""
    num_workers: int = 0
    """Data-loader processes."""
    log_every: int = 10
    """Steps between metric rows."""
    save_every: int = 500
    """Steps between checkpoints (the last step is always saved)."""
    time_budget_s: float | None = None
    """Stop (and save) once training has run this many seconds."""
    device: str = "auto"
    """``auto`` (CUDA if available), ``cpu`` or ``cuda``."""

    def __post_init__(self) -> None:
        if not self.tasks:
            raise ValueError("tasks must name at least one task")
        if self.preset not in PRESETS:
            raise ValueError(f"preset must be one of {sorted(PRESETS)}, got {self.preset!r}")
        for name in ("demos", "steps", "batch_size", "log_every", "save_every"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name} must be >= 1, got {getattr(self, name)}")
        if not (self.lr > 0 and self.weight_decay >= 0 and self.grad_clip > 0 and self.warmup_steps >= 0):
            raise ValueError("lr and grad_clip must be > 0, weight_decay and warmup_steps >= 0")
        if not self.offset_penalty >= 0:
            raise ValueError(f"offset_penalty must be >= 0, got {self.offset_penalty}")
        if self.num_workers < 0:
            raise ValueError(f"num_workers must be >= 0, got {self.num_workers}")
        if self.device not in ("auto", "cpu", "cuda"):
            raise ValueError(f"device must be auto, cpu or cuda, got {self.device!r}")
        if self.time_budget_s is not None and self.time_budget_s <= 0:
            raise ValueError(f"time_budget_s must be > 0, got {self.time_budget_s}")

    @classmethod
    def from_dict(cls, values: dict) -> TrainConfig:
        """Strict: unknown keys are errors."""
        reject_unknown_keys(cls, values, "train config")
        return cls(**{**values, "tasks": tuple(values["tasks"])})


def save_run_config(run_dir: Path, train: TrainConfig, model: ModelConfig, env_options: dict) -> None:
    payload = {"train": asdict(train), "model": model.to_dict(), "env_options": env_options}
    write_json_atomic(run_dir / CONFIG_FILE, payload)


def load_run_config(run_dir: str | Path) -> tuple[TrainConfig, ModelConfig, dict]:
    path = Path(run_dir) / CONFIG_FILE
    if not path.exists():
        raise FileNotFoundError(f"{run_dir} is not a training run (no {CONFIG_FILE})")
    payload = json.loads(path.read_text())
    unknown = sorted(set(payload) - {"train", "model", "env_options"})
    if unknown:
        raise ValueError(f"{path}: unknown sections {unknown}")
    return TrainConfig.from_dict(payload["train"]), ModelConfig.from_dict(payload["model"]), payload["env_options"]


def load_matching_parameters(model: torch.nn.Module, checkpoint: str | Path) -> dict:
    """Load every parameter of ``checkpoint`` whose name and shape match; report what loaded and what not."""
    state = torch.load(checkpoint, map_location="cpu", weights_only=True)
    state = state.get("model", state) if isinstance(state, dict) else state
    own = model.state_dict()
    loaded = {k: v for k, v in state.items() if k in own and own[k].shape == v.shape}
    model.load_state_dict(loaded, strict=False)
    return {
        "checkpoint": str(checkpoint),
        "loaded": sorted(loaded),
        "shape_mismatch": sorted(k for k, v in state.items() if k in own and own[k].shape != v.shape),
        "not_in_model": sorted(k for k in state if k not in own),
        "not_in_checkpoint": sorted(k for k in own if k not in state),
    }


NO_DECAY = {"act_token", "prompt_pos", "text_pos", "open_embed.weight"}
"""Learned tokens and embeddings, which like biases and norms get no weight decay."""


def _no_decay(name: str, parameter: torch.nn.Parameter) -> bool:
    return parameter.ndim < 2 or name in NO_DECAY


def build_optimizer(model: torch.nn.Module, config: TrainConfig, device: torch.device):
    named = [(n, p) for n, p in model.named_parameters() if p.requires_grad]
    groups = [{"params": [p for n, p in named if not _no_decay(n, p)], "weight_decay": config.weight_decay},
              {"params": [p for n, p in named if _no_decay(n, p)], "weight_decay": 0.0}]
    optimizer = torch.optim.AdamW(groups, lr=config.lr, fused=device.type in ("cpu", "cuda"))

    def schedule(step: int) -> float:
        if step < config.warmup_steps:
            return (step + 1) / config.warmup_steps
        progress = (step - config.warmup_steps) / max(1, config.steps - config.warmup_steps)
        return 0.5 * (1 + math.cos(math.pi * min(1.0, progress)))

    return optimizer, torch.optim.lr_scheduler.LambdaLR(optimizer, schedule)


def resolve_device(name: str) -> torch.device:
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    if name == "cuda" and not torch.cuda.is_available():
        raise RuntimeError("device cuda asked for but torch sees no CUDA device")
    return torch.device(name)


def ensure_demos(config: TrainConfig, num_points: int) -> tuple[Path, dict]:
    """The demo directory (collecting into the cache when none was given) and its env options."""
    from sugar_policy.bc.demo_format import DemoFile, demo_path

    if config.data is None:
        from sugar_envs.robot import cache_dir
        from sugar_policy.bc.collect import CollectConfig, collect

        data = cache_dir() / "demos"
        collect(CollectConfig(tasks=config.tasks, demos=config.demos, out=data, variations=config.variations,
                              seed=0, num_points=num_points))
    else:
        data = Path(config.data)
    options = None
    for task in config.tasks:
        with DemoFile(demo_path(data, task), task_id=task) as demo:
            if options is not None and demo.metadata["env_options"] != options:
                raise ValueError(f"{demo.path} was recorded with other env options than the other tasks")
            options = demo.metadata["env_options"]
    return data, options


def _distributed() -> tuple[int, int]:
    world = int(os.environ.get("WORLD_SIZE", "1"))
    if world > 1 and not dist.is_initialized():
        dist.init_process_group(backend="nccl" if torch.cuda.is_available() else "gloo")
    return (dist.get_rank(), dist.get_world_size()) if world > 1 else (0, 1)


def parameter_checksum(model: torch.nn.Module) -> float:
    return float(sum(p.detach().double().sum() * (i + 1) for i, p in enumerate(model.parameters())))


def train(config: TrainConfig, resume: bool = False) -> Path:
    """Train (or resume) a run; returns the path of the last checkpoint."""
    rank, world = _distributed()
    run_dir = Path(config.out)
    model_config = PRESETS[config.preset]
    ckpt_dir = run_dir / "checkpoints"
    last = ckpt_dir / LAST_CHECKPOINT
    if resume:
        saved, model_config, _ = load_run_config(run_dir)
        if replace(saved, steps=config.steps, time_budget_s=config.time_budget_s) != config:
            raise ValueError(f"--resume with a config that differs from {run_dir / CONFIG_FILE} (only --steps and "
                             "the time budget may change)")
        if not last.exists():
            raise FileNotFoundError(f"nothing to resume: {last} does not exist")
    elif (run_dir / CONFIG_FILE).exists():
        raise FileExistsError(f"{run_dir} already holds a run; use --resume or another --out")
    device = resolve_device(config.device)
    if device.type == "cuda":
        torch.cuda.set_device(rank % torch.cuda.device_count())
        device = torch.device("cuda", rank % torch.cuda.device_count())
    data_dir, env_options = ensure_demos(config, model_config.num_points) if rank == 0 else (None, None)
    if world > 1:
        shared = [data_dir, env_options]
        dist.broadcast_object_list(shared, src=0)
        data_dir, env_options = shared
    text_encoder = build_text_encoder(config.text_backend, config.text_checkpoint, config.text_model_name,
                                      config.text_feature_dim)
    model_config = replace(model_config, text_dim=text_encoder.feature_dim)
    if rank == 0:
        run_dir.mkdir(parents=True, exist_ok=True)
        ckpt_dir.mkdir(exist_ok=True)
        save_run_config(run_dir, config, model_config, env_options)

    random.seed(config.seed)
    np.random.seed(config.seed)
    torch.manual_seed(config.seed)
    dataset = KeystepDataset(data_dir, config.tasks, num_points=model_config.num_points, train=True,
                             seed=config.seed, max_demos=config.demos, env_options=env_options,
                             grouping=(model_config.num_groups, model_config.group_size),
                             yaw_augmentation=config.yaw_augmentation)
    model = SugarPolicy(model_config).to(device)
    init_report = None
    if config.init is not None and not resume:
        init_report = load_matching_parameters(model, config.init)
    optimizer, scheduler = build_optimizer(model, config, device)
    step = 0
    if resume:
        state = torch.load(last, map_location="cpu", weights_only=True)
        model.load_state_dict(state["model"])
        optimizer.load_state_dict(state["optimizer"])
        scheduler.load_state_dict(state["scheduler"])
        step = state["step"]
        _set_rng_state(state["rng"])
    trained = DistributedDataParallel(model) if world > 1 else model
    sampler = DistributedSampler(dataset, num_replicas=world, rank=rank, shuffle=True, seed=config.seed,
                                 drop_last=False)
    loader = DataLoader(dataset, batch_size=config.batch_size, sampler=sampler, collate_fn=collate_keysteps,
                        num_workers=config.num_workers, drop_last=len(dataset) >= config.batch_size * world,
                        persistent_workers=config.num_workers > 0)
    logger = _Logger(run_dir, enabled=rank == 0, resume=resume)
    if rank == 0 and init_report is not None:
        (run_dir / "init_report.json").write_text(json.dumps(init_report, indent=2))
        logger.note(f"init from {config.init}: {len(init_report['loaded'])} tensors loaded, "
                    f"{len(init_report['shape_mismatch'])} shape mismatches, "
                    f"{len(init_report['not_in_checkpoint'])} not in the checkpoint (start fresh)")
    bar = tqdm(total=config.steps, initial=step, desc="train", unit="step", disable=rank != 0)
    start = time.perf_counter()
    epoch = step // max(1, len(loader))  # a resumed run restarts its current epoch's (seeded) order
    model.train()
    done = step >= config.steps
    while not done:
        sampler.set_epoch(epoch)
        dataset.set_epoch(epoch)
        for batch in loader:
            text, padding = text_encoder.encode(batch["instruction"], device)
            output, target = forward_batch(trained, batch, text, padding, device)
            loss = policy_loss(output, target, config.offset_penalty)
            optimizer.zero_grad(set_to_none=True)
            loss.total.backward()
            grad_norm = torch.nn.utils.clip_grad_norm_(model.parameters(), config.grad_clip)
            optimizer.step()
            scheduler.step()
            step += 1
            bar.update(1)
            if step % config.log_every == 0 or step == config.steps:
                scalars = {**loss.scalars(), "grad_norm": float(grad_norm), "lr": scheduler.get_last_lr()[0]}
                logger.log(step, scalars)
                bar.set_postfix(loss=f"{scalars['total']:.4f}")
            out_of_time = config.time_budget_s is not None and time.perf_counter() - start > config.time_budget_s
            if world > 1:  # every rank stops at the same step
                flag = torch.tensor([float(out_of_time)], device=device)
                dist.all_reduce(flag, op=dist.ReduceOp.MAX)
                out_of_time = bool(flag.item())
            done = step >= config.steps or out_of_time
            if rank == 0 and (step % config.save_every == 0 or done):
                _save(ckpt_dir, model, optimizer, scheduler, step, config, model_config, env_options)
            if done:
                break
        epoch += 1
    bar.close()
    logger.close()
    if world > 1:
        checksums = [None] * world
        dist.all_gather_object(checksums, parameter_checksum(model))
        if rank == 0:
            (run_dir / "ddp_sync.json").write_text(json.dumps({"checksums": checksums}))
        if len(set(checksums)) != 1:
            raise RuntimeError(f"DDP ranks diverged: parameter checksums {checksums}")
        dist.barrier()
    return last


def _save(ckpt_dir: Path, model, optimizer, scheduler, step: int, config: TrainConfig, model_config: ModelConfig,
          env_options: dict) -> None:
    state = {
        "model": model.state_dict(), "optimizer": optimizer.state_dict(), "scheduler": scheduler.state_dict(),
        "step": step, "train_config": asdict(config), "model_config": model_config.to_dict(),
        "env_options": env_options,
        "rng": _rng_state(),
    }
    for name in (f"step_{step:07d}.pt", LAST_CHECKPOINT):
        tmp = ckpt_dir / f".{name}.tmp"
        torch.save(state, tmp)
        tmp.replace(ckpt_dir / name)
    (ckpt_dir / "model_config.json").write_text(json.dumps(model_config.to_dict(), indent=2))


def _rng_state() -> dict:
    """RNG states in types ``torch.load(weights_only=True)`` accepts (tensors, tuples, numbers)."""
    name, keys, position, has_gauss, gauss = np.random.get_state()
    return {"torch": torch.get_rng_state(), "python": random.getstate(),
            "numpy": (name, torch.from_numpy(keys.astype(np.int64)), position, has_gauss, gauss)}


def _set_rng_state(state: dict) -> None:
    torch.set_rng_state(state["torch"])
    random.setstate(state["python"])
    name, keys, position, has_gauss, gauss = state["numpy"]
    np.random.set_state((name, keys.numpy().astype(np.uint32), position, has_gauss, gauss))


class _Logger:
    """metrics.csv and TensorBoard scalars on rank 0."""

    COLUMNS = ("step", "total", "position", "rotation", "openness", "offset", "grad_norm", "lr", "seconds")

    def __init__(self, run_dir: Path, enabled: bool, resume: bool):
        self.enabled = enabled
        self.start = time.perf_counter()
        if not enabled:
            return
        from torch.utils.tensorboard import SummaryWriter

        path = run_dir / "metrics.csv"
        self._csv_handle = open(path, "a" if resume and path.exists() else "w", newline="")
        self._csv = csv.writer(self._csv_handle)
        if self._csv_handle.tell() == 0:
            self._csv.writerow(self.COLUMNS)
        self._tb = SummaryWriter(str(run_dir / "tb"))

    def log(self, step: int, scalars: dict) -> None:
        if not self.enabled:
            return
        seconds = time.perf_counter() - self.start
        self._csv.writerow([step, *(f"{scalars[c]:.6g}" for c in self.COLUMNS[1:-1]), f"{seconds:.2f}"])
        self._csv_handle.flush()
        for name, value in scalars.items():
            self._tb.add_scalar(f"train/{name}", value, step)

    def note(self, text: str) -> None:
        if self.enabled:
            tqdm.write(text)

    def close(self) -> None:
        if self.enabled:
            self._csv_handle.close()
            self._tb.close()
