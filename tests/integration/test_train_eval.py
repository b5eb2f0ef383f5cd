"""sugar-bc train / eval end to end on a tiny collection (CPU, seconds)."""

import csv
import json
import shutil
import subprocess
import sys

import pytest
import torch

pytest.importorskip("mani_skill")

from sugar_policy.bc.collect import CollectConfig, collect  # noqa: E402
from sugar_policy.bc.train import TrainConfig, load_run_config, train  # noqa: E402
from sugar_policy.cli import main as sugar_bc  # noqa: E402
from sugar_policy.model.config import PRESETS  # noqa: E402
from sugar_policy.model.policy import SugarPolicy  # noqa: E402
from sugar_policy.model.pretrained import RunLayout, load_matching_parameters  # noqa: E402
from sugar_policy.trainer import OptimConfig, TrainerConfig  # noqa: E402

pytestmark = pytest.mark.sim
TASK = "SugarReachTarget-v0"


@pytest.fixture(scope="module")
def demos(tmp_path_factory):
    directory = tmp_path_factory.mktemp("demos")
    collect(CollectConfig(tasks=(TASK,), demos=3, out=str(directory)))
    return directory


def config(demos, out, steps=6, lr=OptimConfig.lr, **overrides):
    trainer = TrainerConfig(steps=steps, batch_size=2, log_every=2, save_every=3, seed=0,
                            optim=OptimConfig(lr=lr, warmup_steps=2))
    return TrainConfig(**{"tasks": (TASK,), "out": str(out), "demos": 3, "data": str(demos), "trainer": trainer,
                          **overrides})


def weights(run) -> dict:
    return SugarPolicy.from_pretrained(run).state_dict()


def test_train_writes_config_checkpoints_and_logs_and_resumes(demos, tmp_path):
    run = tmp_path / "run"
    train(config(demos, run))
    train_config, model_config, env_options = load_run_config(run)
    assert train_config.trainer.steps == 6 and model_config == PRESETS["cpu"] and env_options.robot_mesh == "lowpoly"
    assert sorted(p.name for p in (run / "checkpoints").iterdir()) == ["latest", "step_0000003", "step_0000006"]
    assert RunLayout(run).latest() == run / "checkpoints" / "step_0000006"
    assert sorted(p.name for p in (run / "checkpoints" / "step_0000006").iterdir()) == [
        "model.safetensors", "policy.json", "trainer_state.pt"]
    rows = (run / "metrics.csv").read_text().splitlines()
    assert rows[0].startswith("step,total") and [r.split(",")[0] for r in rows[1:]] == ["2", "4", "6"]
    assert list((run / "tb").iterdir())
    with pytest.raises(FileExistsError, match="already holds a run"):
        train(config(demos, run))
    with pytest.raises(ValueError, match=r"differs.*trainer\.optim\.lr"):
        train(config(demos, run, lr=1e-3, steps=8), resume=True)
    train(config(demos, run, steps=8), resume=True)
    assert SugarPolicy.from_pretrained(run).step == 8
    assert (run / "metrics.csv").read_text().splitlines()[-1].split(",")[0] == "8"


def test_resuming_gives_the_weights_of_an_uninterrupted_run(demos, tmp_path):
    train(config(demos, tmp_path / "whole"))
    whole = weights(tmp_path / "whole")
    layout = RunLayout(tmp_path / "whole")  # as if killed right after the step-3 checkpoint
    shutil.rmtree(layout.step_dir(6))
    layout.mark_latest(layout.step_dir(3))
    train(config(demos, tmp_path / "whole"), resume=True)
    resumed = weights(tmp_path / "whole")
    assert all(torch.equal(whole[k], resumed[k]) for k in whole)


def test_same_seed_gives_the_same_weights(demos, tmp_path):
    states = []
    for name in ("a", "b"):
        train(config(demos, tmp_path / name, steps=4))
        states.append(weights(tmp_path / name))
    assert all(torch.equal(states[0][k], states[1][k]) for k in states[0])


def test_init_loads_parameters_by_name_and_shape(demos, tmp_path):
    train(config(demos, tmp_path / "source", steps=2))
    model = SugarPolicy(PRESETS["cpu"])
    report = load_matching_parameters(model, tmp_path / "source")
    assert report["shape_mismatch"] == [] and report["not_in_checkpoint"] == []
    other = SugarPolicy(PRESETS["cpu"].__class__(**{**PRESETS["cpu"].to_dict(), "pointnet_widths": (32, 64, 96)}))
    report = load_matching_parameters(other, tmp_path / "source")
    assert "encoder.tokenizer.local_part.weight" in report["shape_mismatch"]
    assert "encoder.blocks.0.attn.q.weight" in report["loaded"]
    train(config(demos, tmp_path / "init", steps=2, init=str(tmp_path / "source")))
    assert json.loads((tmp_path / "init" / "init_report.json").read_text())["shape_mismatch"] == []
    train(config(demos, tmp_path / "part", steps=2, init=str(tmp_path / "source"), init_skip=("decoder",)))
    report = json.loads((tmp_path / "part" / "init_report.json").read_text())
    assert report["skipped"] and all(name.startswith("decoder.") for name in report["skipped"])
    with pytest.raises(ValueError, match="match no tensor"):
        train(config(demos, tmp_path / "typo", steps=2, init=str(tmp_path / "source"), init_skip=("decodr",)))
    assert not (tmp_path / "typo").exists()


def test_the_action_head_can_start_as_the_shipped_place_head(demos, tmp_path):
    from safetensors import safe_open

    from sugar_policy.model.policy import OFFSET_ROWS
    from sugar_policy.model.pretrained import resolve_weights_dir

    train(config(demos, tmp_path / "act", steps=1, init="sugar-cpu-places", init_action_from_place=True))
    report = json.loads((tmp_path / "act" / "init_report.json").read_text())
    assert "act_token" in report["from_place_head"] and "text_proj.weight" in report["loaded"]
    with safe_open(str(resolve_weights_dir("sugar-cpu-places") / "model.safetensors"), "pt") as shipped:
        place_token = shipped.get_tensor("place_token").float()
        place_bias = shipped.get_tensor("place_offset.2.bias").float()
    policy = SugarPolicy.from_pretrained(tmp_path / "act")
    # one optimiser step at a learning rate of 4e-5 moves each value far less than 1e-3
    assert torch.allclose(policy.act_token, place_token, atol=1e-3)
    assert torch.allclose(policy.head[2].bias[OFFSET_ROWS], place_bias, atol=1e-3)
    assert (policy.act_token - place_token).abs().max() > 0  # and it trained


def test_held_pretrained_weights_stay_while_the_fresh_head_trains_and_the_run_resumes(demos, tmp_path):
    run = tmp_path / "held"
    options = {"init": "sugar-cpu-places", "init_hold_steps": 4, "init_fresh_lr_scale": 1.0}
    train(config(demos, run, **options))
    start = SugarPolicy(PRESETS["cpu"])
    load_matching_parameters(start, "sugar-cpu-places")
    start, layout = start.state_dict(), RunLayout(run)
    held, whole = weights(layout.step_dir(3)), weights(run)
    parameters = {name for name, _ in SugarPolicy(PRESETS["cpu"]).named_parameters()}
    loaded = set(json.loads((run / "init_report.json").read_text())["loaded"]) & parameters  # not batch-norm stats
    assert len(loaded) > 100 and all(torch.equal(held[name], start[name]) for name in loaded)
    assert not torch.equal(held["head.0.weight"], start["head.0.weight"])
    assert not torch.equal(whole["encoder.blocks.0.attn.q.weight"], start["encoder.blocks.0.attn.q.weight"])
    rows = list(csv.DictReader((run / "metrics.csv").read_text().splitlines()))
    assert float(rows[0]["lr"]) == 0 and float(rows[-1]["lr"]) > 0  # the held group's lr is the one logged
    shutil.rmtree(layout.step_dir(6))  # as if killed after step 3: the groups are rebuilt from init_report.json
    layout.mark_latest(layout.step_dir(3))
    train(config(demos, run, **options), resume=True)
    resumed = weights(run)
    assert all(torch.equal(whole[k], resumed[k]) for k in whole)


def test_a_trained_policy_runs_in_a_plain_gymnasium_loop(demos, tmp_path):
    train(config(demos, tmp_path / "run", steps=2))
    policy = SugarPolicy.from_pretrained(tmp_path / "run")
    env = policy.env_options.make(TASK)
    obs, info = env.reset(seed=300)
    policy.reset(seed=300)
    done = False
    while not done:
        obs, reward, terminated, truncated, info = env.step(policy.select_action(obs))
        done = terminated or truncated
    env.close()
    assert obs["keystep"][0] == 1 and isinstance(info["success"], bool) and reward == float(info["success"])


def test_eval_writes_per_task_json_and_a_picture(demos, tmp_path, capsys):
    train(config(demos, tmp_path / "run", steps=2))
    assert sugar_bc(["eval", "--checkpoint", str(tmp_path / "run"), "--episodes", "2", "--seed", "200",
                     "--record", "1"]) == 0
    report = json.loads((tmp_path / "run" / "eval" / f"{TASK}.json").read_text())
    assert report["episodes"] == 2 and report["seeds"] == [200, 201] and 0 <= report["ci95"][0] <= report["ci95"][1]
    assert report["step"] == 2 and len(report["results"]) == 2
    for episode in report["results"]:  # one trace entry per keystep; the last one's task state is the episode's
        trace = episode["trace"]
        assert len(trace) == episode["keysteps"] >= 1 and trace[-1]["task_state"]["success"] == episode["success"]
        assert all(len(t["action"]) == 8 and t["position_error_m"] >= 0 and t["attempts"] >= 1 for t in trace)
        assert isinstance(trace[0]["task_state"]["distance"], float)  # ReachTarget's own condition, a plain float
    assert (tmp_path / "run" / "eval" / f"{TASK}_seed200.png").exists()
    assert "95% CI" in capsys.readouterr().out


def test_torchrun_two_gloo_ranks_stay_identical(demos, tmp_path):
    command = [sys.executable, "-m", "torch.distributed.run", "--nproc_per_node", "2", "--master_port", "29533",
               "-m", "sugar_policy.cli", "train", "--tasks", TASK, "--demos", "3", "--data", str(demos),
               "--steps", "3", "--batch-size", "1", "--out", str(tmp_path / "ddp"), "--threads", "1",
               "--device", "cpu"]
    out = subprocess.run(command, capture_output=True, text=True, timeout=600)
    assert out.returncode == 0, out.stderr[-3000:]
    checksums = json.loads((tmp_path / "ddp" / "ddp_sync.json").read_text())["checksums"]
    assert len(checksums) == 2 and checksums[0] == checksums[1]


def test_heldout_reports_per_keystep_errors(demos, tmp_path, capsys):
    train(config(demos, tmp_path / "run", steps=2))
    assert sugar_bc(["heldout", "--checkpoint", str(tmp_path / "run"), "--data", str(demos)]) == 0
    report = json.loads((tmp_path / "run" / "heldout" / f"{TASK}.json").read_text())
    assert report["demos"] == 3 and report["step"] == 2 and [r["keystep"] for r in report["keysteps"]] == [0]
    row = report["keysteps"][0]
    assert row["samples"] == 3 and 0 <= row["within_1cm"] <= row["within_2cm"] <= 1
    assert row["position_median_cm"] > 0 and 0 <= row["rotation_median_deg"] <= 180
    assert 0 <= row["tilt_median_deg"] <= 180 and 0 <= row["turn_median_deg"] <= 180
    assert 0 <= row["heatmap_near_target"] <= 1
    assert "pos cm" in (printed := capsys.readouterr().out) and "turn" in printed
    assert sugar_bc(["heldout", "--checkpoint", str(tmp_path / "run"), "--data", str(tmp_path / "nowhere")]) == 2
