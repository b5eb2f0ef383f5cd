"""Multi-task behaviour cloning of the SUGAR policy (``sugar-bc train``) on recorded demos, on the shared Trainer.

The run directory (``sugar_policy.model.pretrained.RunLayout``) holds ``config.json`` (this job's resolved
``TrainConfig``, model config and env options, reloaded strictly), the checkpoints as saved policies, the
metrics and TensorBoard events. ``resume=True`` continues a run from its latest checkpoint.
"""

from __future__ import annotations

import json
from collections.abc import Callable
from dataclasses import asdict, dataclass, field, fields, replace
from pathlib import Path
from typing import Annotated

import torch
import tyro
from tqdm import tqdm

from sugar_envs.files import write_json_atomic
from sugar_envs.options import EnvOptions
from sugar_policy.bc.dataset import KeystepDataset
from sugar_policy.model.batch import PolicyBatch
from sugar_policy.model.config import PRESETS, ModelConfig, TextConfig
from sugar_policy.model.policy import SugarPolicy, policy_loss
from sugar_policy.model.pretrained import (
    RunLayout,
    are_dotted_prefixes,
    load_matching_parameters,
    load_place_head,
    require_place_head,
    unmatched_prefixes,
    weight_names,
)
from sugar_policy.model.text import build_text_encoder
from sugar_policy.strict import reject_unknown_keys
from sugar_policy.trainer import GroupRate, Trainer, TrainerConfig, init_distributed

NO_DECAY = frozenset({"act_token", "prompt_pos", "text_pos", "open_embed.weight"})
"""Learned tokens and embeddings of the policy, which like biases and norms get no weight decay."""
RESUMABLE_CHANGES = ("steps", "minutes")
"""Trainer fields a resumed run may change."""


@dataclass(frozen=True)
class TrainConfig:
    """A behaviour-cloning run (saved as ``config.json`` in the run directory)."""

    tasks: tuple[str, ...]
    """Task ids trained together (one multi-task policy), or ``all``."""
    out: str
    """Run directory."""
    data: str | None = None
    """Demo directory (``sugar-bc collect``); None: ``sugar-bc train`` first collects the demos into
    ``$SUGAR_CACHE/demos`` (the trainer itself never collects)."""
    demos: int = 10
    """Demonstrations per task (the first ones by seed)."""
    variations: str = "0"
    """Variations of the demos collected when ``data`` is None: ``0``, ``all`` or a list like ``0,3,5``."""
    preset: str = "cpu"
    """Model preset: ``cpu`` (2.6 M parameters) or ``paper`` (65 M)."""
    init: str | None = None
    """Pre-trained weights loaded by name and shape before training: a shipped checkpoint (``sugar-cpu``), a
    pre-training run or checkpoint (``sugar-bc pretrain``), or a saved policy or training run."""
    init_skip: tuple[str, ...] = ()
    """With ``init``, parameter-name prefixes not loaded, which start fresh (``decoder``, ``encoder.tokenizer``): to
    find which pre-trained part helps; ``init_report.json`` lists them under ``skipped``."""
    init_lr_scale: float = 0.4
    """With ``init``, the run trains at this times the learning rate (SUGAR: 2e-5 pre-trained against 5e-5 from
    scratch); the lr it trains at is what ``config.json`` records."""
    init_fresh_lr_scale: float | None = None
    """With ``init``, the parameters that start fresh (those ``init_report.json`` does not list as ``loaded``: the
    policy head, the [act] token and prompt positions) train at this times the recipe's learning rate, the loaded ones
    at ``init_lr_scale`` times it (None: all at ``init_lr_scale``, as SUGAR)."""
    init_hold_steps: int = 0
    """With ``init``, the loaded parameters are held at their pre-trained values for this many steps while the fresh
    ones train, then warm up and follow the cosine schedule (linear probing, then fine-tuning; 0 = off, as SUGAR).
    Batch-norm running statistics are buffers, not parameters, and keep following the batches."""
    init_action_from_place: bool = False
    """With ``init`` from a pre-training with the place head (``--places-per-scene``), start the [act] token and the
    position head as that head (``load_place_head``), which finds a named point the way the policy finds its next
    position; the rotation and openness outputs start fresh (not in SUGAR, whose policy head starts fresh)."""
    side_tokenizer: bool = False
    """Give the model a second patch embedding, fresh and added to the first with its output layer at zero (see
    ``ModelConfig.side_tokenizer``): with ``init``, the pre-trained one is kept and this one learns beside it."""
    relative_rotation: bool = False
    """Predict each keystep's orientation as a turn from the gripper's current one (``ModelConfig.relative_rotation``;
    not in SUGAR): keeping the orientation, as most keysteps after a grasp's approach do, is the head's output at
    zero. It brought the held-out error at such keysteps to 1-3 degrees without raising closed-loop success at step
    3000 of the ten-task recipe (``docs/pretraining.md``)."""
    offset_penalty: float = 0.0
    """Weight of a penalty on the head's squared position offset (0 = SUGAR's loss); 0.01 kept a 10-demo run
    from fitting its targets through the offset with the heatmap off the target."""
    yaw_augmentation: float = 0.0
    """Turn each training scene rigidly by a uniform angle in [-a, a] rad about the vertical (0 = off)."""
    balance_tasks: bool = False
    """Draw every task equally often (else every keystep sample equally often, so tasks with more keysteps fill
    more of each batch)."""
    position_weight: float = 1.0
    """Weight of the position MSE (m^2) in the loss (1 = SUGAR's loss)."""
    heatmap_weight: float = 0.0
    """Weight of a cross-entropy that pulls the heatmap towards the group centres near the target (0 = SUGAR's
    loss, which leaves the heatmap unsupervised)."""
    heatmap_sigma: float = 0.02
    """Width (m) of the Gaussian around the target position that the heatmap loss aims for."""
    drop_path: float | None = None
    """Stochastic-depth rate of the model (None = the preset's)."""
    recipe: str | None = None
    """Named recipe (``RECIPES``) whose settings are this run's defaults, each still overridable; recorded."""
    text: TextConfig = field(default_factory=TextConfig)
    """The frozen text encoder."""
    trainer: Annotated[TrainerConfig, tyro.conf.OmitArgPrefixes] = field(default_factory=TrainerConfig)
    """Steps, batch, time budget, seed, optimiser."""

    def __post_init__(self) -> None:
        if not self.tasks:
            raise ValueError("tasks must name at least one task")
        if self.preset not in PRESETS:
            raise ValueError(f"preset must be one of {sorted(PRESETS)}, got {self.preset!r}")
        if self.demos < 1:
            raise ValueError(f"demos must be >= 1, got {self.demos}")
        if not self.offset_penalty >= 0:
            raise ValueError(f"offset_penalty must be >= 0, got {self.offset_penalty}")
        if not 0 <= self.yaw_augmentation <= torch.pi:
            raise ValueError(f"yaw_augmentation must be in [0, pi] rad, got {self.yaw_augmentation}")
        if not self.position_weight > 0:
            raise ValueError(f"position_weight must be > 0, got {self.position_weight}")
        if not (self.heatmap_weight >= 0 and self.heatmap_sigma > 0):
            raise ValueError(f"heatmap_weight must be >= 0 and heatmap_sigma > 0, got {self.heatmap_weight}, "
                             f"{self.heatmap_sigma}")
        if self.recipe is not None and self.recipe not in RECIPES:
            raise ValueError(f"unknown recipe {self.recipe!r}; choose one of {sorted(RECIPES)}")
        if self.drop_path is not None and not 0 <= self.drop_path < 1:
            raise ValueError(f"drop_path must be in [0, 1), got {self.drop_path}")
        if not 0 < self.init_lr_scale <= 1:
            raise ValueError(f"init_lr_scale must be in (0, 1], got {self.init_lr_scale}")
        if self.init is None and (self.init_fresh_lr_scale is not None or self.init_hold_steps):
            raise ValueError("init_fresh_lr_scale and init_hold_steps need init (they set how the loaded weights and "
                             "the fresh ones train)")
        if self.init_fresh_lr_scale is not None and not 0 < self.init_fresh_lr_scale <= 10:
            raise ValueError(f"init_fresh_lr_scale must be in (0, 10], got {self.init_fresh_lr_scale}")
        if not 0 <= self.init_hold_steps < self.trainer.steps:
            raise ValueError(f"init_hold_steps must be in [0, steps = {self.trainer.steps}), got "
                             f"{self.init_hold_steps}")
        if not isinstance(self.init_action_from_place, bool):
            raise ValueError(f"init_action_from_place must be a bool, got {self.init_action_from_place!r}")
        if self.init_action_from_place and self.init is None:
            raise ValueError("init_action_from_place needs init (the pre-training whose place head it loads)")
        if self.init_skip and self.init is None:
            raise ValueError("init_skip needs init (the pre-trained weights it leaves out parts of)")
        if not are_dotted_prefixes(self.init_skip):
            raise ValueError(f"init_skip must be dotted parameter-name prefixes like 'decoder', got {self.init_skip!r}")

    def to_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def from_dict(cls, values: dict) -> TrainConfig:
        """Strict: unknown keys are errors."""
        reject_unknown_keys(cls, values, "train config")
        values = {**values, "tasks": tuple(values["tasks"])}
        if "init_skip" in values:  # JSON keeps it as a list
            values["init_skip"] = tuple(values["init_skip"])
        if isinstance(values.get("text"), dict):
            values["text"] = TextConfig.from_dict(values["text"])
        if isinstance(values.get("trainer"), dict):
            values["trainer"] = TrainerConfig.from_dict(values["trainer"])
        return cls(**values)


# measured on 10 demos per task of the ten tasks, 2 cores (README, "The ten-task recipe")
_MULTITASK_CPU = {"preset": "cpu", "balance_tasks": True, "position_weight": 100.0, "drop_path": 0.0,
                  "trainer": {"steps": 15000, "minutes": 60.0, "optim": {"lr": 3e-4}}}
RECIPES: dict[str, dict] = {
    "multitask-cpu": _MULTITASK_CPU,
    # the same with each training scene turned by up to 0.5 rad about the vertical (README, "The full board")
    "multitask-cpu-yaw": {**_MULTITASK_CPU, "yaw_augmentation": 0.5},
}
"""Named training recipes: ``TrainConfig`` fields (nested as in ``to_dict``) that ``--recipe`` sets as defaults."""


def replace_nested(config, changes: dict):
    """``config`` (a dataclass) with ``changes`` applied; a dict value changes the nested dataclass field-wise."""
    names = {f.name for f in fields(config)}
    values = {}
    for key, value in changes.items():
        if key not in names:
            raise ValueError(f"{type(config).__name__} has no field {key!r}; fields: {sorted(names)}")
        values[key] = replace_nested(getattr(config, key), value) if isinstance(value, dict) else value
    return replace(config, **values)


def recipe_config(name: str, **fields) -> TrainConfig:
    """The ``TrainConfig`` of recipe ``name`` with top-level ``fields`` (``tasks``, ``out``, ``data``, ...) on top;
    unset ``tasks`` / ``out`` are ``tyro.MISSING`` (required on the command line)."""
    if name not in RECIPES:
        raise ValueError(f"unknown recipe {name!r}; choose one of {sorted(RECIPES)}")
    base = TrainConfig(tasks=fields.pop("tasks", tyro.MISSING), out=fields.pop("out", tyro.MISSING), recipe=name)
    return replace(replace_nested(base, RECIPES[name]), **fields)


def save_run_config(layout: RunLayout, train: TrainConfig, model: ModelConfig, env_options: EnvOptions) -> None:
    payload = {"train": train.to_dict(), "model": model.to_dict(), "env_options": env_options.to_dict()}
    write_json_atomic(layout.config, payload)


def load_run_config(run_dir: str | Path) -> tuple[TrainConfig, ModelConfig, EnvOptions]:
    layout = RunLayout(run_dir)
    if not layout.config.exists():
        raise FileNotFoundError(f"{run_dir} is not a training run (no {RunLayout.CONFIG})")
    payload = json.loads(layout.config.read_text())
    unknown = sorted(set(payload) - {"train", "model", "env_options"})
    if unknown:
        raise ValueError(f"{layout.config}: unknown sections {unknown}")
    return (TrainConfig.from_dict(payload["train"]), ModelConfig.from_dict(payload["model"]),
            EnvOptions.from_dict(payload["env_options"]))


def config_differences(saved: TrainConfig, asked: TrainConfig) -> dict:
    """Fields (dotted names) whose values differ: {name: (saved, asked)}."""
    def flat(values: dict, prefix: str = "") -> dict:
        out = {}
        for key, value in values.items():
            out.update(flat(value, f"{prefix}{key}.") if isinstance(value, dict) else {f"{prefix}{key}": value})
        return out

    a, b = flat(saved.to_dict()), flat(asked.to_dict())
    return {k: (a.get(k), b.get(k)) for k in sorted(set(a) | set(b)) if a.get(k) != b.get(k)}


@dataclass
class BehaviourCloning:
    """SUGAR's keystep loss on a batch of demo samples."""

    offset_penalty: float = 0.0
    position_weight: float = 1.0
    heatmap_weight: float = 0.0
    heatmap_sigma: float = 0.02
    metric_names: tuple[str, ...] = ("total", "position", "rotation", "openness", "offset", "heatmap")

    def __call__(self, model: torch.nn.Module, batch: PolicyBatch, step: int) -> tuple[torch.Tensor, dict[str, float]]:
        del step  # the same loss at every step
        loss = policy_loss(model(batch), batch.target, self.offset_penalty, self.position_weight,
                           self.heatmap_weight, self.heatmap_sigma)
        return loss.total, loss.scalars()


def model_config_of(config: TrainConfig, text_dim: int) -> ModelConfig:
    """The preset with the run's overrides and the text encoder's feature size."""
    overrides = {"text_dim": text_dim, "side_tokenizer": config.side_tokenizer,
                 "relative_rotation": config.relative_rotation}
    if config.drop_path is not None:
        overrides["drop_path"] = config.drop_path
    return replace(PRESETS[config.preset], **overrides)


def check_resumable(layout: RunLayout, config, resume: bool, load_saved=None) -> bool:
    """Whether to continue the run in ``layout`` (True) or start it afresh (False); raises when neither fits.

    A run killed before its first checkpoint starts afresh, with or without ``resume``. A resumed run must have the
    saved config except for ``RESUMABLE_CHANGES`` and ``out`` (a moved or copied run resumes where it is now).
    ``config`` is any run config with ``out`` and ``trainer``; ``load_saved(root)`` reads the saved one (default:
    behaviour cloning's ``TrainConfig``).
    """
    if not layout.config.exists():
        if resume:
            raise FileNotFoundError(f"nothing to resume: {layout.root} holds no run ({RunLayout.CONFIG})")
        return False
    latest = layout.latest()
    if latest is None:
        tqdm.write(f"{layout.root} holds no checkpoint yet (killed before its first one?): starting it afresh")
        return False
    if not resume:
        raise FileExistsError(f"{layout.root} already holds a run (latest checkpoint {latest.name}); use --resume "
                              "or another --out")
    saved = load_saved(layout.root) if load_saved is not None else load_run_config(layout.root)[0]
    allowed = replace(saved, out=config.out, trainer=replace(saved.trainer, **{k: getattr(config.trainer, k)
                                                                                for k in RESUMABLE_CHANGES}))
    if allowed != config:
        raise ValueError(f"--resume with a config that differs from {layout.config} (only "
                         f"{', '.join(RESUMABLE_CHANGES)} may change): {config_differences(allowed, config)}")
    return True


def with_init_lr(config: TrainConfig) -> TrainConfig:
    """``config`` training at ``init_lr_scale`` times its learning rate (a pre-trained start)."""
    optim = replace(config.trainer.optim, lr=config.trainer.optim.lr * config.init_lr_scale)
    return replace(config, trainer=replace(config.trainer, optim=optim))


def check_init_skip(init: str, skip: tuple[str, ...]) -> None:
    """ValueError when a prefix of ``skip`` names no tensor of the weights ``init`` (a typo would load everything)."""
    names = weight_names(init)
    unmatched = unmatched_prefixes(names, skip)
    if unmatched:
        raise ValueError(f"init_skip {unmatched} match no tensor of {init} (names look like {names[0]!r})")


def train(config: TrainConfig, resume: bool = False) -> Path:
    """Train (or resume) a run on the demos in ``config.data``; returns the last checkpoint directory.

    Every check (demos, init weights, text encoder, an existing run) runs before the run directory is written.
    """
    if config.data is None:
        raise ValueError("TrainConfig.data is None: collect the demos first (sugar-bc collect, or sugar-bc train "
                         "without --data, which collects into the cache)")
    if config.init is not None:
        check_init_skip(config.init, config.init_skip)
        if config.init_action_from_place:
            require_place_head(config.init)
        config = with_init_lr(config)
    rank, world = init_distributed()
    layout = RunLayout(config.out)
    resume = check_resumable(layout, config, resume)
    trainer = Trainer(config.trainer, layout, rank, world)
    # built before seeding, as the text encoder's own loading may draw random numbers
    text_encoder = build_text_encoder(config.text)
    model_config = model_config_of(config, text_encoder.feature_dim)
    dataset = KeystepDataset(config.data, config.tasks, num_points=model_config.num_points, train=True,
                             seed=config.trainer.seed, max_demos=config.demos,
                             grouping=(model_config.num_groups, model_config.group_size),
                             yaw_augmentation=config.yaw_augmentation, balance_tasks=config.balance_tasks)
    env_options = dataset.env_options
    if rank == 0:
        if not resume and layout.root.exists():
            layout.clear_unfinished()
        layout.root.mkdir(parents=True, exist_ok=True)
        save_run_config(layout, config, model_config, env_options)

    loaded_names: set[str] = set()

    def build() -> tuple[KeystepDataset, SugarPolicy]:
        policy = SugarPolicy(model_config, config.text, env_options, config.tasks)
        policy.attach_text_encoder(text_encoder)
        if resume and has_own_rates(config):
            loaded_names.update(json.loads((layout.root / INIT_REPORT).read_text())["loaded"])
        if config.init is not None and not resume:
            report = load_matching_parameters(policy, config.init, config.init_skip)
            if config.init_action_from_place:
                report["from_place_head"] = load_place_head(policy, config.init)
            loaded_names.update(report["loaded"])
            if rank == 0:
                write_json_atomic(layout.root / INIT_REPORT, report)
                tqdm.write(f"init from {config.init}: {len(report['loaded'])} tensors loaded, "
                           f"{len(report['shape_mismatch'])} shape mismatches, "
                           f"{len(report['not_in_checkpoint'])} not in the checkpoint and "
                           f"{len(report['skipped'])} skipped (start fresh)")
        return dataset, policy

    def save_model(policy: SugarPolicy, directory: Path, step: int) -> None:
        policy.step = step
        policy.save_pretrained(directory)

    objective = BehaviourCloning(config.offset_penalty, config.position_weight, config.heatmap_weight,
                                 config.heatmap_sigma)
    return trainer.fit(build, PolicyBatch.collate, objective, save_model, resume=resume, no_decay_names=NO_DECAY,
                       rate_of=init_rates(config, loaded_names) if has_own_rates(config) else None)


INIT_REPORT = "init_report.json"
"""What ``--init`` loaded, in the run directory (``load_matching_parameters``' report)."""


def has_own_rates(config: TrainConfig) -> bool:
    """Whether the loaded and the fresh parameters of a run with ``init`` train at different rates."""
    return config.init is not None and (config.init_fresh_lr_scale is not None or config.init_hold_steps > 0)


def init_rates(config: TrainConfig, loaded: set[str]) -> Callable[[str], GroupRate]:
    """Per parameter name its ``GroupRate`` for a ``config`` already at ``init_lr_scale`` (``with_init_lr``): the
    ``loaded`` ones held for ``init_hold_steps``, the fresh ones at ``init_fresh_lr_scale / init_lr_scale``."""
    fresh_scale = (config.init_fresh_lr_scale or config.init_lr_scale) / config.init_lr_scale
    pretrained, fresh = GroupRate(1.0, config.init_hold_steps), GroupRate(fresh_scale, 0)

    def rate_of(name: str) -> GroupRate:
        return pretrained if name in loaded else fresh

    return rate_of
