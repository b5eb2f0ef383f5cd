"""``sugar-bc``: behaviour cloning on the Sugar tasks.

collect   record scripted-expert demonstrations into DIR/<task_id>.h5 (resumable, safe to interrupt)
inspect   summarise a demo directory; --render draws an episode's clouds with the next keystep poses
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

    args = parser.parse_args(argv)
    try:
        return args.run(args)
    except (ValueError, FileNotFoundError, RuntimeError) as error:
        print(f"sugar-bc {args.command}: error: {error}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
