"""``sugar-bc`` is built from the config dataclasses: help from field docstrings, every field reachable, earlier
spellings of the README's commands still parse."""

import ast
import inspect
import re
from dataclasses import fields, is_dataclass

import pytest

from sugar_envs.observation import ObservationConfig
from sugar_envs.options import EnvOptions
from sugar_policy.bc.collect import CollectConfig
from sugar_policy.bc.evaluate import EvalConfig
from sugar_policy.bc.train import TrainConfig
from sugar_policy.cli import COMMANDS, TrainCommand, main, parse_command
from sugar_policy.model.config import TextConfig
from sugar_policy.trainer import OptimConfig, TrainerConfig


def help_text(command: str, capsys, monkeypatch) -> str:
    monkeypatch.setenv("COLUMNS", "400")
    assert main([command, "--help"]) == 0
    return " ".join(re.sub("[│─╭╮╰╯]", " ", capsys.readouterr().out).split())  # tyro draws boxes; compare words


def field_docstrings(cls) -> dict[str, str]:
    """The string literal under each field of a dataclass (what tyro shows as help)."""
    body = ast.parse(inspect.getsource(cls)).body[0].body
    docs = {}
    for node, after in zip(body, body[1:], strict=False):
        if isinstance(node, ast.AnnAssign) and isinstance(after, ast.Expr) and isinstance(after.value, ast.Constant):
            docs[node.target.id] = after.value.value
    return docs


def leaf_fields(cls):
    """(dataclass, field name) of every non-dataclass field, nested configs included."""
    for f in fields(cls):
        default = f.default_factory() if callable(f.default_factory) else f.default
        if is_dataclass(default):
            yield from leaf_fields(type(default))
        else:
            yield cls, f.name


@pytest.mark.parametrize("command, config", [("train", TrainConfig), ("collect", CollectConfig),
                                             ("eval", EvalConfig)])
def test_every_config_field_has_an_option_whose_help_is_its_docstring(command, config, capsys, monkeypatch):
    text = help_text(command, capsys, monkeypatch)
    for cls, name in leaf_fields(config):
        flag = name.replace("_", "-")
        assert re.search(rf"--(\w+\.)?{flag}\b", text), f"--{flag} missing from sugar-bc {command} --help"
        first_words = " ".join(field_docstrings(cls)[name].split()[:4])
        assert first_words in text, (cls.__name__, name, first_words)


def test_the_readme_train_command_parses_to_the_config_it_names():
    command = parse_command("train", ["--tasks", "SugarReachTarget-v0", "--demos", "10", "--preset", "cpu",
                                      "--steps", "1500", "--minutes", "15", "--out", "runs/reach", "--lr", "3e-4",
                                      "--text-backend", "minilm", "--workers", "2", "--resume", "--threads", "1"])
    expected = TrainConfig(tasks=("SugarReachTarget-v0",), out="runs/reach", demos=10, preset="cpu",
                           text=TextConfig(backend="minilm"),
                           trainer=TrainerConfig(steps=1500, minutes=15.0, num_workers=2,
                                                 optim=OptimConfig(lr=3e-4)))
    assert command == TrainCommand(config=expected, resume=True, threads=1)


def test_collect_options_reach_the_env_options():
    config = parse_command("collect", ["--tasks", "all", "--demos", "3", "--out", "d", "--num-points", "1024",
                                       "--robot-mesh", "full", "--max-retries", "3", "--workers", "2"])
    assert config.env == EnvOptions(observation=ObservationConfig(num_points=1024), robot_mesh="full",
                                    max_retries=3)
    assert config.workers == 2 and config.tasks == ("all",)


def test_bad_values_are_errors_with_the_field_named(capsys):
    assert main(["train", "--tasks", "SugarReachTarget-v0", "--out", "x", "--steps", "0"]) == 2
    assert "steps must be >= 1, got 0" in capsys.readouterr().err
    assert main(["train", "--tasks", "NoSuchTask-v0", "--out", "x", "--data", "d"]) == 2
    assert "unknown task" in capsys.readouterr().err
    assert main(["eval", "--checkpoint", "run", "--episodes", "0"]) == 2
    assert "episodes must be >= 1" in capsys.readouterr().err
    assert main(["collect", "--tasks", "all", "--out", "d", "--max-failures", "-1"]) == 2
    assert "max_failures must be >= 0" in capsys.readouterr().err
    assert main(["nonsense"]) == 2 and set(COMMANDS) <= set(capsys.readouterr().err.split())


def test_an_option_given_twice_is_an_error_not_a_silent_last_one_wins(capsys):
    assert main(["train", "--tasks", "SugarReachTarget-v0", "--out", "x", "--init", "sugar-cpu",
                 "--init-skip", "decoder", "--init_skip=encoder.tokenizer"]) == 2
    assert "--init-skip is given twice" in capsys.readouterr().err
    assert main(["eval", "--checkpoint", "run", "--tasks", "A", "--tasks", "B"]) == 2
    assert "--tasks is given twice" in capsys.readouterr().err
    config = parse_command("train", ["--tasks", "SugarReachTarget-v0", "--out", "x", "--init", "sugar-cpu",
                                     "--init-skip", "decoder", "encoder.tokenizer"]).config
    assert config.init_skip == ("decoder", "encoder.tokenizer")


def test_the_place_head_start_needs_an_init_that_has_one(capsys, tmp_path):
    config = parse_command("train", ["--tasks", "SugarReachTarget-v0", "--out", "x", "--init", "sugar-cpu-places",
                                     "--init-action-from-place"]).config
    assert config.init_action_from_place and config.init == "sugar-cpu-places"
    assert main(["train", "--tasks", "SugarReachTarget-v0", "--out", "x", "--data", "d",
                 "--init-action-from-place"]) == 2
    assert "init_action_from_place needs init" in capsys.readouterr().err
    # sugar-cpu was pre-trained without places: refused before the run directory is written
    out = tmp_path / "run"
    assert main(["train", "--tasks", "SugarReachTarget-v0", "--out", str(out), "--data", str(tmp_path),
                 "--init", "sugar-cpu", "--init-action-from-place"]) == 2
    assert "sugar-cpu has no place head" in capsys.readouterr().err and not out.exists()
