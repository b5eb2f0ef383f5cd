"""The task registry: one ``@register_task`` per task file, whose specs load on first use.

``import sugar_envs`` registers every keystep env with Gymnasium from the ids and keystep limits read from the
task files' source (``sugar_envs.catalog``), so neither ``gymnasium.make("SugarPickLift-v0")`` after
``import sugar_envs`` nor ``gymnasium.make("sugar_envs:SugarPickLift-v0")`` needs the task classes up front.
``get_task`` imports the one task module it needs and ``all_tasks`` every one; importing a task module runs its
``@register_task``, which builds the frozen ``TaskSpec`` and registers the low-level ManiSkill env (joint
control, for ManiSkill's own tools) as ``<Name>LowLevel-v0``. Truncation at the keystep limit is Gymnasium's
``TimeLimit`` (``max_episode_steps=`` overrides it).
"""

from __future__ import annotations

import importlib
import string
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from types import MappingProxyType

from sugar_envs.catalog import TASK_PACKAGE, check_keystep_limit, check_task_id, task_ids, task_sources


@dataclass(frozen=True)
class Variations:
    """What a task's variation ids mean, and the words each fills into its instruction templates."""

    kind: str
    """What a variation changes: ``colour``, ``shelf``, or ``none`` for a task with a single variation."""
    fields: tuple[str, ...] = ()
    """The instruction template fields a variation fills, e.g. ``("c",)`` for ``{c}``."""
    words: tuple[tuple[str, ...], ...] = ((),)
    """Per variation id, the word for each of ``fields``; its length is the number of variations."""

    def __post_init__(self) -> None:
        if not self.words:
            raise ValueError(f"{self.kind} variations: need at least one variation")
        bad = [i for i, words in enumerate(self.words) if len(words) != len(self.fields)]
        if bad:
            raise ValueError(f"{self.kind} variations {bad}: need one word for each of the fields {self.fields}")

    @classmethod
    def single(cls) -> Variations:
        """One variation, nothing to fill in."""
        return cls("none")

    @classmethod
    def colours(cls, colours: Sequence) -> Variations:
        """Variation i = ``colours[i]`` (``sugar_envs.colors.Colour``), its name filling ``{c}``."""
        return cls("colour", ("c",), tuple((colour.name,) for colour in colours))

    def __len__(self) -> int:
        return len(self.words)

    def fill(self, template: str, variation: int) -> str:
        """``template`` with the words of ``variation``."""
        return template.format(**dict(zip(self.fields, self.words[variation], strict=True)))


@dataclass(frozen=True)
class TaskSpec:
    """Everything the registry knows about a task, declared by its ``@register_task``."""

    id: str
    """Gymnasium id of the keystep env, e.g. ``SugarPickLift-v0``."""
    env_cls: type
    """The ManiSkill task class (a ``SugarTaskEnv`` subclass)."""
    keystep_limit: int
    """Default episode length in keysteps (the benchmark's per-task limit, docs/tasks.md)."""
    instruction_templates: tuple[str, ...]
    """Instruction paraphrases; the first is the evaluation instruction."""
    variations: Variations
    """What the variation ids mean and what they fill into the instruction templates."""
    keep_table: bool = False
    """Whether the observation keeps the table points (slide-block: its target lies on the table)."""

    @property
    def num_variations(self) -> int:
        """Number of variations (variation ids are 0 .. num_variations - 1)."""
        return len(self.variations)

    @property
    def lowlevel_id(self) -> str:
        name, version = self.id.rsplit("-", 1)
        return f"{name}LowLevel-{version}"

    @property
    def expert(self) -> Callable:
        """``expert(task_env) -> list of keystep actions``, from privileged state after reset."""
        return self.env_cls.expert_keysteps

    def instructions(self, variation: int) -> list[str]:
        """Every paraphrase of the instruction for ``variation`` (the first is the evaluation one)."""
        return [self.variations.fill(template, variation) for template in self.instruction_templates]


_REGISTERED: dict[str, TaskSpec] = {}


def register_task(task_id: str, *, keystep_limit: int, instructions: tuple[str, ...] | list[str],
                  variations: Variations, keep_table: bool = False):
    """Class decorator registering a task of ``sugar_envs/tasks/``; raises on a duplicate or malformed id, on
    instruction fields the variations do not fill, and where the source scan read something else."""
    check_task_id(task_id)
    check_keystep_limit(task_id, keystep_limit)
    if not instructions:
        raise ValueError(f"{task_id}: instructions must be non-empty")
    if not isinstance(variations, Variations):
        raise ValueError(f"{task_id}: variations must be a Variations, got {variations!r}")
    unfilled = sorted({name for template in instructions for _, name, _, _ in string.Formatter().parse(template)
                       if name is not None} - set(variations.fields))
    if unfilled:
        raise ValueError(f"{task_id}: instruction fields {unfilled} are not filled by the {variations.kind} "
                         f"variations (fields {list(variations.fields)})")

    def decorate(cls: type) -> type:
        _check_against_source(task_id, keystep_limit, cls)
        if task_id in _REGISTERED:
            raise ValueError(f"task {task_id!r} is already registered (by {_REGISTERED[task_id].env_cls.__qualname__})")
        from mani_skill.utils.registration import register_env

        spec = TaskSpec(task_id, cls, keystep_limit, tuple(instructions), variations, keep_table)
        cls.task_spec = spec
        register_env(spec.lowlevel_id)(cls)
        _REGISTERED[task_id] = spec
        return cls

    return decorate


def get_task(task_id: str) -> TaskSpec:
    """The spec of ``task_id``, importing its task module on first use."""
    source = task_sources().get(task_id)
    if source is None:
        raise KeyError(f"unknown task {task_id!r}; registered: {task_ids()}")
    importlib.import_module(source.module)
    return _REGISTERED[task_id]


def all_tasks() -> Mapping[str, TaskSpec]:
    """Task id -> spec of every task, sorted by id (imports every task module)."""
    return MappingProxyType({task_id: get_task(task_id) for task_id in task_ids()})


def _check_against_source(task_id: str, keystep_limit: int, cls: type) -> None:
    """``import sugar_envs`` registered the Gymnasium id from the source scan: the decorator must agree with it."""
    source = task_sources().get(task_id)
    if source is None:
        raise ValueError(f"task {task_id!r} ({cls.__module__}.{cls.__qualname__}) was not found in the source of "
                         f"{TASK_PACKAGE}: tasks are declared there with a literal @register_task(...) decorator")
    if source.module != cls.__module__ or source.keystep_limit != keystep_limit:
        raise ValueError(f"task {task_id!r}: registered by {cls.__module__} with keystep_limit={keystep_limit}, "
                         f"but the source scan read {source.module} with keystep_limit={source.keystep_limit}")
