"""The leaderboard: one multi-task policy over every registered task per arm and training seed, from the same demos
with the same recipe, evaluated on the same episodes; pre-trained against scratch.

    python benchmarks/leaderboard.py                       # scratch and sugar-cpu, 10 demos, 3 seeds, 50 episodes
    python benchmarks/leaderboard.py --quick               # two tasks, one seed, 10 episodes, 7-minute runs
    python benchmarks/leaderboard.py --init runs/my-pretrain --init other=runs/other   # more arms
    python benchmarks/leaderboard.py --init fresh-tok=sugar-cpu --init-skip fresh-tok=encoder.tokenizer

Arms: ``scratch`` (no init) and ``pretrained`` (``--pretrained``, the shipped ``sugar-cpu``) by default; each
``--init [NAME=]RUN_OR_NAME`` adds one, and ``--init-skip NAME=PREFIX[,PREFIX...]`` leaves parts of its init
fresh (``sugar-bc train --init-skip``); ``--side-tokenizer NAME`` gives arm ``NAME`` a second, fresh patch embedding
(``sugar-bc train --side-tokenizer``); ``--action-from-place NAME`` starts arm ``NAME``'s [act] token and position
head as its init's place head (``sugar-bc train --init-action-from-place``); ``--fresh-lr-scale NAME=S`` and
``--hold-steps NAME=N`` set how arm ``NAME``'s fresh and loaded parameters train (``sugar-bc train
--init-fresh-lr-scale``, ``--init-hold-steps``). Every arm trains with ``--recipe``
(``multitask-cpu``) on ``--demos`` demos per task (variation 0, from seed ``--demo-seed``), for each of
``--seeds``; an arm with an init trains at the recipe's ``init_lr_scale`` times its learning rate, as SUGAR does,
and the run config records it. Each trained policy is evaluated on ``--episodes`` scenes per task from seed
``--eval-seed`` with the task's keystep limit and the env's retries.

Under ``--out`` (``outputs/leaderboard``): ``demos/``, ``runs/<arm>/seed_<s>/`` (run, eval, train report),
``results.json`` (every run and task: successes, episodes, Wilson 95% interval, checkpoint, commit, recipe),
``leaderboard.md`` (tasks as columns, arms as rows, mean +- std over seeds, and each arm minus scratch with a 95%
interval from a paired bootstrap over seeds and episodes) and ``leaderboard.png``. A re-run skips finished runs,
resumes an unfinished training, refuses a run made with another recipe, and writes its files atomically; while
seeds are still to train, the files cover the finished seeds and say they are partial.
"""

from __future__ import annotations

import json
import os
import time
from dataclasses import asdict, dataclass, field, fields, replace
from pathlib import Path

import numpy as np
import tyro

from benchmarks.bc_runs import (
    SELECTION_FILE,
    ensure_demos,
    evaluate_run,
    heldout_run,
    is_trained,
    select_checkpoint,
    train_runs,
)
from sugar_envs.files import save_figure_atomic, write_json_atomic
from sugar_envs.observation import ObservationConfig
from sugar_envs.options import EnvOptions
from sugar_policy.bc.collect import git_commit
from sugar_policy.bc.train import RECIPES, check_init_skip, recipe_config
from sugar_policy.model.pretrained import require_place_head

QUICK_TASKS = ("SugarReachTarget-v0", "SugarPushButton-v0")
QUICK_MINUTES = 7.0
"""Training cap of each ``--quick`` run: two arms, demos and evaluation in about 20 minutes on 2 cores."""
BOOTSTRAP_SAMPLES = 2000
PAPER_REFERENCE = (("SUGAR, scratch", 85.9), ("SUGAR, pre-trained (ShapeNet multi-object)", 93.0),
                   ("SUGAR, pre-trained (ensemble multi-object)", 93.0), ("PolarNet", 89.8), ("Hiveformer", 83.3))
"""Ten-task mean success (%) published in the SUGAR paper (Table 4): RLBench scenes, 100 demos per task."""


@dataclass(frozen=True)
class Arm:
    """One row of the board: a name, the weights its policies start from (None: scratch) and the parts of them
    left fresh."""

    name: str
    init: str | None
    skip: tuple[str, ...] = ()
    side_tokenizer: bool = False
    action_from_place: bool = False
    fresh_lr_scale: float | None = None
    hold_steps: int = 0


@dataclass(frozen=True)
class LeaderboardConfig:
    """Pre-trained against scratch on every registered task."""

    out: str = "outputs/leaderboard"
    """Folder of demos, runs and results."""
    recipe: str = "multitask-cpu"
    """Training recipe of every arm (``sugar-bc train --recipe``)."""
    pretrained: str | None = "sugar-cpu"
    """Init of the ``pretrained`` arm (None: no such arm)."""
    # repeated flags append (``--init a --init b``) rather than the last one silently replacing the others
    init: tyro.conf.UseAppendAction[tuple[str, ...]] = ()
    """More arms, each ``NAME=RUN_OR_NAME`` or ``RUN_OR_NAME`` (named after it); one flag per arm."""
    init_skip: tyro.conf.UseAppendAction[tuple[str, ...]] = ()
    """Parts of an arm's init that start fresh, each ``NAME=PREFIX[,PREFIX...]``: arm ``NAME`` loads its init
    without the tensors under those dotted name prefixes (``sugar-bc train --init-skip``)."""
    side_tokenizer: tyro.conf.UseAppendAction[tuple[str, ...]] = ()
    """Arms, by name, whose policies get a second, fresh patch embedding added to their init's
    (``sugar-bc train --side-tokenizer``); one flag per arm."""
    action_from_place: tyro.conf.UseAppendAction[tuple[str, ...]] = ()
    """Arms, by name, whose [act] token and position head start as their init's place head
    (``sugar-bc train --init-action-from-place``); one flag per arm."""
    fresh_lr_scale: tyro.conf.UseAppendAction[tuple[str, ...]] = ()
    """``NAME=S``: arm ``NAME`` trains its fresh parameters at S times the recipe's learning rate
    (``sugar-bc train --init-fresh-lr-scale``); one flag per arm."""
    hold_steps: tyro.conf.UseAppendAction[tuple[str, ...]] = ()
    """``NAME=N``: arm ``NAME`` holds its loaded weights for the first N steps while its fresh ones train
    (``sugar-bc train --init-hold-steps``); one flag per arm."""
    tasks: tuple[str, ...] | None = None
    """Tasks (default: every registered task; ``--quick``: two)."""
    demos: int = 10
    """Demos per task (variation 0)."""
    demo_seed: int = 0
    """Seed of the first demo."""
    seeds: tuple[int, ...] = (0, 1, 2)
    """Training seeds of every arm (``--quick``: the first)."""
    observation: ObservationConfig = field(default_factory=ObservationConfig)
    """How every demo's and evaluation episode's cloud is made (the same for all arms; the policies keep it), for
    example ``--observation.robot-points gripper``."""
    episodes: int = 50
    """Evaluation episodes per task (``--quick``: 10)."""
    eval_seed: int = 200
    """Seed of the first evaluation episode (the protocol's test scenes)."""
    select_checkpoints: int = 0
    """Checkpoint selection as the protocol does: each run's last N checkpoints are scored on validation episodes
    and the best is tested (0: the last checkpoint is tested). Off by default: each candidate costs as many episodes
    as ``select_episodes`` (20) per task, 40% of the default test's 50."""
    select_seed: int = 100
    """Seed of the first validation episode (the protocol's: 100)."""
    select_episodes: int = 20
    """Validation episodes per task and candidate (the protocol's: 20)."""
    heldout_demos: int = 20
    """Held-out demos per task for every run's teacher-forced keystep errors (``sugar-bc heldout``; 0: none)."""
    heldout_seed: int = 1000
    """Seed of the first held-out demo (no training demo or evaluation episode uses it)."""
    steps: int | None = None
    """Training steps (None: the recipe's)."""
    minutes: float | None = None
    """Training time cap per run in minutes (None: the recipe's)."""
    batch_size: int | None = None
    """Batch size (None: the recipe's)."""
    workers: int = 2
    """Processes for collecting demos and evaluating."""
    parallel: int = 2
    """Trainings at once, each in its own process on 1/parallel of the cores; the recipe's time cap (not an
    explicit ``--minutes``) is scaled by it, as each run gets that share of the machine. Steps decide the result."""
    quick: bool = False
    """Two tasks, one seed, 10 episodes, 7 minutes of training per run (each still overridable)."""

    def __post_init__(self) -> None:
        if self.recipe not in RECIPES:
            raise ValueError(f"unknown recipe {self.recipe!r}; choose one of {sorted(RECIPES)}")
        for name, low in (("demos", 1), ("episodes", 1), ("workers", 1), ("parallel", 1), ("select_episodes", 1),
                          ("select_checkpoints", 0), ("heldout_demos", 0)):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or value < low:
                raise ValueError(f"{name} must be an int >= {low}, got {value!r}")
        validation = range(self.select_seed, self.select_seed + self.select_episodes)
        test = range(self.eval_seed, self.eval_seed + self.episodes)
        if self.select_checkpoints and (validation.start < test.stop and test.start < validation.stop):
            raise ValueError(f"validation episodes {validation.start}-{validation.stop - 1} overlap the test "
                             f"episodes {test.start}-{test.stop - 1}; choose another --select-seed")
        if not self.seeds or len(set(self.seeds)) != len(self.seeds):
            raise ValueError(f"seeds must be distinct and at least one, got {self.seeds}")
        names = [arm.name for arm in self.arms()]
        if len(set(names)) != len(names):
            raise ValueError(f"arm names must be distinct, got {names}")

    def arms(self) -> list[Arm]:
        """Every arm, scratch first."""
        arms = [Arm("scratch", None)]
        if self.pretrained is not None:
            arms.append(Arm("pretrained", self.pretrained))
        for entry in self.init:
            name, _, source = entry.rpartition("=")
            arms.append(Arm(name or Path(source).name, source))
        unknown = set(self.side_tokenizer) - {arm.name for arm in arms}
        if unknown:
            raise ValueError(f"side_tokenizer names {sorted(unknown)}, which are no arm ({[a.name for a in arms]})")
        with_init = {arm.name for arm in arms if arm.init is not None}
        unknown = set(self.action_from_place) - with_init
        if unknown:
            raise ValueError(f"action_from_place names {sorted(unknown)}, which are no arm with an init "
                             f"({[arm.name for arm in arms[1:]]})")
        skips = named_values(self.init_skip, "init_skip", prefix_list, with_init)
        fresh_lr = named_values(self.fresh_lr_scale, "fresh_lr_scale", float, with_init)
        hold = named_values(self.hold_steps, "hold_steps", int, with_init)
        return [replace(arm, skip=skips.get(arm.name, ()), side_tokenizer=arm.name in self.side_tokenizer,
                        action_from_place=arm.name in self.action_from_place,
                        fresh_lr_scale=fresh_lr.get(arm.name), hold_steps=hold.get(arm.name, 0)) for arm in arms]

    def task_list(self) -> tuple[str, ...]:
        import sugar_envs

        if self.tasks:
            unknown = [t for t in self.tasks if t not in sugar_envs.task_ids()]
            if unknown:
                raise ValueError(f"unknown tasks {unknown}; registered: {sugar_envs.task_ids()}")
            return tuple(self.tasks)
        return QUICK_TASKS if self.quick else tuple(sugar_envs.task_ids())

    def seed_list(self) -> tuple[int, ...]:
        return self.seeds[:1] if self.quick else self.seeds

    def episode_count(self) -> int:
        return min(self.episodes, 10) if self.quick else self.episodes

    def threads_per_run(self, pending: int) -> int | None:
        """Torch threads of each of ``pending`` trainings run side by side (None: one training at a time, torch's
        default); a batch with fewer unfinished runs than ``parallel`` shares the cores among those."""
        if self.parallel == 1:
            return None
        return max(1, len(os.sched_getaffinity(0)) // max(1, min(self.parallel, pending)))


def named_values(entries: tuple[str, ...], option: str, cast, arms: set[str]) -> dict:
    """``NAME=VALUE`` entries of ``option`` as {arm name: cast(VALUE)}; one per arm, each naming one of ``arms``."""
    values = {}
    for entry in entries:
        name, _, value = entry.partition("=")
        if not name or not value or name in values:
            raise ValueError(f"{option} entries must be NAME=VALUE with one entry per arm, got {entries}")
        if name not in arms:
            raise ValueError(f"{option} names {name!r}, which is no arm with an init ({sorted(arms)})")
        try:
            values[name] = cast(value)
        except ValueError:
            raise ValueError(f"{option}: {value!r} of arm {name!r} is not a {cast.__name__}") from None
    return values


def prefix_list(value: str) -> tuple[str, ...]:
    """``PREFIX[,PREFIX...]`` as a tuple of prefixes."""
    prefixes = tuple(p for p in value.split(",") if p)
    if not prefixes:
        raise ValueError(value)
    return prefixes


def run_config(config: LeaderboardConfig, tasks: tuple[str, ...], arm: Arm, seed: int, run_dir: Path, demos: Path):
    overrides = {"tasks": tasks, "out": str(run_dir), "data": str(demos), "demos": config.demos, "init": arm.init,
                 "init_skip": arm.skip, "side_tokenizer": arm.side_tokenizer,
                 "init_action_from_place": arm.action_from_place, "init_fresh_lr_scale": arm.fresh_lr_scale,
                 "init_hold_steps": arm.hold_steps}
    base = recipe_config(config.recipe, **overrides)
    trainer = base.trainer
    changes = {"seed": seed}
    minutes = QUICK_MINUTES if config.quick else trainer.minutes
    if minutes is not None:  # each of the parallel runs gets 1/parallel of the machine
        changes["minutes"] = minutes * config.parallel
    for name in ("steps", "minutes", "batch_size"):
        if getattr(config, name) is not None:
            changes[name] = getattr(config, name)
    return replace(base, trainer=replace(trainer, **changes))


def paired_bootstrap(successes: dict, arm: str, base: str, seeds: tuple[int, ...], tasks: tuple[str, ...],
                     rng: np.random.Generator) -> dict[str, tuple[float, float, float]]:
    """Per task and for the task mean: (difference of mean success, 2.5%, 97.5%) of ``arm`` - ``base`` in points,
    resampling seeds (the same for both arms) and, within each, episodes (the same scenes for both arms).

    ``successes[(arm, seed, task)]`` is the (episodes,) 0/1 array in episode order."""
    seeds_array = np.asarray(seeds)
    episodes = len(successes[(base, seeds[0], tasks[0])])
    draws = {task: [] for task in tasks}
    means = []
    for _ in range(BOOTSTRAP_SAMPLES):
        picked_seeds = rng.choice(seeds_array, size=len(seeds_array), replace=True)
        per_task = []
        for task in tasks:
            differences = []
            for seed in picked_seeds:
                picked = rng.integers(0, episodes, size=episodes)
                a = successes[(arm, int(seed), task)][picked].mean()
                b = successes[(base, int(seed), task)][picked].mean()
                differences.append(a - b)
            per_task.append(100 * float(np.mean(differences)))
            draws[task].append(per_task[-1])
        means.append(float(np.mean(per_task)))
    out = {}
    for task in tasks:
        point = 100 * float(np.mean([successes[(arm, s, task)].mean() - successes[(base, s, task)].mean()
                                     for s in seeds]))
        out[task] = (point, *np.percentile(draws[task], [2.5, 97.5]).tolist())
    point = float(np.mean([out[t][0] for t in tasks]))
    out["mean"] = (point, *np.percentile(means, [2.5, 97.5]).tolist())
    return out


def refuse_shared_seeds(tasks: tuple[str, ...], train: Path, heldout: Path) -> None:
    """ValueError when a held-out demo has the seed of a training demo (collection skips seeds the expert fails, so
    the seed ranges are checked on the files)."""
    from sugar_policy.bc.demo_format import DemoFile, demo_path

    for task in tasks:
        with DemoFile(demo_path(train, task), task_id=task) as a, DemoFile(demo_path(heldout, task), task_id=task) as b:
            shared = sorted(set(a.seeds) & set(b.seeds))
        if shared:
            raise ValueError(f"{task}: held-out demos share seeds {shared[:5]} with the training demos; "
                             "choose another --heldout-seed")


def keystep_summary(report: dict | None) -> dict:
    """A run's held-out errors on one task: per-keystep median position (cm) and rotation (degrees) errors, and the
    share of keysteps whose median position error lies below 2 cm (empty without held-out demos)."""
    if report is None:
        return {}
    positions = [row["position_median_cm"] for row in report["keysteps"]]
    rotations = [row["rotation_median_deg"] for row in report["keysteps"]]
    return {"heldout_position_cm": positions, "heldout_rotation_deg": rotations,
            "heldout_keysteps_below_2cm": float(np.mean(np.array(positions) < 2))}


def short(task: str) -> str:
    return task.removeprefix("Sugar").removesuffix("-v0")


def markdown(rows: list[dict], board_arms: list[Arm], seeds: tuple[int, ...], tasks: tuple[str, ...],
             differences: dict[str, dict], config: LeaderboardConfig) -> str:
    rate = {(r["arm"], r["seed"], r["task"]): 100 * r["successes"] / r["episodes"] for r in rows}
    header = "| arm | mean | " + " | ".join(short(t) for t in tasks) + " |"
    starts = [f"{arm.name}: " + ("no init" if arm.init is None else arm.init)
              + (f" without {', '.join(arm.skip)}" if arm.skip else "")
              + (" with a side tokenizer" if arm.side_tokenizer else "")
              + (" with its place head as the action head" if arm.action_from_place else "")
              + (f", fresh parameters at {arm.fresh_lr_scale}x the recipe's lr" if arm.fresh_lr_scale else "")
              + (f", loaded weights held for {arm.hold_steps} steps" if arm.hold_steps else "") for arm in board_arms]
    default_cloud = ObservationConfig()
    cloud = [f"{f.name}={getattr(config.observation, f.name)}" for f in fields(ObservationConfig)
             if getattr(config.observation, f.name) != getattr(default_cloud, f.name)]
    lines = [f"{config.recipe}, {config.demos} demos per task, {len(seeds)} seed(s), {config.episode_count()} "
             f"episodes per task from seed {config.eval_seed}" + (f", clouds with {', '.join(cloud)}" if cloud else "")
             + "; success in % (mean ± std over seeds)", "",
             "Arms (the weights each starts from): " + "; ".join(starts) + ".", ""]
    arms = [arm.name for arm in board_arms]
    if config.select_checkpoints:
        tested = {(r["arm"], r["seed"]): Path(r["checkpoint"]).name for r in rows}
        lines += [f"Tested checkpoints, each run's best of its last {config.select_checkpoints} by mean success on "
                  f"{config.select_episodes} validation episodes per task from seed {config.select_seed}: "
                  + "; ".join(f"{arm} " + ", ".join(f"seed {s} {tested[(arm, s)]}" for s in seeds) for arm in arms)
                  + ".", ""]
    lines += [header, "|---|---|" + "---|" * len(tasks)]
    for arm in arms:
        per_task = [[rate[(arm, s, t)] for s in seeds] for t in tasks]
        means = [float(np.mean([rate[(arm, s, t)] for t in tasks])) for s in seeds]
        cells = [f"{np.mean(v):.1f} ± {np.std(v):.1f}" for v in per_task]
        lines.append(f"| {arm} | {np.mean(means):.1f} ± {np.std(means):.1f} | " + " | ".join(cells) + " |")
    for arm, diff in differences.items():
        cells = [f"{diff[t][0]:+.1f} [{diff[t][1]:+.1f}, {diff[t][2]:+.1f}]" for t in tasks]
        mean = diff["mean"]
        lines.append(f"| {arm} − scratch (95% CI) | {mean[0]:+.1f} [{mean[1]:+.1f}, {mean[2]:+.1f}] | "
                     + " | ".join(cells) + " |")
    capped = sorted({(r["arm"], r["seed"], r["train_steps"]) for r in rows
                     if r["train_steps"] < r["recipe"]["trainer"]["steps"]})
    if capped:  # the time cap, not the steps, ended these runs: the board is not the recipe's
        lines += ["", "**Warning: the time cap ended these runs before the recipe's "
                  f"{rows[0]['recipe']['trainer']['steps']} steps** (raise `--minutes`): "
                  + "; ".join(f"{arm} seed {seed} at step {step}" for arm, seed, step in capped) + "."]
    for key, title, digits in (("heldout_position_cm", "Held-out position error (cm)", 2),
                               ("heldout_rotation_deg", "Held-out rotation error (degrees)", 1)):
        if not rows or key not in rows[0]:
            continue
        error = {(r["arm"], r["seed"], r["task"]): float(np.mean(r[key])) for r in rows}
        lines += ["", f"{title}: mean over a task's keysteps of the per-keystep median (teacher-forced on the "
                  "held-out demos, `sugar-bc heldout`), mean ± std over seeds", "", header,
                  "|---|---|" + "---|" * len(tasks)]
        for arm in arms:
            per_task = [[error[(arm, s, t)] for s in seeds] for t in tasks]
            means = [float(np.mean([error[(arm, s, t)] for t in tasks])) for s in seeds]
            lines.append(f"| {arm} | {np.mean(means):.{digits}f} ± {np.std(means):.{digits}f} | "
                         + " | ".join(f"{np.mean(v):.{digits}f} ± {np.std(v):.{digits}f}" for v in per_task) + " |")
    lines += ["", "For reference only, another benchmark: ten-task means published in the SUGAR paper (Table 4) on "
              "RLBench's scenes with 100 demos per task; not comparable to the rows above.", "",
              "| method (RLBench, 100 demos) | mean |", "|---|---|"]
    lines += [f"| {name} | {value:.1f} |" for name, value in PAPER_REFERENCE]
    return "\n".join(lines) + "\n"


def plot(rows: list[dict], arms: list[str], seeds: tuple[int, ...], tasks: tuple[str, ...], path: Path,
         title: str | None = None) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rate = {(r["arm"], r["seed"], r["task"]): 100 * r["successes"] / r["episodes"] for r in rows}
    figure, axis = plt.subplots(figsize=(max(6, 1.2 * len(tasks) + 2), 4))
    width = 0.8 / len(arms)
    x = np.arange(len(tasks) + 1)
    for i, arm in enumerate(arms):
        values = [[rate[(arm, s, t)] for s in seeds] for t in tasks]
        values.append([float(np.mean([rate[(arm, s, t)] for t in tasks])) for s in seeds])
        means = [np.mean(v) for v in values]
        errors = [np.std(v) for v in values]
        axis.bar(x + (i - (len(arms) - 1) / 2) * width, means, width, yerr=errors, capsize=2, label=arm)
    axis.set_xticks(x, [short(t) for t in tasks] + ["mean"], rotation=30, ha="right", fontsize=8)
    axis.set_ylabel("success (%), mean ± std over seeds")
    if title:
        axis.set_title(title, fontsize=9)
    axis.set_ylim(0, 105)
    axis.legend(fontsize=8)
    axis.grid(axis="y", alpha=0.3)
    figure.tight_layout()
    save_figure_atomic(figure, path, dpi=100)


def plot_selection(out: Path, arms: list[str], seeds: tuple[int, ...], path: Path) -> None:
    """Each run's validation success per candidate checkpoint (a colour per arm, a line style per seed), with the
    selected checkpoint marked: how far apart the candidates are, and whether the choice is more than noise."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    selections = {(arm, seed): json.loads((run_root(out, arm, seed) / "selection" / SELECTION_FILE).read_text())
                  for arm in arms for seed in seeds}  # all read before a figure is opened
    figure, axis = plt.subplots(figsize=(7, 4))
    for i, arm in enumerate(arms):
        colour = f"C{i}"
        for j, seed in enumerate(seeds):
            selection = selections[(arm, seed)]
            steps = sorted(selection["mean_success"], key=lambda name: int(name.split("_")[-1]))
            x = [int(name.split("_")[-1]) for name in steps]
            y = [100 * selection["mean_success"][name] for name in steps]
            axis.plot(x, y, color=colour, alpha=0.7, marker=".", linestyle=("-", "--", ":", "-.")[j % 4],
                      label=f"{arm} seed {seed}")
            chosen = steps.index(selection["selected"])
            axis.plot(x[chosen], y[chosen], color=colour, marker="*", markersize=14, linestyle="none")
    axis.set_xlabel("training step of the candidate checkpoint (★ selected)")
    axis.set_ylabel("validation success (%), mean over tasks")
    axis.legend(fontsize=7, ncol=2)
    axis.grid(alpha=0.3)
    figure.tight_layout()
    save_figure_atomic(figure, path, dpi=100)


def run_root(out: Path, name: str, seed: int) -> Path:
    return out / "runs" / name / f"seed_{seed}"


def training_batches(jobs: list[tuple[Arm, int]], out: Path, parallel: int) -> list[list[tuple[Arm, int]]]:
    """``(arm, seed)`` jobs in batches of ``parallel`` trained side by side: the finished runs first, then the
    unfinished ones batched among themselves, so that those (an arm added to a finished board, say) share batches
    rather than each train alone beside a finished run."""
    finished = [job for job in jobs if is_trained(run_root(out, job[0].name, job[1]))]
    unfinished = [job for job in jobs if job not in finished]
    return [group[i:i + parallel] for group in (finished, unfinished) for i in range(0, len(group), parallel)]


def run_leaderboard(config: LeaderboardConfig) -> dict:
    from sugar_policy.bc.evaluate import wilson_interval

    out = Path(config.out).resolve()
    tasks, seeds, episodes = config.task_list(), config.seed_list(), config.episode_count()
    arms = config.arms()
    for arm in arms:  # a mistyped prefix fails now, not after the demos
        if arm.skip:
            check_init_skip(arm.init, arm.skip)
        if arm.action_from_place:
            require_place_head(arm.init)
    start = time.perf_counter()
    env = EnvOptions(observation=config.observation)
    ensure_demos(tasks, config.demos, out / "demos", config.demo_seed, workers=config.workers, env=env)
    if config.heldout_demos:
        ensure_demos(tasks, config.heldout_demos, out / "heldout_demos", config.heldout_seed, workers=config.workers,
                     env=env)
        refuse_shared_seeds(tasks, out / "demos", out / "heldout_demos")
    timings = {"demos_minutes": (time.perf_counter() - start) / 60}
    rows, successes = [], {}
    jobs = [(arm, seed) for seed in seeds for arm in arms]  # a seed's arms train side by side
    batches = training_batches(jobs, out, config.parallel)
    partial_seeds: tuple[int, ...] = ()
    for batch in batches:
        roots = [run_root(out, arm.name, seed) for arm, seed in batch]
        configs = [run_config(config, tasks, arm, seed, root / "run", out / "demos")
                   for (arm, seed), root in zip(batch, roots, strict=True)]
        pending = sum(not is_trained(root) for root in roots)
        reports = train_runs(configs, config.threads_per_run(pending))
        for (arm, seed), root, report in zip(batch, roots, reports, strict=True):
            name = arm.name
            start = time.perf_counter()
            checkpoint = (select_checkpoint(root / "run", list(tasks), config.select_checkpoints,
                                            config.select_episodes, config.select_seed, config.workers)
                          if config.select_checkpoints else None)
            evaluations = evaluate_run(root / "run", list(tasks), episodes, config.eval_seed, config.workers,
                                       checkpoint=checkpoint)
            timings[f"{name}/seed_{seed}"] = {**report, "eval_minutes": (time.perf_counter() - start) / 60}
            saved = json.loads((root / "run" / "config.json").read_text())["train"]
            heldout = (heldout_run(root / "run", list(tasks), out / "heldout_demos", checkpoint)
                       if config.heldout_demos else {})
            for task in tasks:
                result = evaluations[task]
                successes[(name, seed, task)] = np.array([r["success"] for r in result["results"]], float)
                rows.append({"arm": name, "seed": seed, "task": task, "successes": result["successes"],
                             "episodes": result["episodes"], "ci95": list(wilson_interval(result["successes"],
                                                                                          result["episodes"])),
                             "checkpoint": result["checkpoint"], "commit": result["commit"], "recipe": saved,
                             "train_steps": report["train_steps"],
                             **keystep_summary(heldout.get(task))})
        finished = tuple(s for s in seeds if all((arm.name, s, tasks[0]) in successes for arm in arms))
        if finished not in (partial_seeds, seeds):  # a new seed done: what a later interruption would otherwise take
            write_board(out, config, rows, successes, arms, finished, tasks, timings, complete=False)
            partial_seeds = finished
    return write_board(out, config, rows, successes, arms, seeds, tasks, timings, complete=True)


def write_board(out: Path, config: LeaderboardConfig, rows: list[dict], successes: dict, arms: list[Arm],
                seeds: tuple[int, ...], tasks: tuple[str, ...], timings: dict, complete: bool) -> dict:
    """``results.json``, ``leaderboard.md`` and ``leaderboard.png`` over the runs of ``seeds``; an incomplete board
    (some of ``config``'s seeds still to train) says so in each."""
    rows = [row for row in rows if row["seed"] in seeds]
    rng = np.random.default_rng(0)
    differences = {arm.name: paired_bootstrap(successes, arm.name, "scratch", seeds, tasks, rng) for arm in arms[1:]}
    names = [arm.name for arm in arms]
    results = {"config": asdict(config), "tasks": list(tasks), "seeds": list(seeds), "complete": complete,
               "episodes": config.episode_count(), "commit": git_commit(), "runs": rows, "timings": timings,
               "differences": {arm: {t: list(v) for t, v in d.items()} for arm, d in differences.items()}}
    write_json_atomic(out / "results.json", results)
    text = markdown(rows, arms, seeds, tasks, differences, config)
    listed = ", ".join(map(str, config.seed_list()))
    partial = None if complete else f"Partial board: seed(s) {', '.join(map(str, seeds))} of {listed} finished"
    if partial:
        text = f"**{partial}**; a re-run trains the rest and rewrites this file.\n\n" + text
    tmp = out / ".leaderboard.md.tmp"
    tmp.write_text(text)
    tmp.replace(out / "leaderboard.md")
    plot(rows, names, seeds, tasks, out / "leaderboard.png", title=partial)
    written = [out / "results.json", out / "leaderboard.md", out / "leaderboard.png"]
    if config.select_checkpoints:
        plot_selection(out, names, seeds, out / "selection.png")
        written.append(out / "selection.png")
    print(text)
    print("wrote " + ", ".join(str(path) for path in written))
    return results


def main(argv: list[str] | None = None) -> None:
    config = tyro.cli(LeaderboardConfig, args=argv, description=__doc__.split("\n\n")[0])
    run_leaderboard(config)


if __name__ == "__main__":
    main()
