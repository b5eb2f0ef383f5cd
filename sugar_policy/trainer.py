"""The training loop every objective shares (behaviour cloning now, pre-training next): it only trains.

``Trainer.fit`` seeds, builds the dataset and model through a callback (so their random draws follow the seed
in a fixed order), then runs AdamW with linear warm-up and cosine decay, gradient clipping, a step and time
budget, metrics (``metrics.csv`` and TensorBoard), checkpoints in a ``RunLayout`` and resume from the latest
one, in one process or under ``torchrun`` (DistributedDataParallel; gloo on CPU, NCCL on GPU). What a batch is
and what the loss is belong to the objective; what a checkpoint holds besides the trainer state belongs to the
caller's ``save_model``. Collecting data is never the trainer's job.
"""

from __future__ import annotations

import csv
import math
import os
import random
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Protocol

import numpy as np
import torch
import torch.distributed as dist
from safetensors.torch import load_model
from torch.nn.parallel import DistributedDataParallel
from torch.utils.data import DataLoader, Dataset, DistributedSampler, Sampler
from tqdm import tqdm

from sugar_envs.files import write_json_atomic
from sugar_policy.model.pretrained import WEIGHTS_FILE, RunLayout, write_checkpoint_dir
from sugar_policy.strict import reject_unknown_keys


@dataclass(frozen=True)
class OptimConfig:
    """AdamW and its schedule."""

    lr: float = 1e-4
    """Peak learning rate (SUGAR: 5e-5 from scratch, 2e-5 pre-trained, for 200k steps; 1e-4 did best of
    1e-4 / 5e-4 in 10-demo runs of 1.5-4k steps)."""
    weight_decay: float = 0.05
    """AdamW weight decay (not on biases, norms, learned tokens or embeddings)."""
    warmup_steps: int = 100
    """Linear warm-up steps before the cosine decay."""
    grad_clip: float = 1.0
    """Gradient norm clip."""

    def __post_init__(self) -> None:
        if not (self.lr > 0 and self.grad_clip > 0):
            raise ValueError(f"lr and grad_clip must be > 0, got {self.lr}, {self.grad_clip}")
        if not (self.weight_decay >= 0 and self.warmup_steps >= 0):
            raise ValueError(f"weight_decay and warmup_steps must be >= 0, got {self.weight_decay}, "
                             f"{self.warmup_steps}")

    @classmethod
    def from_dict(cls, values: dict) -> OptimConfig:
        reject_unknown_keys(cls, values, "optimiser config")
        return cls(**values)


@dataclass(frozen=True)
class TrainerConfig:
    """How long and how the loop runs."""

    steps: int = 3000
    """Optimiser steps."""
    batch_size: int = 8
    """Samples per step (per process under torchrun)."""
    minutes: float | None = None
    """Stop (and save) once training has run this many minutes."""
    seed: int = 0
    """Seed of initialisation, sampling and augmentation."""
    num_workers: int = 0
    """Data-loader processes."""
    log_every: int = 10
    """Steps between metric rows."""
    save_every: int = 500
    """Steps between checkpoints (the last step is always saved)."""
    device: str = "auto"
    """``auto`` (CUDA if available), ``cpu`` or ``cuda``."""
    precision: str = "fp32"
    """``fp32``, or ``bf16``: the forward pass under bfloat16 autocast (weights and optimiser stay fp32)."""
    optim: OptimConfig = field(default_factory=OptimConfig)
    """Optimiser and schedule."""

    def __post_init__(self) -> None:
        for name in ("steps", "batch_size", "log_every", "save_every"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name} must be >= 1, got {getattr(self, name)}")
        if self.num_workers < 0:
            raise ValueError(f"num_workers must be >= 0, got {self.num_workers}")
        if self.device not in ("auto", "cpu", "cuda"):
            raise ValueError(f"device must be auto, cpu or cuda, got {self.device!r}")
        if self.precision not in ("fp32", "bf16"):
            raise ValueError(f"precision must be fp32 or bf16, got {self.precision!r}")
        if self.minutes is not None and self.minutes <= 0:
            raise ValueError(f"minutes must be > 0, got {self.minutes}")

    @classmethod
    def from_dict(cls, values: dict) -> TrainerConfig:
        reject_unknown_keys(cls, values, "trainer config")
        values = dict(values)
        if isinstance(values.get("optim"), dict):
            values["optim"] = OptimConfig.from_dict(values["optim"])
        return cls(**values)


class WeightedEpochSampler(Sampler[int]):
    """Per epoch ``len(weights)`` indices drawn with replacement in proportion to ``weights``, from a generator
    seeded by (seed, epoch), so a resumed run repeats its epoch's order; rank r of W takes draws r, r + W, ..."""

    def __init__(self, weights: torch.Tensor, seed: int, rank: int = 0, world: int = 1):
        weights = torch.as_tensor(weights, dtype=torch.float64)
        if weights.ndim != 1 or len(weights) == 0 or bool((weights < 0).any()) or float(weights.sum()) <= 0:
            raise ValueError("sample weights must be a non-empty 1-d tensor of weights >= 0 with a positive sum")
        self.weights, self.seed, self.rank, self.world = weights, seed, rank, world
        self.epoch = 0

    def set_epoch(self, epoch: int) -> None:
        self.epoch = epoch

    def __len__(self) -> int:
        return len(range(self.rank, len(self.weights), self.world))

    def __iter__(self):
        generator = torch.Generator().manual_seed(self.seed * 1_000_003 + self.epoch)
        draws = torch.multinomial(self.weights, len(self.weights), replacement=True, generator=generator)
        return iter(draws[self.rank::self.world].tolist())


class Objective(Protocol):
    """The loss of one batch at ``step`` (0 for the run's first step: a curriculum may weigh its losses by it);
    ``metric_names`` are the keys of the scalars it returns (first: the total)."""

    metric_names: tuple[str, ...]

    def __call__(self, model: torch.nn.Module, batch, step: int) -> tuple[torch.Tensor, dict[str, float]]: ...


def resolve_device(name: str) -> torch.device:
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    if name == "cuda" and not torch.cuda.is_available():
        raise RuntimeError("device cuda asked for but torch sees no CUDA device")
    return torch.device(name)


def init_distributed() -> tuple[int, int]:
    """(rank, world size); joins the process group when started by torchrun."""
    world = int(os.environ.get("WORLD_SIZE", "1"))
    if world > 1 and not dist.is_initialized():
        dist.init_process_group(backend="nccl" if torch.cuda.is_available() else "gloo")
    return (dist.get_rank(), dist.get_world_size()) if world > 1 else (0, 1)


def seed_everything(seed: int) -> None:
    random.seed(seed)
    np.random.seed(seed)
    torch.manual_seed(seed)


def parameter_checksum(model: torch.nn.Module) -> float:
    return float(sum(p.detach().double().sum() * (i + 1) for i, p in enumerate(model.parameters())))


@dataclass(frozen=True)
class GroupRate:
    """How one parameter trains relative to the run's schedule: its learning rate is ``scale`` times the scheduled
    one, and it is held (lr 0, so no update and no weight decay) for the first ``hold_steps`` steps, after which its
    own warm-up starts."""

    scale: float = 1.0
    hold_steps: int = 0

    def __post_init__(self) -> None:
        if not (self.scale > 0 and self.hold_steps >= 0):
            raise ValueError(f"a group's lr scale must be > 0 and its hold >= 0 steps, got {self.scale}, "
                             f"{self.hold_steps}")


def build_optimizer(model: torch.nn.Module, config: OptimConfig, steps: int, device: torch.device,
                    no_decay_names: frozenset[str] = frozenset(),
                    rate_of: Callable[[str], GroupRate] | None = None):
    """AdamW (no decay on 1-d parameters and ``no_decay_names``) and its warm-up + cosine schedule.

    ``rate_of(name)`` gives parameters their own ``GroupRate`` (default: all train alike); the groups are ordered by
    (decay, rate) so a resumed run rebuilds the optimiser state's groups in the same order.
    """
    named = [(n, p) for n, p in model.named_parameters() if p.requires_grad]

    def no_decay(name: str, parameter: torch.nn.Parameter) -> bool:
        return parameter.ndim < 2 or name in no_decay_names

    keyed: dict[tuple[bool, GroupRate], list[torch.nn.Parameter]] = {}
    for name, parameter in named:
        rate = GroupRate() if rate_of is None else rate_of(name)
        keyed.setdefault((no_decay(name, parameter), rate), []).append(parameter)
    # without rate_of: the decayed parameters, then the others, in model order
    keys = sorted(keyed, key=lambda key: (key[0], key[1].scale, key[1].hold_steps))
    groups = [{"params": keyed[key], "weight_decay": 0.0 if key[0] else config.weight_decay,
               "lr": config.lr * key[1].scale} for key in keys]
    rates = [key[1] for key in keys]
    optimizer = torch.optim.AdamW(groups, lr=config.lr, fused=device.type in ("cpu", "cuda"))

    def schedule(step: int, hold: int = 0) -> float:
        if step < hold:
            return 0.0
        if step - hold < config.warmup_steps:
            return (step - hold + 1) / config.warmup_steps
        start = hold + config.warmup_steps
        progress = (step - start) / max(1, steps - start)
        return 0.5 * (1 + math.cos(math.pi * min(1.0, progress)))

    lambdas = [lambda step, hold=rate.hold_steps: schedule(step, hold) for rate in rates]
    return optimizer, torch.optim.lr_scheduler.LambdaLR(optimizer, lambdas)


def rng_state() -> dict:
    """RNG states in types ``torch.load(weights_only=True)`` accepts (tensors, tuples, numbers)."""
    name, keys, position, has_gauss, gauss = np.random.get_state()
    return {"torch": torch.get_rng_state(), "python": random.getstate(),
            "numpy": (name, torch.from_numpy(keys.astype(np.int64)), position, has_gauss, gauss)}


def set_rng_state(state: dict) -> None:
    torch.set_rng_state(state["torch"])
    random.setstate(state["python"])
    name, keys, position, has_gauss, gauss = state["numpy"]
    np.random.set_state((name, keys.numpy().astype(np.uint32), position, has_gauss, gauss))


class Trainer:
    """One training run in ``layout``; rank 0 writes the files."""

    def __init__(self, config: TrainerConfig, layout: RunLayout, rank: int = 0, world: int = 1):
        self.config, self.layout, self.rank, self.world = config, layout, rank, world
        device = resolve_device(config.device)
        if device.type == "cuda":
            torch.cuda.set_device(rank % torch.cuda.device_count())
            device = torch.device("cuda", rank % torch.cuda.device_count())
        self.device = device

    def fit(self, build: Callable[[], tuple[Dataset, torch.nn.Module]], collate: Callable, objective: Objective,
            save_model: Callable[[torch.nn.Module, Path, int], None], resume: bool = False,
            no_decay_names: frozenset[str] = frozenset(),
            on_checkpoint: Callable[[torch.nn.Module, int], dict[str, float]] | None = None,
            find_unused_parameters: bool = False, rate_of: Callable[[str], GroupRate] | None = None) -> Path:
        """Seed, ``build()`` the dataset and model, train; returns the last checkpoint directory.

        ``save_model(model, directory, step)`` writes the model's part of a checkpoint; ``resume`` continues
        from ``layout.latest()`` (weights, optimiser, schedule, RNG states, step). How batches are drawn:

        - a dataset with ``batch_sampler(batch_size, seed, rank, world)`` returns a sampler of index lists (with
          ``set_epoch``, and ``set_start`` so a resumed run continues mid-epoch where the interrupted one was);
        - else one with a ``sample_weights()`` method that returns a tensor is drawn from in proportion to it
          (``WeightedEpochSampler``);
        - otherwise each epoch is a shuffled pass.

        ``on_checkpoint(model, step)``, on rank 0 after each checkpoint, returns validation metrics, written to
        ``validation.csv`` and TensorBoard. ``find_unused_parameters`` is DistributedDataParallel's (objectives
        whose batches train different heads need it). ``rate_of(name)``, asked after ``build()``, gives a
        parameter its own lr scale and hold (``build_optimizer``).
        """
        config, layout = self.config, self.layout
        seed_everything(config.seed)
        dataset, model = build()
        model = model.to(self.device)
        optimizer, scheduler = build_optimizer(model, config.optim, config.steps, self.device, no_decay_names,
                                               rate_of)
        step = 0
        if resume:
            step = self._restore(model, optimizer, scheduler)
        trained = (DistributedDataParallel(model, find_unused_parameters=find_unused_parameters)
                   if self.world > 1 else model)
        loader, sampler = self._loader(dataset, collate)
        logger = MetricsLogger(layout, objective.metric_names, enabled=self.rank == 0,
                               resume_step=step if resume else None)
        validation = (MetricsLogger(layout, None, enabled=self.rank == 0, resume_step=step if resume else None,
                                    file_name="validation.csv", tag="val") if on_checkpoint else None)
        bar = tqdm(total=config.steps, initial=step, desc="train", unit="step", disable=self.rank != 0)
        start = time.perf_counter()
        epoch = step // max(1, len(loader))  # a resumed run restarts its current epoch's (seeded) order ...
        if hasattr(sampler, "set_start"):  # ... or continues it where it stopped
            sampler.set_start(step - epoch * len(loader))
        model.train()
        done = step >= config.steps
        while not done:
            sampler.set_epoch(epoch)
            if hasattr(dataset, "set_epoch"):
                dataset.set_epoch(epoch)
            for batch in loader:
                with torch.autocast(self.device.type, dtype=torch.bfloat16, enabled=config.precision == "bf16"):
                    loss, scalars = objective(trained, batch.to(self.device), step)
                optimizer.zero_grad(set_to_none=True)
                loss.backward()
                grad_norm = torch.nn.utils.clip_grad_norm_(model.parameters(), config.optim.grad_clip)
                optimizer.step()
                scheduler.step()
                step += 1
                bar.update(1)
                logger.add({**scalars, "grad_norm": float(grad_norm), "lr": scheduler.get_last_lr()[0]})
                if step % config.log_every == 0 or step == config.steps:
                    means = logger.flush(step)
                    bar.set_postfix(loss=f"{means.get(objective.metric_names[0], float('nan')):.4f}")
                done = step >= config.steps or self._out_of_time(start)
                if self.rank == 0 and (step % config.save_every == 0 or done):
                    self._save(model, optimizer, scheduler, step, save_model)
                    if on_checkpoint is not None:
                        model.eval()
                        validation.add(on_checkpoint(model, step))
                        validation.flush(step)
                        model.train()
                if done:
                    break
            epoch += 1
        bar.close()
        logger.close()
        if validation is not None:
            validation.close()
        self._check_ranks_agree(model)
        return layout.step_dir(step)

    def _loader(self, dataset: Dataset, collate: Callable) -> tuple[DataLoader, Sampler]:
        config = self.config
        # its own generator: creating an iterator would otherwise draw from the global RNG (the workers' base
        # seed), so a run resumed mid-epoch would continue from another RNG state than the uninterrupted one
        common = {"collate_fn": collate, "num_workers": config.num_workers,
                  "persistent_workers": config.num_workers > 0,
                  "generator": torch.Generator().manual_seed(config.seed)}
        if hasattr(dataset, "batch_sampler"):
            sampler = dataset.batch_sampler(config.batch_size, config.seed, self.rank, self.world)
            return DataLoader(dataset, batch_sampler=sampler, **common), sampler
        weights = dataset.sample_weights() if hasattr(dataset, "sample_weights") else None
        if weights is not None:
            sampler = WeightedEpochSampler(weights, config.seed, self.rank, self.world)
        else:
            sampler = DistributedSampler(dataset, num_replicas=self.world, rank=self.rank, shuffle=True,
                                         seed=config.seed, drop_last=False)
        loader = DataLoader(dataset, batch_size=config.batch_size, sampler=sampler,
                            drop_last=len(dataset) >= config.batch_size * self.world, **common)
        return loader, sampler

    def _restore(self, model, optimizer, scheduler) -> int:
        """Load the latest checkpoint into the model, optimiser, schedule and RNGs; returns its step."""
        latest = self.layout.latest()
        if latest is None:
            raise FileNotFoundError(f"nothing to resume: {self.layout.checkpoints} has no checkpoint yet")
        try:
            load_model(model, str(latest / WEIGHTS_FILE), strict=True)
            state = torch.load(latest / RunLayout.TRAINER_STATE, map_location="cpu", weights_only=True)
            optimizer.load_state_dict(state["optimizer"])
            scheduler.load_state_dict(state["scheduler"])
            set_rng_state(state["rng"])
        except Exception as error:  # any unreadable file: say which, and what is left to resume from
            others = [p.name for p in self.layout.intact_checkpoints() if p != latest]
            hint = (f"; to resume from an earlier one, write its name into {self.layout.checkpoints / 'latest'} "
                    f"(candidates: {', '.join(others)})" if others else "; no other checkpoint is left")
            raise RuntimeError(f"checkpoint {latest} is unreadable ({type(error).__name__}: {error}){hint}") \
                from error
        return state["step"]

    def _out_of_time(self, start: float) -> bool:
        budget = self.config.minutes
        out = budget is not None and time.perf_counter() - start > 60 * budget
        if self.world > 1:  # every rank stops at the same step
            flag = torch.tensor([float(out)], device=self.device)
            dist.all_reduce(flag, op=dist.ReduceOp.MAX)
            out = bool(flag.item())
        return out

    def _save(self, model, optimizer, scheduler, step: int, save_model) -> None:
        def write(directory: Path) -> None:
            save_model(model, directory, step)
            state = {"optimizer": optimizer.state_dict(), "scheduler": scheduler.state_dict(), "step": step,
                     "rng": rng_state()}
            torch.save(state, directory / RunLayout.TRAINER_STATE)

        self.layout.checkpoints.mkdir(parents=True, exist_ok=True)
        self.layout.mark_latest(write_checkpoint_dir(self.layout.step_dir(step), write))

    def _check_ranks_agree(self, model) -> None:
        if self.world == 1:
            return
        checksums = [None] * self.world
        dist.all_gather_object(checksums, parameter_checksum(model))
        if self.rank == 0:
            write_json_atomic(self.layout.root / "ddp_sync.json", {"checksums": checksums})
        if len(set(checksums)) != 1:
            raise RuntimeError(f"DDP ranks diverged: parameter checksums {checksums}")
        dist.barrier()


class MetricsLogger:
    """A CSV (step, the metrics, seconds) and TensorBoard, on rank 0: each row holds every metric's mean over the
    steps ``add``-ed since the last row that had it (empty where none had it: objectives whose batches train
    different tasks).

    ``metric_names`` None: the columns are the first row's keys (a validation file). Resuming from step S drops
    the rows (and TensorBoard points) logged after S by the interrupted run, which the resumed run logs again.
    ``seconds`` is the run's training time over all its segments: a resumed run counts on from the last kept row
    (the work an interruption lost is not counted), so the last row says how long the run took to reach its step."""

    def __init__(self, layout: RunLayout, metric_names: tuple[str, ...] | None, enabled: bool,
                 resume_step: int | None = None, file_name: str | None = None, tag: str = "train"):
        self.enabled, self.tag, self.layout = enabled, tag, layout
        self.path = layout.metrics if file_name is None else layout.root / file_name
        self.columns = None if metric_names is None else ("step", *metric_names, "grad_norm", "lr", "seconds")
        self.start = time.perf_counter()
        self.offset = 0.0
        """Seconds the segments before this one took (from the last kept row)."""
        self.sums: dict[str, float] = {}
        self.counts: dict[str, int] = {}
        self._csv_handle = None
        if not enabled:
            return
        from torch.utils.tensorboard import SummaryWriter

        self._kept = []
        if resume_step is not None and self.path.exists():
            with open(self.path, newline="") as handle:
                rows = list(csv.reader(handle))
            if rows and self.columns is None:
                self.columns = tuple(rows[0])
            self._kept = [row for row in rows[1:] if row and int(row[0]) <= resume_step]
            if self._kept and self.columns[-1] == "seconds":
                self.offset = float(self._kept[-1][-1])
        if self.columns is not None:
            self._open()
        purge = None if resume_step is None else resume_step + 1
        self._tb = SummaryWriter(str(layout.tensorboard), purge_step=purge)

    def _open(self) -> None:
        tmp = self.path.with_name(f".{self.path.name}.tmp")  # the kept rows replace the file in one rename
        with open(tmp, "w", newline="") as handle:
            csv.writer(handle).writerows([self.columns, *self._kept])
        tmp.replace(self.path)
        self._csv_handle = open(self.path, "a", newline="")  # noqa: SIM115  (closed in close())
        self._csv = csv.writer(self._csv_handle)

    def add(self, scalars: dict[str, float]) -> None:
        for name, value in scalars.items():
            if value is not None and math.isfinite(value):
                self.sums[name] = self.sums.get(name, 0.0) + float(value)
                self.counts[name] = self.counts.get(name, 0) + 1

    def flush(self, step: int) -> dict[str, float]:
        """Write one row of the means since the last row; returns them."""
        means = {name: self.sums[name] / self.counts[name] for name in self.sums}
        self.sums, self.counts = {}, {}
        if not self.enabled:
            return means
        if self.columns is None:
            self.columns = ("step", *means, "seconds")
            self._open()
        seconds = self.offset + time.perf_counter() - self.start
        cells = [f"{means[c]:.6g}" if c in means else "" for c in self.columns[1:-1]]
        self._csv.writerow([step, *cells, f"{seconds:.2f}"])
        self._csv_handle.flush()
        for name, value in means.items():
            self._tb.add_scalar(f"{self.tag}/{name}", value, step)
        return means

    def close(self) -> None:
        if self.enabled:
            if self._csv_handle is not None:
                self._csv_handle.close()
            self._tb.close()
