"""The imported task registry: it agrees with the source scan, and every low-level ManiSkill env works."""

import gymnasium
import pytest

pytest.importorskip("mani_skill")

import sugar_envs  # noqa: E402
from sugar_envs.catalog import task_modules, task_sources  # noqa: E402
from sugar_envs.registry import Variations, register_task  # noqa: E402
from sugar_envs.vulkan import has_nvidia_device  # noqa: E402

pytestmark = pytest.mark.sim


def test_every_task_module_registers_a_task():
    registered_modules = {spec.env_cls.__module__ for spec in sugar_envs.TASKS.values()}
    assert registered_modules == set(task_modules())


def test_scanned_metadata_equals_the_imported_specs():
    tasks = sugar_envs.TASKS
    assert list(tasks) == sugar_envs.task_ids()
    for task_id, source in task_sources().items():
        spec = tasks[task_id]
        assert (spec.id, spec.keystep_limit, spec.env_cls.__module__) == (source.id, source.keystep_limit,
                                                                          source.module)
        assert spec.env_cls.task_spec is spec


def test_specs_are_complete_and_registered_with_gymnasium():
    for task_id, spec in sugar_envs.TASKS.items():
        assert spec.id == task_id and spec.keystep_limit >= 1 and spec.num_variations >= 1
        assert spec.instruction_templates and callable(spec.expert)
        assert gymnasium.spec(task_id).max_episode_steps == spec.keystep_limit
        assert spec.lowlevel_id in gymnasium.registry
        assert sugar_envs.get_task(task_id) is spec


def test_instructions_fill_each_variation_into_every_paraphrase():
    assert sugar_envs.get_task("SugarPickLift-v0").instructions(3)[0] == \
        "pick up the green block and lift it up to the target"
    assert sugar_envs.get_task("SugarPushButton-v0").instructions(0)[0] == "push the maroon button"
    assert sugar_envs.get_task("SugarPutMoney-v0").instructions(1)[2] == \
        "place the stack of bank notes on the middle shelf of the safe"
    take = sugar_envs.get_task("SugarTakeMoney-v0").instructions(2)
    assert take[0] == "take the money out of the top shelf and place it on the table"
    assert take[5] == "get the money from the third shelf"
    for spec in sugar_envs.TASKS.values():
        every = [spec.instructions(v) for v in range(spec.num_variations)]
        assert all(len(paraphrases) == len(spec.instruction_templates) for paraphrases in every)
        assert len({paraphrases[0] for paraphrases in every}) == spec.num_variations  # variations differ
        assert all("{" not in text for paraphrases in every for text in paraphrases)


def test_duplicate_registration_raises():
    spec = sugar_envs.get_task("SugarReachTarget-v0")
    copy = type("Copy", (), {"__module__": spec.env_cls.__module__})
    with pytest.raises(ValueError, match="already registered"):
        register_task(spec.id, keystep_limit=spec.keystep_limit, instructions=("x",),
                      variations=Variations.single())(copy)


def test_spec_is_frozen():
    spec = sugar_envs.get_task("SugarPickLift-v0")
    with pytest.raises(AttributeError):
        spec.keystep_limit = 10


@pytest.mark.parametrize("task_id", sugar_envs.task_ids())
def test_lowlevel_env_makes_and_resets_through_gymnasium(task_id):
    spec = sugar_envs.get_task(task_id)  # importing the task registers its low-level env
    env = gymnasium.make(spec.lowlevel_id, render_backend="gpu" if has_nvidia_device() else "cpu")
    try:
        task = env.unwrapped
        assert task.spec.id == spec.lowlevel_id and task.task_spec is spec  # Gymnasium's spec beside ours
        for seed in (0, 1):
            env.reset(seed=seed)
            assert task.variation == 0 and task.instructions() == spec.instructions(0)
            assert "success" in task.evaluate()
    finally:
        env.close()
