"""RLBench-style language-conditioned keystep tasks on ManiSkill3 + SAPIEN.

``import sugar_envs`` registers every task with Gymnasium (``gymnasium.make("SugarPickLift-v0")``).
"""

from sugar_envs.vulkan import configure_vulkan_for_cpu

configure_vulkan_for_cpu()  # before SAPIEN is imported

from sugar_envs import robot as _robot  # noqa: E402,F401  (registers the Panda variants)
from sugar_envs import tasks as _tasks  # noqa: E402,F401  (registers every task)
from sugar_envs.observation import ObservationConfig  # noqa: E402
from sugar_envs.registry import TASKS, TaskSpec, get_task, register_task, task_ids  # noqa: E402

__version__ = "0.1.0"
__all__ = ["TASKS", "ObservationConfig", "TaskSpec", "get_task", "register_task", "task_ids", "__version__"]
