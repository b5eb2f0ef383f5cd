"""Every task's id and keystep limit, read from the source of ``sugar_envs/tasks/`` without importing it.

This is what lets ``import sugar_envs`` register every task with Gymnasium by string entry point while loading
no simulator: each task module's ``@register_task("SugarX-v0", keystep_limit=K, ...)`` is found with ``ast``,
so the task id and ``keystep_limit`` must be literals there. The task classes themselves are imported on first
use (``sugar_envs.registry``); ``register_task`` checks that what it is given agrees with what was read here.
"""

from __future__ import annotations

import ast
import importlib.util
import re
from dataclasses import dataclass
from functools import cache
from pathlib import Path

TASK_ID_PATTERN = re.compile(r"^Sugar[A-Z][A-Za-z]*-v\d+$")
TASK_PACKAGE = "sugar_envs.tasks"
KEYSTEP_ENTRY_POINT = "sugar_envs.keystep_env:KeystepEnv"
EPISODE_GUARD = "sugar_envs.wrappers:EpisodeGuard"
"""Applied by ``gymnasium.make`` outside ``TimeLimit``: no step after a truncation (the env refuses the rest)."""
DECORATOR = "register_task"


@dataclass(frozen=True)
class TaskSource:
    """What a task module declares in its ``@register_task`` decorator."""

    id: str
    """Gymnasium id of the keystep env, e.g. ``SugarPickLift-v0``."""
    keystep_limit: int
    """Episode length in keysteps (Gymnasium's ``TimeLimit``)."""
    module: str
    """Dotted name of the module defining the task; importing it registers the full ``TaskSpec``."""


def check_task_id(task_id) -> None:
    if not (isinstance(task_id, str) and TASK_ID_PATTERN.match(task_id)):
        raise ValueError(f"task id {task_id!r} must look like 'SugarName-v0'")


def check_keystep_limit(task_id: str, keystep_limit) -> None:
    if not (isinstance(keystep_limit, int) and not isinstance(keystep_limit, bool) and keystep_limit >= 1):
        raise ValueError(f"{task_id}: keystep_limit must be an int >= 1, got {keystep_limit!r}")


def read_task_sources(path: Path, module: str) -> list[TaskSource]:
    """The tasks that the Python file ``path`` (module ``module``) declares with ``@register_task``."""
    tree = ast.parse(Path(path).read_text(), filename=str(path))
    found = []
    for node in ast.walk(tree):
        if not isinstance(node, ast.ClassDef):
            continue
        for decorator in node.decorator_list:
            if isinstance(decorator, ast.Call) and _called_name(decorator.func) == DECORATOR:
                found.append(_task_source(decorator, path, module))
    return found


def scan_tasks(modules: dict[str, Path]) -> dict[str, TaskSource]:
    """Task id -> source of every task declared in ``modules`` (dotted name -> file); raises on a duplicate."""
    sources: dict[str, TaskSource] = {}
    for module, path in modules.items():
        for source in read_task_sources(path, module):
            if source.id in sources:
                raise ValueError(f"task {source.id!r} is declared twice: in {sources[source.id].module} and "
                                 f"{module}")
            sources[source.id] = source
    return sources


def task_modules() -> dict[str, Path]:
    """Dotted name -> source file of every module in ``sugar_envs/tasks/`` (found without executing them)."""
    from sugar_envs.tasks import TASK_MODULES

    modules = {}
    for name in TASK_MODULES:
        module = f"{TASK_PACKAGE}.{name}"
        modules[module] = Path(importlib.util.find_spec(module).origin)
    return modules


@cache
def task_sources() -> dict[str, TaskSource]:
    """Task id -> ``TaskSource`` of every task in ``sugar_envs/tasks/``, sorted by id."""
    return dict(sorted(scan_tasks(task_modules()).items()))


def task_ids() -> list[str]:
    """Sorted ids of every task (no task module is imported)."""
    return list(task_sources())


def register_with_gymnasium() -> None:
    """Register each task's keystep env with Gymnasium by string entry point, truncated at its keystep limit."""
    import gymnasium
    from gymnasium.envs.registration import WrapperSpec

    guard = WrapperSpec(name="EpisodeGuard", entry_point=EPISODE_GUARD, kwargs={})
    for source in task_sources().values():
        gymnasium.register(id=source.id, entry_point=KEYSTEP_ENTRY_POINT, kwargs={"task": source.id},
                           max_episode_steps=source.keystep_limit, additional_wrappers=(guard,))


def _called_name(func: ast.expr) -> str | None:
    if isinstance(func, ast.Name):
        return func.id
    if isinstance(func, ast.Attribute):
        return func.attr
    return None


def _task_source(decorator: ast.Call, path: Path, module: str) -> TaskSource:
    where = f"{path}:{decorator.lineno}"
    if not decorator.args:
        raise ValueError(f"{where}: @{DECORATOR} needs the task id as its first argument")
    task_id = _literal(decorator.args[0], "the task id", where)
    limits = [k.value for k in decorator.keywords if k.arg == "keystep_limit"]
    if len(limits) != 1:
        raise ValueError(f"{where}: @{DECORATOR} needs keystep_limit= as a keyword")
    keystep_limit = _literal(limits[0], "keystep_limit", where)
    try:
        check_task_id(task_id)
        check_keystep_limit(task_id, keystep_limit)
    except ValueError as error:
        raise ValueError(f"{where}: {error}") from None
    return TaskSource(task_id, keystep_limit, module)


def _literal(node: ast.expr, what: str, where: str):
    try:
        return ast.literal_eval(node)
    except ValueError:
        raise ValueError(f"{where}: {what} of @{DECORATOR} must be a literal (it is read from the source without "
                         f"importing the task), got {ast.unparse(node)!r}") from None
