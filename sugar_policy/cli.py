"""``sugar-bc``: behaviour cloning on the Sugar tasks.

collect   record scripted-expert demonstrations into DIR/<task_id>.h5 (resumable, safe to interrupt)
inspect   summarise a demo directory; --render draws an episode's clouds with the next keystep poses
train     behaviour-clone the SUGAR policy on the demos of one or more tasks (torchrun for several processes)
eval      run a trained policy on new scenes of each task and report success with 95% intervals
heldout   teacher-forced keystep errors of a trained policy on held-out demos (no simulator)
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path


def _task_list(names: list[str]) -> tuple[str, ...]:
    import sugar_envs

    known = sugar_envs.task_ids()
    if names == ["all"]:
        return tuple(known)
    unknown = [n for n in names if n not in known]
    if unknown:
        raise SystemExit(f"unknown task(s) {unknown}; registered: {known} (or 'all')")
    return tuple(dict.fromkeys(names))


def cmd_collect(args: argparse.Namespace) -> int:
    from sugar_policy.bc.collect import CollectConfig, collect, format_reports

    config = CollectConfig(tasks=_task_list(args.tasks), demos=args.demos, out=Path(args.out),
                           variations=args.variations, seed=args.seed, workers=args.workers,
                           num_points=args.num_points, max_failures=args.max_failures,
                           env_kwargs={"robot_mesh": args.robot_mesh})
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


def cmd_inspect(args: argparse.Namespace) -> int:
    from sugar_policy.bc.demo_format import DemoFile, demo_path
    from sugar_policy.bc.inspect_demos import render_episode, summarise

    print(summarise(args.dir))
    if args.render is not None:
        files = sorted(Path(args.dir).glob("*.h5"))
        task = args.task or files[0].stem
        with DemoFile(demo_path(args.dir, task)) as demo:
            seed = args.seed if args.seed is not None else demo.seeds[0]
            if seed not in demo.seeds:
                raise SystemExit(f"{task} has no episode with seed {seed}; seeds: {demo.seeds}")
            out = Path(args.render or Path(args.dir) / f"{task}_seed{seed}.png")
            render_episode(demo.episode(seed), out, f"{task} (seed {seed})")
        print(f"wrote {out}")
    return 0


def cmd_train(args: argparse.Namespace) -> int:
    from sugar_policy.bc.train import TrainConfig, train

    config = TrainConfig(tasks=_task_list(args.tasks), out=args.out, demos=args.demos, preset=args.preset,
                         steps=args.steps, batch_size=args.batch_size,
                         lr=TrainConfig.lr if args.lr is None else args.lr, seed=args.seed, data=args.data,
                         variations=args.variations, init=args.init, num_workers=args.workers,
                         save_every=args.save_every, device=args.device, warmup_steps=args.warmup_steps,
                         yaw_augmentation=args.yaw_augmentation, offset_penalty=args.offset_penalty,
                         time_budget_s=None if args.minutes is None else 60 * args.minutes,
                         text_backend=args.text_backend, text_checkpoint=args.text_checkpoint,
                         text_model_name=args.text_model_name, text_feature_dim=args.text_feature_dim)
    if args.threads is not None:
        import torch

        torch.set_num_threads(args.threads)
    last = train(config, resume=args.resume)
    print(f"checkpoint {last}")
    return 0


def _policy_tasks_out(args: argparse.Namespace, default_out: str):
    """The policy of --checkpoint, the tasks (default: those it was trained on) and the output directory
    (default: RUN_DIR/<default_out>)."""
    from sugar_policy.bc.evaluate import load_policy

    policy = load_policy(args.checkpoint, args.device)
    tasks = _task_list(args.tasks) if args.tasks else policy.train_config.tasks
    return policy, tasks, Path(args.out) if args.out else policy.run_dir / default_out


def cmd_eval(args: argparse.Namespace) -> int:
    from sugar_policy.bc.collect import git_commit, parse_variations
    from sugar_policy.bc.evaluate import evaluate_task, format_table

    policy, tasks, out = _policy_tasks_out(args, "eval")
    import sugar_envs

    reports = [evaluate_task(policy, task, args.episodes, args.seed,
                             parse_variations(args.variations, sugar_envs.get_task(task).num_variations),
                             record=args.record, out=out, commit=git_commit()) for task in tasks]
    print(format_table(reports))
    print(f"per-task JSON in {out}")
    return 0


def cmd_heldout(args: argparse.Namespace) -> int:
    from sugar_policy.bc.heldout import format_errors, keystep_errors, write_report

    policy, tasks, out = _policy_tasks_out(args, "heldout")
    for task in tasks:
        report = keystep_errors(policy, args.data, task)
        print(format_errors(report))
        print(f"wrote {write_report(report, out)}")
    return 0


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="sugar-bc", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    commands = parser.add_subparsers(dest="command", required=True)

    c = commands.add_parser("collect", help="record scripted-expert demos")
    c.add_argument("--tasks", nargs="+", required=True, help="task ids, or 'all'")
    c.add_argument("--demos", type=int, default=10, help="successful demos per task")
    c.add_argument("--variations", default="0", help="'0', 'all' or a list like '0,3,5'")
    c.add_argument("--seed", type=int, default=0, help="first episode seed (attempt i uses seed + i)")
    c.add_argument("--out", required=True, help="output directory")
    c.add_argument("--workers", type=int, default=1, help="parallel processes")
    c.add_argument("--num-points", type=int, default=4096)
    c.add_argument("--robot-mesh", choices=("lowpoly", "full"), default="lowpoly")
    c.add_argument("--max-failures", type=int, default=None, help="expert failures tolerated per task")
    c.set_defaults(run=cmd_collect)

    i = commands.add_parser("inspect", help="summarise a demo directory")
    i.add_argument("dir")
    i.add_argument("--render", metavar="PNG", nargs="?", const="", default=None,
                   help="write a picture of one episode (default path DIR/<task>_seed<seed>.png)")
    i.add_argument("--task", default=None, help="task of the rendered episode (default: the first file)")
    i.add_argument("--seed", type=int, default=None, help="seed of the rendered episode (default: the first)")
    i.set_defaults(run=cmd_inspect)

    t = commands.add_parser("train", help="behaviour-clone the SUGAR policy")
    t.add_argument("--tasks", nargs="+", required=True, help="task ids, or 'all'")
    t.add_argument("--demos", type=int, default=10, help="demos per task")
    t.add_argument("--preset", choices=("cpu", "paper"), default="cpu")
    t.add_argument("--steps", type=int, default=3000)
    t.add_argument("--minutes", type=float, default=None, help="stop after this much training time")
    t.add_argument("--batch-size", type=int, default=8)
    t.add_argument("--lr", type=float, default=None, help="peak learning rate (default: TrainConfig.lr)")
    t.add_argument("--warmup-steps", type=int, default=100)
    t.add_argument("--yaw-augmentation", type=float, default=0.0,
                   help="max angle (rad) of a random rigid turn of each training scene about the vertical")
    t.add_argument("--offset-penalty", type=float, default=0.0,
                   help="weight of a penalty on the squared position offset of the head (0 = SUGAR's loss)")
    t.add_argument("--seed", type=int, default=0)
    t.add_argument("--data", default=None, help="demo directory (default: collect into the cache)")
    t.add_argument("--variations", default="0", help="variations collected when --data is not given")
    t.add_argument("--init", default=None, help="checkpoint to load by parameter name and shape")
    t.add_argument("--out", required=True, help="run directory")
    t.add_argument("--resume", action="store_true", help="continue the run in --out from its last checkpoint")
    t.add_argument("--workers", type=int, default=0, help="data-loader processes")
    t.add_argument("--save-every", type=int, default=500)
    t.add_argument("--threads", type=int, default=None, help="torch CPU threads")
    t.add_argument("--device", choices=("auto", "cpu", "cuda"), default="auto")
    t.add_argument("--text-backend", choices=("minilm", "openclip"), default="minilm")
    t.add_argument("--text-checkpoint", default=None, help="text encoder weights (openclip: required)")
    t.add_argument("--text-model-name", default=None, help="openclip model name, e.g. ViT-B-32")
    t.add_argument("--text-feature-dim", type=int, default=None, help="openclip text feature size")
    t.set_defaults(run=cmd_train)

    e = commands.add_parser("eval", help="evaluate a trained policy on new scenes")
    e.add_argument("--checkpoint", required=True, help="run directory or checkpoint file")
    e.add_argument("--tasks", nargs="+", default=None, help="default: the tasks the policy was trained on")
    e.add_argument("--episodes", type=int, default=25)
    e.add_argument("--seed", type=int, default=200, help="episode i uses seed + i")
    e.add_argument("--variations", default="0")
    e.add_argument("--record", type=int, default=0, help="write a picture strip of the first N episodes")
    e.add_argument("--out", default=None, help="JSON directory (default RUN_DIR/eval)")
    e.add_argument("--device", choices=("auto", "cpu", "cuda"), default="auto")
    e.set_defaults(run=cmd_eval)

    h = commands.add_parser("heldout", help="teacher-forced keystep errors on held-out demos (no simulator)")
    h.add_argument("--checkpoint", required=True, help="run directory or checkpoint file")
    h.add_argument("--data", required=True, help="demo directory of held-out demos (other seeds than training)")
    h.add_argument("--tasks", nargs="+", default=None, help="default: the tasks the policy was trained on")
    h.add_argument("--out", default=None, help="JSON directory (default RUN_DIR/heldout)")
    h.add_argument("--device", choices=("auto", "cpu", "cuda"), default="auto")
    h.set_defaults(run=cmd_heldout)

    args = parser.parse_args(argv)
    try:
        return args.run(args)
    except (ValueError, FileNotFoundError, FileExistsError, RuntimeError) as error:
        print(f"sugar-bc {args.command}: error: {error}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
