"""RLBench-style language-conditioned keystep tasks on ManiSkill3 + SAPIEN.

``import sugar_envs`` loads no simulator: it registers every task with Gymnasium by string entry point, from the
ids and keystep limits read from the task files' source (``gymnasium.make("SugarPickLift-v0")``, or
``gymnasium.make("sugar_envs:SugarPickLift-v0")`` without importing it first). The task classes load on first
use: ``get_task(task_id)``, or ``TASKS`` (every spec, sorted by id).
"""

from sugar_envs.vulkan import configure_vulkan_for_cpu

# every submodule import runs this file first, so this is before any of them imports SAPIEN
configure_vulkan_for_cpu()

from sugar_envs.catalog import register_with_gymnasium, task_ids  # noqa: E402
from sugar_envs.observation import ObservationConfig  # noqa: E402
from sugar_envs.options import EnvOptions  # noqa: E402
from sugar_envs.registry import TaskSpec, Variations, get_task, register_task  # noqa: E402

register_with_gymnasium()

__version__ = "0.1.0"
__all__ = ["TASKS", "EnvOptions", "ObservationConfig", "TaskSpec", "Variations", "get_task", "register_task",
           "task_ids", "__version__"]


def __getattr__(name: str):
    if name == "TASKS":  # a function call behind an attribute: it imports every task module
        from sugar_envs.registry import all_tasks

        return all_tasks()
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
