"""The task catalog read from source, and what ``register_task`` refuses (no task module is imported)."""

import ast
from pathlib import Path

import gymnasium
import pytest

import sugar_envs
from sugar_envs.catalog import KEYSTEP_ENTRY_POINT, scan_tasks, task_modules, task_sources
from sugar_envs.colors import COLOURS
from sugar_envs.registry import TaskSpec, Variations, register_task


def test_every_task_module_declares_a_task():
    declaring = {source.module for source in task_sources().values()}
    for module in task_modules():
        assert module in declaring, f"{module} declares no @register_task"


def test_task_ids_are_sorted_and_registered_with_gymnasium_at_their_limit():
    ids = sugar_envs.task_ids()
    assert ids == sorted(ids) and {"SugarReachTarget-v0", "SugarPickLift-v0"} <= set(ids)
    for task_id, source in task_sources().items():
        spec = gymnasium.spec(task_id)
        assert source.id == task_id and source.keystep_limit >= 1
        assert spec.max_episode_steps == source.keystep_limit
        assert spec.entry_point == KEYSTEP_ENTRY_POINT and spec.kwargs == {"task": task_id}


@pytest.mark.parametrize("module", sorted(task_modules()))
def test_task_docstring_has_the_convention_sections(module):
    doc = ast.get_docstring(ast.parse(task_modules()[module].read_text()))
    for section in ("Task description", "Instructions", "Randomisations", "Success conditions", "Keysteps"):
        assert f"**{section}" in doc, f"{module}: docstring lacks '{section}'"


def _task_file(directory: Path, name: str, decorator: str) -> tuple[str, Path]:
    path = directory / f"{name}.py"
    path.write_text(f"LIMIT = 3\n\n\n@{decorator}\nclass Task:\n    pass\n")
    return f"fake.{name}", path


def test_scan_reads_literal_ids_and_limits(tmp_path):
    modules = dict([_task_file(tmp_path, "a", 'register_task("SugarA-v0", keystep_limit=3, variations=V)'),
                    _task_file(tmp_path, "b", 'registry.register_task("SugarB-v1", keystep_limit=7)')])
    sources = scan_tasks(modules)
    assert [(s.id, s.keystep_limit, s.module) for s in sources.values()] == [("SugarA-v0", 3, "fake.a"),
                                                                             ("SugarB-v1", 7, "fake.b")]


@pytest.mark.parametrize("decorator, message", [
    ('register_task("SugarA-v0", keystep_limit=LIMIT)', "keystep_limit of @register_task must be a literal"),
    ('register_task(TASK_ID, keystep_limit=3)', "the task id of @register_task must be a literal"),
    ('register_task("SugarA-v0")', "needs keystep_limit="),
    ('register_task(keystep_limit=3)', "needs the task id"),
    ('register_task("pick-lift", keystep_limit=3)', "must look like"),
    ('register_task("SugarA-v0", keystep_limit=0)', "keystep_limit must be an int >= 1"),
])
def test_scan_rejects_what_it_cannot_read_with_the_place(tmp_path, decorator, message):
    module, path = _task_file(tmp_path, "a", decorator)
    with pytest.raises(ValueError, match=message) as error:
        scan_tasks({module: path})
    assert str(error.value).startswith(f"{path}:4: ")


def test_scan_rejects_a_task_declared_twice(tmp_path):
    modules = dict([_task_file(tmp_path, "a", 'register_task("SugarA-v0", keystep_limit=3)'),
                    _task_file(tmp_path, "b", 'register_task("SugarA-v0", keystep_limit=3)')])
    with pytest.raises(ValueError, match="declared twice: in fake.a and fake.b"):
        scan_tasks(modules)


def test_malformed_ids_limits_and_instructions_raise():
    one = Variations.single()
    with pytest.raises(ValueError, match="must look like"):
        register_task("pick-lift", keystep_limit=1, instructions=("x",), variations=one)
    with pytest.raises(ValueError, match="keystep_limit"):
        register_task("SugarNew-v0", keystep_limit=0, instructions=("x",), variations=one)
    with pytest.raises(ValueError, match="instructions must be non-empty"):
        register_task("SugarNew-v0", keystep_limit=1, instructions=(), variations=one)
    with pytest.raises(ValueError, match="must be a Variations"):
        register_task("SugarNew-v0", keystep_limit=1, instructions=("x",), variations=3)
    with pytest.raises(ValueError, match=r"fields \['c'\] are not filled by the none variations"):
        register_task("SugarNew-v0", keystep_limit=1, instructions=("reach the {c} target",), variations=one)


def test_register_task_refuses_what_the_source_scan_did_not_read():
    one = Variations.single()
    with pytest.raises(ValueError, match="was not found in the source of sugar_envs.tasks"):
        register_task("SugarNew-v0", keystep_limit=1, instructions=("x",), variations=one)(type("New", (), {}))
    in_test_module = type("Copy", (), {})
    with pytest.raises(ValueError, match="but the source scan read sugar_envs.tasks.reach_target"):
        register_task("SugarReachTarget-v0", keystep_limit=1, instructions=("x",), variations=one)(in_test_module)
    same_module = type("Copy", (), {"__module__": "sugar_envs.tasks.reach_target"})
    with pytest.raises(ValueError, match="keystep_limit=5, but the source scan read .* keystep_limit=1"):
        register_task("SugarReachTarget-v0", keystep_limit=5, instructions=("x",), variations=one)(same_module)


def test_variations_fill_their_words_into_the_templates():
    colours = Variations.colours(COLOURS)
    assert colours.kind == "colour" and len(colours) == len(COLOURS)
    assert colours.fill("reach the {c} target", 3) == "reach the green target"
    shelves = Variations("shelf", ("s", "o"), (("bottom", "first"), ("top", "second")))
    assert shelves.fill("the {s} shelf", 1) == "the top shelf" and shelves.fill("the {o} shelf", 0) == "the first shelf"
    single = Variations.single()
    assert len(single) == 1 and single.fill("get the umbrella", 0) == "get the umbrella"
    with pytest.raises(ValueError, match=r"shelf variations \[1\]: need one word for each"):
        Variations("shelf", ("s",), (("bottom",), ("top", "third")))
    with pytest.raises(ValueError, match="need at least one variation"):
        Variations("colour", ("c",), ())


def test_spec_counts_variations_and_fills_every_paraphrase():
    spec = TaskSpec("SugarNew-v0", object, 2, ("push the {c} button", "press the {c} button"),
                    Variations.colours(COLOURS[:4]))
    assert spec.num_variations == 4 and spec.lowlevel_id == "SugarNewLowLevel-v0"
    assert spec.instructions(1) == ["push the maroon button", "press the maroon button"]
    with pytest.raises(AttributeError):
        spec.keystep_limit = 10
