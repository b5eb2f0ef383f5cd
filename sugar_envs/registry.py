"""The task registry: one ``@register_task`` per task file.

Registering builds a frozen ``TaskSpec``, registers the low-level ManiSkill env (joint control, for ManiSkill's
own tools) as ``<Name>LowLevel-v0`` and the keystep env with Gymnasium under the task id, so both
``import sugar_envs; gymnasium.make("SugarPickLift-v0")`` and ``gymnasium.make("sugar_envs:SugarPickLift-v0")``
work. Truncation at the keystep limit is Gymnasium's ``TimeLimit`` (``max_episode_steps=`` overrides it).
"""

from __future__ import annotations

import re
from collections.abc import Callable
from dataclasses import dataclass

import gymnasium
from mani_skill.utils.registration import register_env

TASK_ID_PATTERN = re.compile(r"^Sugar[A-Z][A-Za-z]*-v\d+$")


@dataclass(frozen=True)
class TaskSpec:
    id: str
    """Gymnasium id of the keystep env, e.g. ``SugarPickLift-v0``."""
    env_cls: type
    """The ManiSkill task class (a ``SugarTaskEnv`` subclass)."""
    keystep_limit: int
    """Default episode length in keysteps (Hiveformer's per-task limit)."""
    instruction_templates: tuple[str, ...]
    """Instruction paraphrases; the first is the evaluation instruction."""
    num_variations: int
    """Number of variations (variation ids are 0 .. num_variations - 1)."""
    keep_table: bool = False
    """Whether the observation keeps the table points (slide-block: its target lies on the table)."""

    @property
    def lowlevel_id(self) -> str:
        name, version = self.id.rsplit("-", 1)
        return f"{name}LowLevel-{version}"

    @property
    def expert(self) -> Callable:
        """``expert(task_env) -> list of keystep actions``, from privileged state after reset."""
        return self.env_cls.expert_keysteps


TASKS: dict[str, TaskSpec] = {}


def register_task(task_id: str, *, keystep_limit: int, instructions: tuple[str, ...] | list[str],
                  variations: int, keep_table: bool = False):
    """Class decorator registering a task; raises on a duplicate or malformed id."""
    if not TASK_ID_PATTERN.match(task_id):
        raise ValueError(f"task id {task_id!r} must look like 'SugarName-v0'")
    if keystep_limit < 1 or variations < 1 or not instructions:
        raise ValueError(f"{task_id}: keystep_limit and variations must be >= 1 and instructions non-empty")

    def decorate(cls: type) -> type:
        if task_id in TASKS:
            raise ValueError(f"task {task_id!r} is already registered (by {TASKS[task_id].env_cls.__qualname__})")
        spec = TaskSpec(task_id, cls, keystep_limit, tuple(instructions), variations, keep_table)
        cls.spec = spec
        register_env(spec.lowlevel_id)(cls)
        gymnasium.register(id=task_id, entry_point="sugar_envs.keystep_env:KeystepEnv",
                           kwargs={"task": task_id}, max_episode_steps=keystep_limit)
        TASKS[task_id] = spec
        return cls

    return decorate


def get_task(task_id: str) -> TaskSpec:
    try:
        return TASKS[task_id]
    except KeyError:
        raise KeyError(f"unknown task {task_id!r}; registered: {sorted(TASKS)}") from None


def task_ids() -> list[str]:
    return sorted(TASKS)
