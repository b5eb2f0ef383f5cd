"""benchmarks/leaderboard.py on tiny settings: the whole pipeline (demos, one run per arm and seed, evaluation,
results.json, leaderboard.md, leaderboard.png), a re-run that retrains nothing, and a refused change of recipe."""

import json
from dataclasses import replace

import pytest

pytest.importorskip("sapien")

from benchmarks.leaderboard import LeaderboardConfig, markdown, paired_bootstrap, run_leaderboard  # noqa: E402
from sugar_policy.model.pretrained import RunLayout  # noqa: E402
from sugar_policy.pretrain.run import PretrainConfig, pretrain  # noqa: E402
from sugar_policy.trainer import OptimConfig, TrainerConfig  # noqa: E402
from tests.unit.pretrain_corpus import write_pretrain_corpus  # noqa: E402

pytestmark = pytest.mark.sim
TASKS = ("SugarReachTarget-v0", "SugarPushButton-v0")


def test_the_pipeline_on_tiny_settings(tmp_path):
    corpus = write_pretrain_corpus(tmp_path / "corpus", single=4, multi=4, val=2)
    pretrain(PretrainConfig(data=str(corpus), out=str(tmp_path / "pre"), val_samples=0,
                            trainer=TrainerConfig(steps=2, batch_size=2, save_every=2, device="cpu",
                                                  optim=OptimConfig(warmup_steps=1))))
    config = LeaderboardConfig(out=str(tmp_path / "board"), pretrained=str(tmp_path / "pre"), tasks=TASKS, demos=1,
                               seeds=(0,), episodes=2, steps=2, workers=1, heldout_demos=1)
    results = run_leaderboard(config)
    board = tmp_path / "board"
    assert {(r["arm"], r["task"]) for r in results["runs"]} == {(a, t) for a in ("scratch", "pretrained")
                                                                for t in TASKS}
    for row in results["runs"]:
        assert len(row["heldout_position_cm"]) >= 1 and 0 <= row["heldout_keysteps_below_2cm"] <= 1
        assert len(row["heldout_rotation_deg"]) == len(row["heldout_position_cm"])
        assert all(0 <= angle <= 180 for angle in row["heldout_rotation_deg"])
        assert row["episodes"] == 2 and 0 <= row["ci95"][0] <= row["ci95"][1] <= 1 and row["recipe"]["recipe"]
    pretrained = json.loads((board / "runs" / "pretrained" / "seed_0" / "run" / "config.json").read_text())["train"]
    scratch = json.loads((board / "runs" / "scratch" / "seed_0" / "run" / "config.json").read_text())["train"]
    assert pretrained["trainer"]["optim"]["lr"] == pytest.approx(0.4 * scratch["trainer"]["optim"]["lr"])
    assert (board / "runs" / "pretrained" / "seed_0" / "run" / "init_report.json").exists()
    table = (board / "leaderboard.md").read_text()
    assert "pretrained − scratch" in table and "ReachTarget" in table and "RLBench" in table
    assert "Held-out position error" in table and "Held-out rotation error" in table
    assert all(row["train_steps"] == 2 for row in results["runs"]) and "time cap" not in table
    capped = [{**row, "train_steps": 1} if row["arm"] == "pretrained" else row for row in results["runs"]]
    warning = markdown(capped, config.arms(), (0,), TASKS, results["differences"], config)
    assert "the time cap ended these runs before the recipe's 2 steps" in warning
    assert "pretrained seed 0 at step 1" in warning and "scratch seed 0" not in warning
    assert (board / "leaderboard.png").stat().st_size > 1000
    assert json.loads((board / "results.json").read_text())["differences"]["pretrained"]["mean"]
    report = (board / "runs" / "scratch" / "seed_0" / "train_report.json").read_text()
    seconds = RunLayout(board / "runs" / "scratch" / "seed_0" / "run").training_seconds()
    assert json.loads(report)["run_train_minutes"] == pytest.approx(seconds / 60) and seconds > 0
    run_leaderboard(config)  # finished: nothing retrained
    assert (board / "runs" / "scratch" / "seed_0" / "train_report.json").read_text() == report
    with pytest.raises(SystemExit, match="another recipe"):
        run_leaderboard(LeaderboardConfig(**{**config.__dict__, "steps": 3}))
    with pytest.raises(ValueError, match="share seeds"):
        run_leaderboard(LeaderboardConfig(**{**config.__dict__, "out": str(tmp_path / "other"), "heldout_seed": 0}))
    from sugar_envs.observation import ObservationConfig
    from sugar_policy.bc.demo_format import DemoFormatError

    with pytest.raises(DemoFormatError, match="other env options"):  # the demos were made with the default clouds
        run_leaderboard(replace(config, observation=ObservationConfig(robot_points="gripper")))


def test_paired_bootstrap_of_identical_arms_is_zero():
    import numpy as np

    successes = {(arm, s, t): np.array([1.0, 0.0, 1.0]) for arm in ("a", "b") for s in (0, 1) for t in ("x", "y")}
    result = paired_bootstrap(successes, "a", "b", (0, 1), ("x", "y"), np.random.default_rng(0))
    assert result["mean"] == (0.0, 0.0, 0.0) and result["x"] == (0.0, 0.0, 0.0)
    successes[("a", 0, "x")] = np.array([1.0, 1.0, 1.0])
    point, low, high = paired_bootstrap(successes, "a", "b", (0, 1), ("x", "y"), np.random.default_rng(0))["x"]
    assert point == pytest.approx(100 / 6) and low <= point <= high


def test_parallel_runs_share_the_machine_and_scale_only_the_recipe_time_cap(tmp_path, monkeypatch):
    from benchmarks.leaderboard import Arm, run_config

    def trainer(**kw):
        config = LeaderboardConfig(out=str(tmp_path), tasks=TASKS, **kw)
        return run_config(config, TASKS, Arm("scratch", None), 0, tmp_path / "run", tmp_path / "demos").trainer

    assert trainer(parallel=1).minutes == 60.0 and trainer(parallel=2).minutes == 120.0
    assert trainer(parallel=2, minutes=30.0).minutes == 30.0
    assert trainer(parallel=2, quick=True).minutes == 14.0
    assert LeaderboardConfig(parallel=1).threads_per_run(2) is None
    with monkeypatch.context() as patch:
        patch.setattr("os.sched_getaffinity", lambda pid: {0, 1, 2, 3})
        assert LeaderboardConfig(parallel=2).threads_per_run(2) == 2
        assert LeaderboardConfig(parallel=2).threads_per_run(1) == 4  # a lone unfinished run gets every core
    with pytest.raises(ValueError, match="parallel"):
        LeaderboardConfig(parallel=0)


def test_unfinished_runs_train_side_by_side_after_the_finished_ones(tmp_path):
    from benchmarks.bc_runs import TRAIN_REPORT
    from benchmarks.leaderboard import Arm, run_root, training_batches

    arms = {name: Arm(name, None) for name in ("scratch", "pretrained", "added")}
    jobs = [(arm, seed) for seed in (0, 1) for arm in arms.values()]
    for arm in ("scratch", "pretrained"):
        for seed in (0, 1):
            run_root(tmp_path, arm, seed).mkdir(parents=True)
            (run_root(tmp_path, arm, seed) / TRAIN_REPORT).write_text("{}")
    batches = training_batches(jobs, tmp_path, 2)
    assert batches[-1] == [(arms["added"], 0), (arms["added"], 1)]
    assert sorted((arm.name, seed) for batch in batches for arm, seed in batch) == sorted(
        (arm.name, seed) for arm, seed in jobs)
    assert training_batches(jobs, tmp_path / "empty", 2)[0] == jobs[:2]  # a new board keeps a seed's arms together
    (run_root(tmp_path, "added", 0) / TRAIN_REPORT).parent.mkdir(parents=True)
    (run_root(tmp_path, "added", 0) / TRAIN_REPORT).write_text("{}")
    more = [(Arm("late", None), seed) for seed in (0, 1)]  # five finished: the new arm's two runs still pair
    assert training_batches([job for job in jobs if job != (arms["added"], 1)] + more, tmp_path, 2)[-1] == more


def test_checkpoint_selection_scores_the_last_checkpoints_on_validation_episodes(tmp_path):
    from benchmarks.bc_runs import SELECTION_FILE, ensure_demos, select_checkpoint, train_run
    from sugar_policy.bc.train import recipe_config

    task = TASKS[:1]
    ensure_demos(task, 1, tmp_path / "demos", 0)
    config = recipe_config("multitask-cpu", tasks=task, out=str(tmp_path / "run" / "run"), data=str(tmp_path / "demos"),
                           demos=1)
    train_run(replace(config, trainer=replace(config.trainer, steps=3, save_every=1)))
    best = select_checkpoint(tmp_path / "run" / "run", list(task), 2, episodes=2, seed=100)
    selection = json.loads((tmp_path / "run" / "selection" / SELECTION_FILE).read_text())
    assert sorted(selection["mean_success"]) == ["step_0000002", "step_0000003"]
    assert selection["selected"] == best.name and selection["mean_success"][best.name] == max(
        selection["mean_success"].values())
    report = json.loads((tmp_path / "run" / "selection" / best.name / f"{task[0]}.json").read_text())
    assert report["seeds"] == [100, 101] and report["checkpoint"] == str(best)
    with pytest.raises(ValueError, match="overlap"):
        LeaderboardConfig(select_checkpoints=2, select_seed=190, select_episodes=20)


def test_a_tie_in_selection_goes_to_the_later_checkpoint(tmp_path, monkeypatch):
    import benchmarks.bc_runs as bc_runs

    # a real board's tie: both sum to 152 of 200, but as floats the first mean is 0.76 and the second 0.7599999999999999
    counts = {"step_0010500": [20, 19, 20, 12, 15, 16, 2, 20, 8, 20],
              "step_0015000": [20, 20, 20, 16, 12, 17, 1, 19, 7, 20]}
    tasks = [f"task{i}" for i in range(10)]
    monkeypatch.setattr(bc_runs, "RunLayout", lambda run_dir: type(
        "Layout", (), {"intact_checkpoints": lambda self: [run_dir / "checkpoints" / name for name in counts]})())
    monkeypatch.setattr(bc_runs, "evaluate_run", lambda run_dir, tasks, episodes, seed, workers, checkpoint, out: {
        task: {"successes": n, "episodes": 20} for task, n in zip(tasks, counts[checkpoint.name], strict=True)})
    best = bc_runs.select_checkpoint(tmp_path / "run", tasks, 2, episodes=20, seed=100)
    assert best.name == "step_0015000"
    selection = json.loads((tmp_path / "selection" / bc_runs.SELECTION_FILE).read_text())
    assert selection["selected"] == "step_0015000"
    assert selection["mean_success"] == {"step_0010500": 0.76, "step_0015000": 0.76}


def test_the_selection_plot_marks_each_runs_choice(tmp_path):
    from benchmarks.bc_runs import SELECTION_FILE
    from benchmarks.leaderboard import plot_selection, run_root

    for arm in ("scratch", "pretrained"):
        for seed in (0, 1):
            root = run_root(tmp_path, arm, seed) / "selection"
            root.mkdir(parents=True)
            (root / SELECTION_FILE).write_text(json.dumps({"selected": "step_0000010", "mean_success": {
                "step_0000010": 0.5 + 0.1 * seed, "step_0000005": 0.4}}))
    plot_selection(tmp_path, ["scratch", "pretrained"], (0, 1), tmp_path / "selection.png")
    assert (tmp_path / "selection.png").stat().st_size > 1000
    (run_root(tmp_path, "pretrained", 1) / "selection" / SELECTION_FILE).unlink()
    with pytest.raises(FileNotFoundError):  # a run without a selection is an error, not a missing line
        plot_selection(tmp_path, ["scratch", "pretrained"], (0, 1), tmp_path / "other.png")
    assert not (tmp_path / "other.png").exists()


def test_the_table_names_the_checkpoints_that_selection_tested():
    config = LeaderboardConfig(tasks=TASKS, pretrained=None, seeds=(0, 1), select_checkpoints=10)
    step = {0: "step_0012000", 1: "step_0015000"}
    rows = [{"arm": "scratch", "seed": seed, "task": task, "successes": 1, "episodes": 2, "train_steps": 5,
             "checkpoint": f"/board/runs/scratch/seed_{seed}/run/checkpoints/{step[seed]}",
             "recipe": {"trainer": {"steps": 5}}} for seed in (0, 1) for task in TASKS]
    table = markdown(rows, config.arms(), (0, 1), TASKS, {}, config)
    assert ("best of its last 10 by mean success on 20 validation episodes per task from seed 100: scratch seed 0 "
            "step_0012000, seed 1 step_0015000.") in table
    unselected = markdown(rows, config.arms(), (0, 1), TASKS, {}, replace(config, select_checkpoints=0))
    assert "Tested checkpoints" not in unselected and "| scratch |" in unselected


def test_the_boards_cloud_options_reach_its_demos_policies_and_table(tmp_path):
    from benchmarks.bc_runs import ensure_demos, train_run
    from sugar_envs.observation import ObservationConfig
    from sugar_envs.options import EnvOptions
    from sugar_policy.bc.demo_format import DemoFile, demo_path
    from sugar_policy.bc.train import load_run_config, recipe_config

    task = TASKS[:1]
    env = EnvOptions(observation=ObservationConfig(robot_points="none"))
    ensure_demos(task, 1, tmp_path / "demos", 0, env=env)
    with DemoFile(demo_path(tmp_path / "demos", task[0]), task_id=task[0], env_options=env) as demo:
        assert demo.env_options.observation.robot_points == "none"
    config = recipe_config("multitask-cpu", tasks=task, out=str(tmp_path / "run" / "run"), data=str(tmp_path / "demos"),
                           demos=1)
    train_run(replace(config, trainer=replace(config.trainer, steps=1, save_every=1)))
    assert load_run_config(tmp_path / "run" / "run")[2] == env  # the policy evaluates on the clouds it learnt from
    board = LeaderboardConfig(tasks=TASKS, pretrained=None, seeds=(0,), observation=env.observation)
    rows = [{"arm": "scratch", "seed": 0, "task": t, "successes": 1, "episodes": 2, "train_steps": 5,
             "checkpoint": "c", "recipe": {"trainer": {"steps": 5}}} for t in TASKS]
    assert "clouds with robot_points=none;" in markdown(rows, board.arms(), (0,), TASKS, {}, board)
    default = replace(board, observation=ObservationConfig())
    assert "clouds with" not in markdown(rows, board.arms(), (0,), TASKS, {}, default)


def test_an_arm_can_leave_parts_of_its_init_fresh(tmp_path):
    from benchmarks.leaderboard import Arm, run_config

    config = LeaderboardConfig(out=str(tmp_path / "board"), tasks=TASKS, init=("fresh=sugar-cpu",),
                               init_skip=("fresh=encoder.tokenizer,decoder",))
    assert config.arms() == [Arm("scratch", None), Arm("pretrained", "sugar-cpu"),
                             Arm("fresh", "sugar-cpu", ("encoder.tokenizer", "decoder"))]
    train = run_config(config, TASKS, config.arms()[2], 0, tmp_path / "run", tmp_path / "demos")
    assert train.init == "sugar-cpu" and train.init_skip == ("encoder.tokenizer", "decoder")
    assert run_config(config, TASKS, config.arms()[1], 0, tmp_path / "run", tmp_path / "demos").init_skip == ()
    for bad in (("nobody=decoder",), ("scratch=decoder",), ("fresh=",), ("fresh=decoder", "fresh=encoder")):
        with pytest.raises(ValueError, match="init_skip"):
            LeaderboardConfig(tasks=TASKS, init=("fresh=sugar-cpu",), init_skip=bad)
    typo = LeaderboardConfig(out=str(tmp_path / "typo"), tasks=TASKS, init=("fresh=sugar-cpu",),
                             init_skip=("fresh=encoder.tokeniser",))
    with pytest.raises(ValueError, match="match no tensor"):
        run_leaderboard(typo)
    assert not (tmp_path / "typo").exists()  # refused before any demo is collected


def test_an_arm_can_have_a_side_tokenizer(tmp_path):
    from benchmarks.leaderboard import Arm, run_config

    config = LeaderboardConfig(tasks=TASKS, pretrained=None, init=("side=sugar-cpu",), side_tokenizer=("side",))
    assert config.arms() == [Arm("scratch", None), Arm("side", "sugar-cpu", side_tokenizer=True)]
    runs = [run_config(config, TASKS, arm, 0, tmp_path / "run", tmp_path / "demos") for arm in config.arms()]
    assert [run.side_tokenizer for run in runs] == [False, True]
    rows = [{"arm": arm.name, "seed": 0, "task": task, "successes": 1, "episodes": 2, "train_steps": 5,
             "recipe": {"trainer": {"steps": 5}}} for arm in config.arms() for task in TASKS]
    starts = markdown(rows, config.arms(), (0,), TASKS, {}, config)
    assert "side: sugar-cpu with a side tokenizer" in starts and "scratch: no init;" in starts
    with pytest.raises(ValueError, match="side_tokenizer names"):
        LeaderboardConfig(tasks=TASKS, pretrained=None, side_tokenizer=("pretrained",)).arms()


def test_an_arm_can_start_its_action_head_as_its_inits_place_head(tmp_path):
    from benchmarks.leaderboard import Arm, run_config

    config = LeaderboardConfig(tasks=TASKS, pretrained=None, init=("act=sugar-cpu-places",),
                               action_from_place=("act",))
    assert config.arms() == [Arm("scratch", None), Arm("act", "sugar-cpu-places", action_from_place=True)]
    runs = [run_config(config, TASKS, arm, 0, tmp_path / "run", tmp_path / "demos") for arm in config.arms()]
    assert [run.init_action_from_place for run in runs] == [False, True]
    rows = [{"arm": arm.name, "seed": 0, "task": task, "successes": 1, "episodes": 2, "train_steps": 5,
             "recipe": {"trainer": {"steps": 5}}} for arm in config.arms() for task in TASKS]
    assert "act: sugar-cpu-places with its place head as the action head" in markdown(rows, config.arms(), (0,),
                                                                                       TASKS, {}, config)
    with pytest.raises(ValueError, match="action_from_place names"):
        LeaderboardConfig(tasks=TASKS, pretrained=None, action_from_place=("scratch",)).arms()
    no_places = LeaderboardConfig(out=str(tmp_path / "none"), tasks=TASKS, pretrained="sugar-cpu",
                                  action_from_place=("pretrained",))
    with pytest.raises(ValueError, match="no place head"):
        run_leaderboard(no_places)
    assert not (tmp_path / "none").exists()  # refused before any demo is collected


def test_an_arm_can_train_its_fresh_and_loaded_parameters_at_their_own_rates(tmp_path):
    import tyro

    from benchmarks.leaderboard import Arm, run_config

    config = tyro.cli(LeaderboardConfig, args=["--pretrained", "None", "--init", "lp=sugar-cpu-places",
                                               "--fresh-lr-scale", "lp=1.0", "--hold-steps", "lp=1500",
                                               "--tasks", *TASKS])
    assert config.arms() == [Arm("scratch", None), Arm("lp", "sugar-cpu-places", fresh_lr_scale=1.0, hold_steps=1500)]
    runs = [run_config(config, TASKS, arm, 0, tmp_path / "run", tmp_path / "demos") for arm in config.arms()]
    assert [(run.init_fresh_lr_scale, run.init_hold_steps) for run in runs] == [(None, 0), (1.0, 1500)]
    rows = [{"arm": arm.name, "seed": 0, "task": task, "successes": 1, "episodes": 2, "train_steps": 5,
             "recipe": {"trainer": {"steps": 5}}} for arm in config.arms() for task in TASKS]
    assert ("lp: sugar-cpu-places, fresh parameters at 1.0x the recipe's lr, loaded weights held for 1500 steps"
            in markdown(rows, config.arms(), (0,), TASKS, {}, config))
    with pytest.raises(ValueError, match="no arm with an init"):
        LeaderboardConfig(tasks=TASKS, pretrained=None, hold_steps=("scratch=10",)).arms()
    with pytest.raises(ValueError, match="one entry per arm"):
        LeaderboardConfig(tasks=TASKS, hold_steps=("pretrained=10", "pretrained=20")).arms()
    with pytest.raises(ValueError, match="is not a float"):
        LeaderboardConfig(tasks=TASKS, fresh_lr_scale=("pretrained=fast",)).arms()


def test_repeated_init_flags_add_arms_instead_of_replacing_each_other():
    import tyro

    config = tyro.cli(LeaderboardConfig, args=["--init", "a=sugar-cpu", "--init", "b=sugar-cpu",
                                               "--init-skip", "a=decoder", "--init-skip", "b=encoder.tokenizer"])
    assert [(arm.name, arm.skip) for arm in config.arms()] == [
        ("scratch", ()), ("pretrained", ()), ("a", ("decoder",)), ("b", ("encoder.tokenizer",))]


def test_an_interrupted_board_keeps_the_tables_of_its_finished_seeds(tmp_path, monkeypatch):
    import benchmarks.leaderboard as board
    from benchmarks.bc_runs import TRAIN_REPORT

    trained, interrupt = [], {"seed 1": True}

    def fake_train(configs, threads):  # training as the board sees it: a report, a saved config; finished: skipped
        if any(c.trainer.seed == 1 for c in configs) and interrupt["seed 1"]:
            raise KeyboardInterrupt
        for c in configs:
            run = tmp_path / "board" / c.out
            if (run.parent / TRAIN_REPORT).exists():
                continue
            run.mkdir(parents=True, exist_ok=True)
            (run / "config.json").write_text(json.dumps({"train": {"trainer": {"steps": 2}}}))
            (run.parent / TRAIN_REPORT).write_text("{}")
            trained.append((c.init, c.trainer.seed))
        return [{"train_steps": 2} for _ in configs]

    def fake_eval(run_dir, tasks, episodes, seed, workers, checkpoint=None):
        won = 1.0 if "pretrained" in str(run_dir) else 0.0
        return {t: {"results": [{"success": won}] * episodes, "successes": int(won) * episodes, "episodes": episodes,
                    "checkpoint": str(run_dir), "commit": "c"} for t in tasks}

    monkeypatch.setattr(board, "ensure_demos", lambda *a, **k: None)
    monkeypatch.setattr(board, "train_runs", fake_train)
    monkeypatch.setattr(board, "evaluate_run", fake_eval)
    monkeypatch.setattr(board, "run_config", lambda config, tasks, arm, seed, run_dir, demos: replace(
        board.recipe_config(config.recipe, tasks=tasks, out=str(run_dir.relative_to(tmp_path / "board")),
                            data="demos", demos=1, init=arm.init), trainer=TrainerConfig(steps=2, seed=seed)))
    config = LeaderboardConfig(out=str(tmp_path / "board"), tasks=TASKS, demos=1, seeds=(0, 1), episodes=2,
                               heldout_demos=0, workers=1)
    with pytest.raises(KeyboardInterrupt):  # the second seed never finishes
        run_leaderboard(config)
    partial = json.loads((tmp_path / "board" / "results.json").read_text())
    assert partial["complete"] is False and partial["seeds"] == [0]
    assert {(r["arm"], r["seed"]) for r in partial["runs"]} == {("scratch", 0), ("pretrained", 0)}
    assert partial["differences"]["pretrained"]["mean"][0] == pytest.approx(100.0)
    table = (tmp_path / "board" / "leaderboard.md").read_text()
    assert table.startswith("**Partial board: seed(s) 0 of 0, 1 finished**") and "1 seed(s)" in table
    assert (tmp_path / "board" / "leaderboard.png").stat().st_size > 1000
    interrupt["seed 1"] = False
    results = run_leaderboard(config)  # the re-run trains only seed 1 and writes the whole board
    assert [seed for _, seed in trained] == [0, 0, 1, 1]
    assert results["complete"] is True and results["seeds"] == [0, 1]
    table = (tmp_path / "board" / "leaderboard.md").read_text()
    assert "Partial" not in table and "2 seed(s)" in table
