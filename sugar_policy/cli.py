"""``sugar-bc``: behaviour cloning on the Sugar tasks.

collect   record scripted-expert demos into DIR/<task_id>.h5 (resumable, safe to interrupt)
inspect   summarise a demo directory; --render draws an episode's clouds with the next keystep poses
train     behaviour-clone the SUGAR policy on the demos of one or more tasks (torchrun for several processes)
eval      run a trained policy on new scenes of each task and report success with 95% intervals
heldout   teacher-forced keystep errors of a trained policy on held-out demos (no simulator)
convert   turn a checkpoint of the earlier layout (checkpoints/last.pt) into a saved policy
scenes    generate a pre-training corpus: objects dropped on the table, rendered, with instances, grasps and
          referring expressions (resumable, any number of workers)
scenes-inspect  summarise a corpus; --render draws samples (cloud, instances, grasps, expressions)
grasps    compute every catalogue object's grasp library once and verify a sample by a simulated close-and-lift
pretrain  SUGAR's pre-training of the encoder and prompt decoder on a scene corpus (five tasks, resumable)
pretrain-eval  a pre-trained checkpoint on held-out scenes: recognition, grounding, instances, grasps
image-teacher  CLIP image features of every corpus sample's rendered views (a CLIP model you supply), for
          pretrain --image-teacher (resumable)

Every option comes from a config dataclass (tyro builds the parser from the types, defaults and field
docstrings, so each default is written once, in the config).
"""

from __future__ import annotations

import sys
import time
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Annotated

import tyro

from sugar_envs.scenes.corpus import ScenesConfig
from sugar_envs.scenes.grasp_report import GraspsConfig
from sugar_policy.bc.collect import CollectConfig
from sugar_policy.bc.evaluate import EvalConfig
from sugar_policy.bc.heldout import HeldoutConfig
from sugar_policy.bc.train import TrainConfig
from sugar_policy.pretrain.evaluate import PretrainEvalConfig
from sugar_policy.pretrain.image_teacher import ImageTeacherConfig
from sugar_policy.pretrain.run import PretrainConfig

LEGACY_FLAGS = {
    "train": {"--text-backend": "--text.backend", "--text-checkpoint": "--text.checkpoint",
              "--text-model-name": "--text.model-name", "--text-feature-dim": "--text.feature-dim",
              "--workers": "--num-workers"},
}
"""Spellings of earlier releases, per command, still accepted."""


@dataclass(frozen=True)
class TrainCommand:
    """Behaviour-clone the SUGAR policy."""

    config: Annotated[TrainConfig, tyro.conf.arg(name="")]
    resume: bool = False
    """Continue the run in --out from its latest checkpoint (only --steps and --minutes may change)."""
    threads: int | None = None
    """Torch CPU threads (default: torch's choice)."""


@dataclass(frozen=True)
class PretrainCommand:
    """Pre-train the SUGAR encoder and prompt decoder on a scene corpus."""

    config: Annotated[PretrainConfig, tyro.conf.arg(name="")]
    resume: bool = False
    """Continue the run in --out from its latest checkpoint (only --steps and --minutes may change)."""
    threads: int | None = None
    """Torch CPU threads (default: torch's choice)."""


@dataclass(frozen=True)
class InspectCommand:
    """Summarise a demo directory."""

    dir: tyro.conf.Positional[str]
    """Demo directory."""
    render: bool = False
    """Also draw one episode's clouds and next keystep poses."""
    picture: str | None = None
    """Path of that picture (default DIR/<task>_seed<seed>.png)."""
    task: str | None = None
    """Task of the drawn episode (default: the first file)."""
    seed: int | None = None
    """Seed of the drawn episode (default: the first)."""


@dataclass(frozen=True)
class ScenesInspectCommand:
    """Summarise a scene corpus; --render draws some of its samples."""

    dir: tyro.conf.Positional[str]
    """Corpus folder."""
    render: bool = False
    """Draw the first --samples samples: the cloud by colour and by instance, grasps, expressions."""
    samples: int = 4
    """How many samples to draw."""
    out: str | None = None
    """Folder of the pictures (default DIR/inspect)."""
    ply: bool = False
    """Also export each drawn sample as a .ply point cloud."""

    def __post_init__(self) -> None:
        if isinstance(self.samples, bool) or not isinstance(self.samples, int) or self.samples < 1:
            raise ValueError(f"samples must be an int >= 1, got {self.samples!r}")


@dataclass(frozen=True)
class ConvertCommand:
    """Turn a checkpoint of the earlier layout into a saved policy."""

    source: tyro.conf.Positional[str]
    """Run directory (its checkpoints/last.pt) or a .pt checkpoint file of the earlier layout."""
    out: str
    """Directory of the saved policy (policy.json + model.safetensors)."""


def task_list(names: tuple[str, ...]) -> tuple[str, ...]:
    import sugar_envs

    known = sugar_envs.task_ids()
    if tuple(names) == ("all",):
        return tuple(known)
    unknown = [n for n in names if n not in known]
    if unknown:
        raise ValueError(f"unknown task(s) {unknown}; registered: {known} (or 'all')")
    return tuple(dict.fromkeys(names))


def run_collect(config: CollectConfig) -> int:
    from sugar_policy.bc.collect import collect, format_reports

    config = replace(config, tasks=task_list(config.tasks))
    start = time.perf_counter()
    try:
        reports = collect(config)
    except KeyboardInterrupt:
        print("\ninterrupted: every finished episode is kept; run the same command again to resume",
              file=sys.stderr)
        return 130
    print(format_reports(reports))
    print(f"{time.perf_counter() - start:.1f} s with {config.workers} worker(s); files in {config.out}")
    return 0


def run_inspect(command: InspectCommand) -> int:
    from sugar_policy.bc.demo_format import DemoFile, demo_path
    from sugar_policy.bc.inspect_demos import render_episode, summarise

    print(summarise(command.dir))
    if command.render or command.picture:
        files = sorted(Path(command.dir).glob("*.h5"))
        task = command.task or files[0].stem
        with DemoFile(demo_path(command.dir, task)) as demo:
            seed = command.seed if command.seed is not None else demo.seeds[0]
            if seed not in demo.seeds:
                raise ValueError(f"{task} has no episode with seed {seed}; seeds: {demo.seeds}")
            out = Path(command.picture or Path(command.dir) / f"{task}_seed{seed}.png")
            render_episode(demo.episode(seed), out, f"{task} (seed {seed})")
        print(f"wrote {out}")
    return 0


def collect_into_cache(config: TrainConfig) -> TrainConfig:
    """``config`` with ``data`` set: its demos collected into ``$SUGAR_CACHE/demos`` (reused when there)."""
    from sugar_envs.cache import cache_dir
    from sugar_envs.observation import ObservationConfig
    from sugar_envs.options import EnvOptions
    from sugar_policy.bc.collect import collect
    from sugar_policy.model.config import PRESETS
    from sugar_policy.trainer import init_distributed

    data = cache_dir() / "demos"
    rank, world = init_distributed()
    if rank == 0:
        points = PRESETS[config.preset].num_points
        collect(CollectConfig(tasks=config.tasks, demos=config.demos, out=str(data), variations=config.variations,
                              env=EnvOptions(observation=ObservationConfig(num_points=points))))
    if world > 1:
        import torch.distributed as dist

        dist.barrier()
    return replace(config, data=str(data))


def run_train(command: TrainCommand) -> int:
    from sugar_policy.bc.train import train

    config = replace(command.config, tasks=task_list(command.config.tasks))
    if command.threads is not None:
        import torch

        torch.set_num_threads(command.threads)
    if config.data is None:
        config = collect_into_cache(config)
    print(f"checkpoint {train(config, resume=command.resume)}")
    return 0


def run_pretrain(command: PretrainCommand) -> int:
    from sugar_policy.pretrain.run import pretrain

    if command.threads is not None:
        import torch

        torch.set_num_threads(command.threads)
    start = time.perf_counter()
    try:
        checkpoint = pretrain(command.config, resume=command.resume)
    except KeyboardInterrupt:
        print("\ninterrupted: run the same command with --resume to continue from the last checkpoint",
              file=sys.stderr)
        return 130
    print(f"checkpoint {checkpoint} ({time.perf_counter() - start:.0f} s)")
    return 0


def run_pretrain_eval(config: PretrainEvalConfig) -> int:
    from sugar_policy.pretrain.evaluate import (
        evaluate_pretrained,
        format_grasp_categories,
        format_recognition_errors,
        format_report,
    )

    report = evaluate_pretrained(config)
    print(format_report(report))
    for details in (format_recognition_errors(report), format_grasp_categories(report)):
        if details:
            print(details)
    print(f"wrote {config.out}")
    return 0


def _policy_tasks_out(config: EvalConfig | HeldoutConfig, folder: str):
    """The policy of ``config.checkpoint``, its tasks (default: those it was trained on) and the output directory
    (default: RUN/<folder>)."""
    from sugar_policy.model.policy import SugarPolicy
    from sugar_policy.model.pretrained import run_root

    policy = SugarPolicy.from_pretrained(config.checkpoint, config.device)
    tasks = task_list(config.tasks) if config.tasks else policy.tasks
    return policy, tasks, Path(config.out) if config.out else run_root(policy.source) / folder


def run_eval(config: EvalConfig) -> int:
    import sugar_envs
    from sugar_policy.bc.collect import git_commit, parse_variations
    from sugar_policy.bc.evaluate import evaluate_tasks, format_table

    policy, tasks, out = _policy_tasks_out(config, "eval")
    variations = {task: parse_variations(config.variations, sugar_envs.get_task(task).num_variations)
                  for task in tasks}
    reports = evaluate_tasks(policy, list(tasks), config.episodes, config.seed, variations, record=config.record,
                             out=out, commit=git_commit(), workers=config.workers)
    print(format_table(reports))
    print(f"per-task JSON in {out}")
    return 0


def run_heldout(config: HeldoutConfig) -> int:
    from sugar_policy.bc.heldout import format_errors, keystep_errors, write_report

    policy, tasks, out = _policy_tasks_out(config, "heldout")
    for task in tasks:
        report = keystep_errors(policy, config.data, task)
        print(format_errors(report))
        print(f"wrote {write_report(report, out)}")
    return 0


def run_convert(command: ConvertCommand) -> int:
    from sugar_policy.model.pretrained import convert_legacy

    print(f"wrote {convert_legacy(command.source, command.out)}")
    return 0


def run_scenes(config: ScenesConfig) -> int:
    from sugar_envs.scenes.corpus import generate_corpus, summary_rows

    start = time.perf_counter()
    try:
        stats = generate_corpus(config.out, config.scene, seed=config.seed, count=config.count,
                                workers=config.workers, shard_size=config.shard_size,
                                grasp_cache=Path(config.grasp_cache) if config.grasp_cache else None)
    except KeyboardInterrupt:
        print("\ninterrupted: every finished shard is kept; run the same command again to resume", file=sys.stderr)
        return 130
    for name, value in summary_rows(stats):
        print(f"{name:<28} {value}")
    print(f"{time.perf_counter() - start:.1f} s with {config.workers} worker(s); corpus in {config.out}")
    return 0


def run_grasps(config: GraspsConfig) -> int:
    from sugar_envs.scenes.grasp_report import report_path, run_grasps, summary_by_source

    start = time.perf_counter()
    try:
        report = run_grasps(config)
    except KeyboardInterrupt:
        print("\ninterrupted: every finished object is kept; run the same command again to resume", file=sys.stderr)
        return 130
    print(summary_by_source(report))
    path = report_path(config.grasp_cache, config.catalogue, config.library_size)
    print(f"{time.perf_counter() - start:.1f} s; report {path}")
    return 0


def run_scenes_inspect(command: ScenesInspectCommand) -> int:
    from sugar_envs.scenes.inspect_corpus import render_samples, summarise_corpus

    print(summarise_corpus(command.dir))
    if command.render or command.ply:
        for path in render_samples(command.dir, command.samples, command.out, ply=command.ply):
            print(f"wrote {path}")
    return 0


def run_image_teacher(config: ImageTeacherConfig) -> int:
    from sugar_envs.scenes.shards import read_corpus_info
    from sugar_envs.scenes.views import sample_views
    from sugar_policy.pretrain.image_teacher import CLIPImageEncoder, compute_image_features, sub_corpora

    roots = sub_corpora(config.data)
    encoder = CLIPImageEncoder(config.clip, config.device)
    try:
        for root in roots:
            count = int(read_corpus_info(root)["count"])
            path = compute_image_features(root, encoder, count,
                                          lambda start, root=root: sample_views(root, config.image_size, start),
                                          config.image_size)
            print(f"wrote {path} ({count} samples, {encoder.feature_dim} features, teacher {encoder.id})")
    except KeyboardInterrupt:
        print("\ninterrupted: every finished part is kept; run the same command again to resume", file=sys.stderr)
        return 130
    return 0


COMMANDS = {
    "collect": (CollectConfig, run_collect),
    "inspect": (InspectCommand, run_inspect),
    "train": (TrainCommand, run_train),
    "eval": (EvalConfig, run_eval),
    "heldout": (HeldoutConfig, run_heldout),
    "convert": (ConvertCommand, run_convert),
    "scenes": (ScenesConfig, run_scenes),
    "scenes-inspect": (ScenesInspectCommand, run_scenes_inspect),
    "grasps": (GraspsConfig, run_grasps),
    "pretrain": (PretrainCommand, run_pretrain),
    "pretrain-eval": (PretrainEvalConfig, run_pretrain_eval),
    "image-teacher": (ImageTeacherConfig, run_image_teacher),
}


def recipe_in(args: list[str]) -> str | None:
    """The value of ``--recipe NAME`` / ``--recipe=NAME`` in ``args``, else None."""
    name = None
    for i, arg in enumerate(args):
        if arg == "--recipe" and i + 1 < len(args):
            name = args[i + 1]
        elif arg.startswith("--recipe="):
            name = arg.split("=", 1)[1]
    return name


def refuse_repeated_options(args: list[str]) -> None:
    """ValueError when an option is given twice: the parser would keep the last one silently, which drops the
    values of a first ``--init-skip decoder`` or ``--tasks A`` without a word."""
    seen = set()
    for arg in args:
        if arg.startswith("--") and len(arg) > 2:
            option = arg.split("=", 1)[0].replace("_", "-")
            if option in seen:
                raise ValueError(f"{option} is given twice; give each option once, with all its values after it "
                                 f"({option} A B)")
            seen.add(option)


def parse_command(name: str, args: list[str]):
    """The config of command ``name`` from its arguments (earlier spellings accepted). ``train --recipe R``
    takes recipe R's settings as the defaults of every other option (``--help`` then shows them)."""
    config_type = COMMANDS[name][0]
    args = [LEGACY_FLAGS.get(name, {}).get(arg, arg) for arg in args]
    refuse_repeated_options(args)
    default, recipe = None, recipe_in(args) if name == "train" else None
    if recipe not in (None, "None"):  # "None" is how tyro spells no recipe
        from sugar_policy.bc.train import recipe_config

        default = TrainCommand(config=recipe_config(recipe))
    return tyro.cli(config_type, args=args, prog=f"sugar-bc {name}", description=config_type.__doc__,
                    default=default)


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if not argv or argv[0] not in COMMANDS:
        asked_help = bool(argv) and argv[0] in ("-h", "--help")
        print(__doc__.strip(), file=sys.stdout if asked_help else sys.stderr)
        return 0 if asked_help else 2
    name = argv[0]
    try:
        parsed = parse_command(name, argv[1:])
    except SystemExit as exit_:  # --help, or a bad option or value: tyro has printed why
        return int(exit_.code or 0)
    except ValueError as error:  # a config's own check (__post_init__) refused a value
        print(f"sugar-bc {name}: error: {error}", file=sys.stderr)
        return 2
    try:
        return COMMANDS[name][1](parsed)
    except (ValueError, FileNotFoundError, FileExistsError, RuntimeError) as error:  # CorpusError is a ValueError
        print(f"sugar-bc {name}: error: {error}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
