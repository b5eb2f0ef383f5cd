import importlib

import gymnasium
import pytest

import sugar_envs
from sugar_envs.registry import TASKS, register_task
from sugar_envs.tasks import TASK_MODULES


def test_every_task_module_registers_a_task():
    registered_modules = {spec.env_cls.__module__ for spec in TASKS.values()}
    for name in TASK_MODULES:
        assert f"sugar_envs.tasks.{name}" in registered_modules, f"tasks/{name}.py registers no task"


def test_specs_are_complete_and_registered_with_gymnasium():
    assert {"SugarReachTarget-v0", "SugarPickLift-v0"} <= set(sugar_envs.task_ids())
    for task_id, spec in TASKS.items():
        assert spec.id == task_id and spec.keystep_limit >= 1 and spec.num_variations >= 1
        assert spec.instruction_templates and callable(spec.expert)
        assert gymnasium.spec(task_id).max_episode_steps == spec.keystep_limit
        assert spec.lowlevel_id in gymnasium.registry


def test_duplicate_registration_raises():
    spec = TASKS["SugarReachTarget-v0"]
    with pytest.raises(ValueError, match="already registered"):
        register_task(spec.id, keystep_limit=1, instructions=("x",), variations=1)(type("Copy", (), {}))


def test_malformed_ids_and_limits_raise():
    with pytest.raises(ValueError, match="must look like"):
        register_task("pick-lift", keystep_limit=1, instructions=("x",), variations=1)
    with pytest.raises(ValueError, match="keystep_limit"):
        register_task("SugarNew-v0", keystep_limit=0, instructions=("x",), variations=1)


def test_spec_is_frozen():
    spec = TASKS["SugarPickLift-v0"]
    with pytest.raises(AttributeError):
        spec.keystep_limit = 10


@pytest.mark.parametrize("task_id", sorted(TASKS))
def test_task_docstring_has_the_convention_sections(task_id):
    doc = importlib.import_module(TASKS[task_id].env_cls.__module__).__doc__
    for section in ("Task description", "Instructions", "Randomisations", "Success conditions", "Keysteps"):
        assert f"**{section}" in doc, f"{task_id}: docstring lacks '{section}'"
