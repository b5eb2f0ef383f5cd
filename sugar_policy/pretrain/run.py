"""``sugar-bc pretrain``: SUGAR's pre-training on a scene corpus, on the same Trainer as behaviour cloning.

The run directory has the layout of a training run (``RunLayout``): ``config.json`` (this job's resolved
``PretrainConfig`` and model config), ``checkpoints/step_*/`` (``model.safetensors`` + ``pretrained.json`` +
``trainer_state.pt``), ``metrics.csv`` (per-task losses, averaged over each logging window), ``validation.csv``
(per-task metrics on the validation corpora at every checkpoint) and ``tb/``. A pre-training checkpoint loads into
a policy with ``sugar-bc train --init RUN``.
"""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Annotated

import torch
import tyro
from safetensors.torch import save_model
from tqdm import tqdm

from sugar_envs.files import write_json_atomic
from sugar_envs.scenes.expressions import PLACE_KINDS
from sugar_policy.bc.train import check_resumable
from sugar_policy.model.config import PRESETS, ModelConfig, TextConfig
from sugar_policy.model.pretrained import (
    PRETRAINED_FILE,
    WEIGHTS_FILE,
    RunLayout,
    are_dotted_prefixes,
    under_prefix,
    unmatched_prefixes,
)
from sugar_policy.pretrain.batch import SamplePrepConfig
from sugar_policy.pretrain.data import (
    CorpusArrays,
    GroupingSpec,
    KindBatchSampler,
    PretrainBatch,
    PretrainDataset,
    sub_corpus,
)
from sugar_policy.pretrain.model import PretrainHeadsConfig, SugarPretrainModel
from sugar_policy.pretrain.objective import STAGE1_TASKS, PretrainLossConfig, PretrainObjective
from sugar_policy.pretrain.recolour import recolour_strings
from sugar_policy.pretrain.text_bank import TextBank
from sugar_policy.strict import reject_unknown_keys
from sugar_policy.trainer import OptimConfig, Trainer, TrainerConfig, init_distributed

PRETRAIN_FORMAT = "sugar-pretrain"
PRETRAIN_FORMAT_VERSION = 1
NO_DECAY = frozenset({"text_pos", "mask_token", "cml_tokens", "cml_pos", "queries", "query_pos", "ref_token",
                      "ref_pos", "place_token", "place_pos"})
"""Learned tokens of the pre-training model: no weight decay, like biases and norms."""


def default_trainer() -> TrainerConfig:
    # measured on 2 cores (README, "Pre-training"): ~0.5 s a step at batch 16 with the cpu preset
    return TrainerConfig(steps=8000, batch_size=16, save_every=1000, log_every=20,
                         optim=OptimConfig(lr=3e-4, warmup_steps=500))


@dataclass(frozen=True)
class PretrainConfig:
    """A pre-training run (saved as ``config.json`` in the run directory)."""

    data: str
    """Corpus folder with the sub-corpora ``single`` and ``multi`` (and ``val-single`` / ``val-multi`` for the
    validation metric), as ``scripts/make_corpus.sh`` makes it."""
    out: str
    """Run directory."""
    preset: str = "cpu"
    """Model preset: ``cpu`` or ``paper`` (the policy's presets: the encoder and decoder load into it by name)."""
    drop_path: float = 0.1
    """Stochastic depth of the encoder and decoder (SUGAR pre-trains with 0.1)."""
    stage1_share: float = 0.2
    """Share of the steps in stage 1 (single objects, masked points + cross-modal) before stage 2 (all five)."""
    stage1_tasks: tuple[str, ...] = STAGE1_TASKS
    """Tasks stage 1 trains, of ``mpm`` and ``cml`` (SUGAR: both). Stage 2 trains every task of weight > 0; a task
    of weight 0 is trained in neither stage."""
    mix: tuple[int, int, int] = (2, 1, 1)
    """Stage 2's batches of single objects : multi-object scenes : grasp scenes (SUGAR: 2 : 1 : 1)."""
    val_samples: int = 64
    """Samples of each validation corpus scored at every checkpoint (0: no validation)."""
    min_instance_points: int = 32
    """Instances with fewer points are no segmentation targets (SUGAR: 32)."""
    grasp_min_width: float = 0.0
    """Training's grasp labels narrower than this (m, the distance between the two contacts) are dropped: points
    whose nearest library grasp is that narrow carry no grasp, so the grasp logits learn to avoid them (measured on
    training objects, README "Grasp width": random library grasps under 2 cm wide lift about half as often as wider
    ones). Not in SUGAR, whose labels are grasps that succeeded in simulation; 0: every label."""
    expressions_per_scene: int = 1
    """Referring expressions grounded per multi-object scene and step (decoder passes on one shared encoding)."""
    places_per_scene: int = 0
    """Place phrases of each of ``place_kinds`` (a point in free space) located per multi-object scene and step, a
    task SUGAR does not have (0: none)."""
    place_kinds: tuple[str, ...] = ("side",)
    """Kinds of place phrase: ``side`` (``the place left of the red cup``; needs ``--prep.no-rotate``: the phrases
    name sides in the robot's frame, which a rotated cloud no longer has) and ``far_side`` (``the place on the far
    side of the red cup from the duck``, in any frame)."""
    recolour: float = 0.0
    """Probability that a single-object sample is painted another colour of the table (never a combination the
    held-out split keeps), its description changed to match, so that cross-modal learning tells a category apart
    from its colour (``sugar_policy.pretrain.recolour``). Not in SUGAR; 0: never."""
    init: str | None = None
    """Start from the weights of this pre-training run, checkpoint or shipped name instead of random ones (to go on
    pre-training with another recipe or corpus); its model and heads must be this run's. None: random."""
    freeze: tuple[str, ...] = ()
    """Parameter-name prefixes (``encoder.tokenizer``) kept at their initial values all through pre-training (their
    batch-norm statistics still follow the data): a policy that loads them starts those parts as a scratch policy
    would, while the rest of the network was trained on their outputs. Not in SUGAR; empty: train everything."""
    image_teacher: str | None = None
    """CLIP directory (transformers format) whose features ``sugar-bc image-teacher`` stored in ``single`` and
    ``multi``: cross-modal learning then also regresses them from the [img] token. None: the text teacher only."""
    prep: SamplePrepConfig = field(default_factory=SamplePrepConfig)
    """Plane kept or not, rotation about the vertical."""
    loss: PretrainLossConfig = field(default_factory=PretrainLossConfig)
    """The five losses' weights and settings."""
    heads: PretrainHeadsConfig = field(default_factory=PretrainHeadsConfig)
    """Sizes of the pre-training heads (the text teacher's size is the text encoder's)."""
    text: TextConfig = field(default_factory=TextConfig)
    """The frozen text encoder: teacher sentence embeddings and expression tokens (the policy's encoder)."""
    trainer: Annotated[TrainerConfig, tyro.conf.OmitArgPrefixes] = field(default_factory=default_trainer)
    """Steps, batch, time budget, seed, optimiser."""

    def __post_init__(self) -> None:
        if self.preset not in PRESETS:
            raise ValueError(f"preset must be one of {sorted(PRESETS)}, got {self.preset!r}")
        if not 0 <= self.drop_path < 1:
            raise ValueError(f"drop_path must be in [0, 1), got {self.drop_path}")
        if not 0 <= self.stage1_share <= 1:
            raise ValueError(f"stage1_share must be in [0, 1], got {self.stage1_share}")
        if len(self.mix) != 3 or min(self.mix) < 0 or sum(self.mix) == 0:
            raise ValueError(f"mix must be three counts >= 0 with a positive sum, got {self.mix}")
        if self.grasp_min_width:
            from sugar_envs.scenes.grasps import PANDA_MAX_OPENING  # fcl and trimesh: only when asked for

            if not 0 < self.grasp_min_width < PANDA_MAX_OPENING:
                raise ValueError(f"grasp_min_width must be in [0, {PANDA_MAX_OPENING}) m (the hand's opening), got "
                                 f"{self.grasp_min_width}")
        for name in ("val_samples", "min_instance_points"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or value < 0:
                raise ValueError(f"{name} must be an int >= 0, got {value!r}")
        if isinstance(self.recolour, bool) or not isinstance(self.recolour, (int, float)) \
                or not 0 <= self.recolour <= 1:
            raise ValueError(f"recolour must be a probability in [0, 1], got {self.recolour!r}")
        value = self.expressions_per_scene
        if isinstance(value, bool) or not isinstance(value, int) or value < 1:
            raise ValueError(f"expressions_per_scene must be an int >= 1, got {value!r}")
        value = self.places_per_scene
        if isinstance(value, bool) or not isinstance(value, int) or value < 0:
            raise ValueError(f"places_per_scene must be an int >= 0, got {value!r}")
        kinds = self.place_kinds
        if not kinds or len(set(kinds)) != len(kinds) or not set(kinds) <= set(PLACE_KINDS):
            raise ValueError(f"place_kinds must be distinct kinds of {PLACE_KINDS}, got {kinds!r}")
        tasks = self.stage1_tasks
        if not tasks or len(set(tasks)) != len(tasks) or not set(tasks) <= set(STAGE1_TASKS):
            raise ValueError(f"stage1_tasks must be distinct tasks of {STAGE1_TASKS}, got {tasks!r}")
        if self.stage1_steps and not self.trained_stage1_tasks:
            raise ValueError(f"stage 1 trains nothing: its tasks {tasks} all have loss weight 0")
        if not are_dotted_prefixes(self.freeze):
            raise ValueError(f"freeze must be dotted parameter-name prefixes like 'encoder.tokenizer', got "
                             f"{self.freeze!r}")
        if value and "side" in kinds and self.prep.rotate:
            raise ValueError("side places need --prep.no-rotate: they name the robot's left, right, front and "
                             "back, which a cloud rotated about the vertical no longer has")

    @property
    def trained_place_kinds(self) -> tuple[str, ...]:
        """The kinds of place phrase the run trains on (none without ``places_per_scene``)."""
        return self.place_kinds if self.places_per_scene else ()

    @property
    def trained_stage1_tasks(self) -> frozenset[str]:
        """The tasks stage 1 trains: those of ``stage1_tasks`` with a loss weight > 0."""
        return frozenset(self.stage1_tasks) & self.loss.trained_tasks

    @property
    def stage1_steps(self) -> int:
        return round(self.stage1_share * self.trainer.steps)

    def to_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def from_dict(cls, values: dict) -> PretrainConfig:
        reject_unknown_keys(cls, values, "pretrain config")
        values = dict(values)
        values["mix"] = tuple(values.get("mix", (2, 1, 1)))
        values["place_kinds"] = tuple(values.get("place_kinds", ("side",)))  # runs saved before far-side places
        values["freeze"] = tuple(values.get("freeze", ()))
        values["stage1_tasks"] = tuple(values.get("stage1_tasks", STAGE1_TASKS))  # runs saved before the option
        for key, kind in (("prep", SamplePrepConfig), ("loss", PretrainLossConfig), ("heads", PretrainHeadsConfig),
                          ("text", TextConfig)):
            if isinstance(values.get(key), dict):
                reject_unknown_keys(kind, values[key], f"pretrain config {key}")
                values[key] = kind(**values[key]) if key != "heads" else PretrainHeadsConfig.from_dict(values[key])
        if isinstance(values.get("trainer"), dict):
            values["trainer"] = TrainerConfig.from_dict(values["trainer"])
        return cls(**values)


def freeze_parameters(model: torch.nn.Module, prefixes: tuple[str, ...]) -> None:
    """Stop the gradient of every parameter under ``prefixes``; ValueError for a prefix that names none (a typo
    would freeze nothing)."""
    named = dict(model.named_parameters())
    unmatched = unmatched_prefixes(named, prefixes)
    if unmatched:
        raise ValueError(f"freeze {unmatched} match no parameter of the model (names look like {next(iter(named))!r})")
    for name, parameter in named.items():
        if under_prefix(name, prefixes):
            parameter.requires_grad_(False)


def model_config_of(config: PretrainConfig, text_dim: int) -> ModelConfig:
    return replace(PRESETS[config.preset], drop_path=config.drop_path, text_dim=text_dim)


def save_pretrained_model(model: SugarPretrainModel, directory: Path, step: int, text: TextConfig) -> None:
    """``model.safetensors`` first, then ``pretrained.json``, which marks the checkpoint complete."""
    save_model(model, str(directory / WEIGHTS_FILE))
    write_json_atomic(directory / PRETRAINED_FILE, {
        "format": PRETRAIN_FORMAT, "format_version": PRETRAIN_FORMAT_VERSION, "model": model.config.to_dict(),
        "heads": model.heads.to_dict(), "text": text.to_dict(), "step": step})


def load_pretrained_model(path: str | Path, device: str = "cpu") -> SugarPretrainModel:
    """The pre-training model of a checkpoint directory, a run (its latest checkpoint) or a shipped name."""
    from safetensors.torch import load_model

    from sugar_policy.model.pretrained import resolve_weights_dir

    directory = resolve_weights_dir(path)
    marker = directory / PRETRAINED_FILE
    if not marker.exists():
        raise ValueError(f"{directory} is not a pre-training checkpoint (no {PRETRAINED_FILE})")
    payload = json.loads(marker.read_text())
    if payload.get("format") != PRETRAIN_FORMAT or payload.get("format_version") != PRETRAIN_FORMAT_VERSION:
        raise ValueError(f"{marker}: not a {PRETRAIN_FORMAT} v{PRETRAIN_FORMAT_VERSION} file")
    model = SugarPretrainModel(ModelConfig.from_dict(payload["model"]), PretrainHeadsConfig.from_dict(payload["heads"]))
    load_model(model, str(directory / WEIGHTS_FILE), strict=True)
    model.text_config = TextConfig.from_dict(payload["text"])
    model.step, model.source = payload["step"], directory
    return model.to(device).eval()


ADDABLE_HEADS = {"point_refine": "point_refine."}
"""Heads flags a run may switch on over an ``--init`` made without them -> the prefix of the parameters they add,
which then keep their fresh values."""


def initial_weights(source: str, model_config: ModelConfig, heads: PretrainHeadsConfig) -> dict[str, torch.Tensor]:
    """The state dict of the pre-training model at ``source``, checked to fit a run of ``model_config`` and
    ``heads`` (before the run directory is written). A run may add the parts of ``ADDABLE_HEADS`` to a model
    made without them: those then start fresh (``load_initial_weights``)."""
    model = load_pretrained_model(source)
    theirs_heads = model.heads.to_dict()
    for flag in ADDABLE_HEADS:  # a part this run adds is no difference
        theirs_heads[flag] = theirs_heads[flag] or getattr(heads, flag)
    for name, theirs, ours in (("model", model.config.to_dict(), model_config.to_dict()),
                               ("heads", theirs_heads, heads.to_dict())):
        if theirs != ours:
            differ = sorted(k for k in set(theirs) | set(ours) if theirs.get(k) != ours.get(k))
            raise ValueError(f"--init {source}: its {name} differ from this run's in {differ}")
    return model.state_dict()


def load_initial_weights(model: SugarPretrainModel, start: dict[str, torch.Tensor]) -> list[str]:
    """Load ``start`` (``initial_weights``) into ``model``; returns the names left fresh, only ever those of the
    parts of ``ADDABLE_HEADS``."""
    missing, unexpected = model.load_state_dict(start, strict=False)
    fresh = tuple(ADDABLE_HEADS.values())
    wrong = list(unexpected) + [name for name in missing if not name.startswith(fresh)]
    if wrong:
        raise ValueError(f"--init weights do not fit the model: {sorted(wrong)}")
    return sorted(missing)


class PretrainData(PretrainDataset):
    """The training dataset with its curriculum as the Trainer's batch sampler."""

    def __init__(self, config: PretrainConfig, *args, **kwargs):
        super().__init__(*args, **kwargs)
        self.config = config

    def batch_sampler(self, batch_size: int, seed: int, rank: int, world: int) -> KindBatchSampler:
        return KindBatchSampler(self, batch_size, seed, self.config.stage1_steps, self.config.mix,
                                steps_per_epoch=max(1, len(self) // (batch_size * world)), rank=rank, world=world)


def saved_pretrain_config(root: Path) -> PretrainConfig:
    return PretrainConfig.from_dict(json.loads(RunLayout(root).config.read_text())["pretrain"])


def corpus_strings(corpora: list[CorpusArrays], prompts: list[str], place_kinds: tuple[str, ...] = (),
                   recoloured: CorpusArrays | None = None) -> tuple[set[str], set[str]]:
    """(teacher sentences, expressions) of the corpora, with every description a recolouring of ``recoloured``'s
    objects can give."""
    sentences, expressions = set(prompts), set()
    for arrays in corpora:
        more, exprs = arrays.strings(place_kinds)
        sentences |= more
        expressions |= exprs
    if recoloured is not None:
        sentences |= recolour_strings([obj for meta in recoloured.meta for obj in meta["objects"]])
    return sentences, expressions


def pretrain(config: PretrainConfig, resume: bool = False) -> Path:
    """Pre-train (or resume) a run; returns the last checkpoint directory. Every check runs before the run
    directory is written."""
    from sugar_policy.model.text import build_text_encoder
    from sugar_policy.pretrain.metrics import Validator, category_prompts

    rank, world = init_distributed()
    layout = RunLayout(config.out)
    if config.image_teacher is not None:  # the head's size is part of the config a resumed run is checked against
        from sugar_policy.pretrain.image_teacher import image_feature_dim

        dim = image_feature_dim(sub_corpus(config.data, "single"), config.image_teacher)
        config = replace(config, heads=replace(config.heads, image_teacher_dim=dim))
    config = replace(config, heads=replace(config.heads, place=config.places_per_scene > 0))
    resume = check_resumable(layout, config, resume, load_saved=saved_pretrain_config)
    train_corpora = {name: CorpusArrays(sub_corpus(config.data, name), config.grasp_min_width)
                     for name in ("single", "multi")}
    if config.image_teacher is not None:
        from sugar_policy.pretrain.image_teacher import load_image_features

        for arrays in train_corpora.values():
            arrays.image_features = load_image_features(arrays.root, config.image_teacher, len(arrays))
    val_corpora = {}
    if config.val_samples:
        val_corpora = {name: CorpusArrays(sub_corpus(config.data, f"val-{name}")) for name in ("single", "multi")}
    prompts = category_prompts(train_corpora["single"].root)
    encoder = build_text_encoder(config.text)
    bank = TextBank.build(*corpus_strings([*train_corpora.values(), *val_corpora.values()], prompts,
                                          place_kinds=config.trained_place_kinds,
                                          recoloured=train_corpora["single"] if config.recolour else None),
                          config.text, encoder=encoder)
    if bank.feature_dim != config.heads.text_teacher_dim:
        config = replace(config, heads=replace(config.heads, text_teacher_dim=bank.feature_dim))
    model_config = model_config_of(config, encoder.feature_dim)
    del encoder
    grouping = GroupingSpec(model_config.num_points, model_config.num_groups, model_config.group_size)
    dataset = PretrainData(config, train_corpora, bank, grouping, config.prep, config.trainer.seed,
                           config.min_instance_points, expressions_per_scene=config.expressions_per_scene,
                           places_per_scene=config.places_per_scene, place_kinds=config.place_kinds,
                           grasp_neighbours=config.loss.grasp_neighbours, recolour=config.recolour)
    validator = (Validator(val_corpora, bank, grouping, config, prompts) if val_corpora and rank == 0 else None)
    if config.freeze:  # a prefix that names nothing is an error before the run directory is written
        freeze_parameters(SugarPretrainModel(model_config, config.heads), config.freeze)
    # a resumed run starts from its own checkpoint (its config, init included, was checked to be the saved one)
    start = initial_weights(config.init, model_config, config.heads) if config.init and not resume else None
    if rank == 0:
        if not resume and layout.root.exists():
            layout.clear_unfinished()
        layout.root.mkdir(parents=True, exist_ok=True)
        from sugar_policy.bc.collect import git_commit

        write_json_atomic(layout.config, {"pretrain": config.to_dict(), "model": model_config.to_dict(),
                                          "commit": git_commit()})
    trainer = Trainer(config.trainer, layout, rank, world)

    def build() -> tuple[PretrainData, SugarPretrainModel]:
        model = SugarPretrainModel(model_config, config.heads)
        if start is not None:
            fresh = load_initial_weights(model, start)
            if fresh and rank == 0:
                tqdm.write(f"--init {config.init}: {len(fresh)} tensors start fresh ({', '.join(fresh)})")
        freeze_parameters(model, config.freeze)
        return dataset, model

    def save(model: SugarPretrainModel, directory: Path, step: int) -> None:
        save_pretrained_model(model, directory, step, config.text)

    def validate(model: SugarPretrainModel, step: int) -> dict[str, float]:
        with torch.no_grad():
            return validator(model)

    objective = PretrainObjective(config.loss, config.stage1_steps, config.trained_stage1_tasks)
    last = trainer.fit(build, PretrainBatch.collate, objective, save, resume=resume,
                       no_decay_names=NO_DECAY, on_checkpoint=validate if validator else None,
                       find_unused_parameters=True)
    if rank == 0:
        from sugar_policy.pretrain.curves import plot_curves

        tqdm.write(f"curves in {plot_curves(layout.root)}")
    return last
