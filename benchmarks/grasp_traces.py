"""Where closed-loop episodes fail, from ``sugar-bc eval``'s per-episode traces, beside ``sugar-bc heldout``'s errors.

For each run: the successes, the episodes whose task state ever reports ``grasped`` (tasks that have it), and the
median turn between the orientations of the first two keysteps the policy sent. With ``HELDOUT`` directories, the
held-out median position and rotation errors at ``--keystep`` and Spearman's rank correlation over the runs of the
successes (and of the episodes ever grasped) with each (scipy). Prints a table and writes JSON.

    python benchmarks/grasp_traces.py --task SugarPickLift-v0 --keystep 1 --run scratch=EVAL_DIR:HELDOUT_DIR
        --run pretrained=EVAL_DIR:HELDOUT_DIR [--out outputs/bench/grasp_traces.json]

``EVAL_DIR`` is an ``sugar-bc eval --out`` directory, ``HELDOUT_DIR`` a ``sugar-bc heldout`` one (``RUN/heldout``).
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

from sugar_envs.files import write_json_atomic
from sugar_policy.bc.heldout import rotation_parts_deg


def parse_run(text: str) -> tuple[str, Path, Path | None]:
    """``NAME=EVAL_DIR[:HELDOUT_DIR]`` -> (name, eval dir, heldout dir or None)."""
    name, sep, paths = text.partition("=")
    if not sep or not name or not paths:
        raise ValueError(f"--run takes NAME=EVAL_DIR[:HELDOUT_DIR], got {text!r}")
    evaluation, _, heldout = paths.partition(":")
    return name, Path(evaluation), Path(heldout) if heldout else None


def trace_summary(report: dict) -> dict:
    """Successes, episodes ever grasped (None when the task state has no ``grasped``) and the median turn (deg)
    between the first two keystep actions of one ``sugar-bc eval`` task report."""
    episodes = report["results"]
    states = [[step["task_state"] for step in episode["trace"]] for episode in episodes]
    has_grasp = any("grasped" in state for episode in states for state in episode)
    pairs = [e["trace"][:2] for e in episodes if len(e["trace"]) > 1]
    turns = rotation_parts_deg(np.array([second["action"][3:7] for _, second in pairs], float).reshape(-1, 4),
                               np.array([first["action"][3:7] for first, _ in pairs], float).reshape(-1, 4))[2]
    return {"episodes": len(episodes), "successes": sum(bool(e["success"]) for e in episodes),
            "ever_grasped": sum(any(s.get("grasped") for s in episode) for episode in states) if has_grasp else None,
            "turn_first_two_keysteps_deg": float(np.median(turns)) if len(turns) else None}


def heldout_row(directory: Path, task: str, keystep: int) -> dict:
    report = json.loads((directory / f"{task}.json").read_text())
    rows = [row for row in report["keysteps"] if row["keystep"] == keystep]
    if not rows:
        raise ValueError(f"{directory / f'{task}.json'} has no keystep {keystep}")
    return {"position_median_cm": rows[0]["position_median_cm"], "rotation_median_deg": rows[0]["rotation_median_deg"]}


def correlations(rows: list[dict]) -> dict:
    """Spearman's rho and p of the successes (and of the episodes ever grasped, where the task has it) against each
    held-out error, over the runs that have one: {outcome: {error: {rho, p, runs}}}."""
    from scipy.stats import spearmanr

    rows = [row for row in rows if "heldout" in row]
    if len(rows) < 3:
        return {}
    out: dict = {}
    for outcome in ("successes", "ever_grasped"):
        if any(row[outcome] is None for row in rows):
            continue
        counts = [row[outcome] for row in rows]
        for key in ("position_median_cm", "rotation_median_deg"):
            errors = [row["heldout"][key] for row in rows]
            if len(set(counts)) < 2 or len(set(errors)) < 2:  # a constant has no rank order: no correlation
                rho = p = None
            else:
                result = spearmanr(errors, counts)
                rho, p = float(result.statistic), float(result.pvalue)
            out.setdefault(outcome, {})[key] = {"rho": rho, "p": p, "runs": len(rows)}
    return out


def main(argv: list[str] | None = None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--task", required=True)
    parser.add_argument("--keystep", type=int, default=1, help="held-out keystep to compare (default 1)")
    parser.add_argument("--run", action="append", required=True, help="NAME=EVAL_DIR[:HELDOUT_DIR], repeatable")
    parser.add_argument("--out", default="outputs/bench/grasp_traces.json")
    args = parser.parse_args(argv)
    rows = []
    for name, evaluation, heldout in map(parse_run, args.run):
        row = {"run": name, **trace_summary(json.loads((evaluation / f"{args.task}.json").read_text()))}
        if heldout is not None:
            row["heldout"] = heldout_row(heldout, args.task, args.keystep)
        rows.append(row)
    result = {"task": args.task, "keystep": args.keystep, "runs": rows, "spearman": correlations(rows)}
    print(f"{'run':24} {'success':>8} {'grasped':>8} {'turn 0-1':>8} {'pos cm':>7} {'rot deg':>7}")
    nan = float("nan")
    for row in rows:
        held = row.get("heldout", {})
        grasped = "-" if row["ever_grasped"] is None else row["ever_grasped"]
        turn = nan if row["turn_first_two_keysteps_deg"] is None else row["turn_first_two_keysteps_deg"]
        print(f"{row['run']:24} {row['successes']:>4}/{row['episodes']:<3} {grasped:>8} {turn:>8.1f} "
              f"{held.get('position_median_cm', nan):>7.2f} {held.get('rotation_median_deg', nan):>7.1f}")
    for outcome, errors in result["spearman"].items():
        for key, value in errors.items():
            if value["rho"] is None:
                print(f"Spearman, {outcome} against held-out {key}: undefined, one of them is the same in every run")
                continue
            print(f"Spearman, {outcome} against held-out {key} at keystep {args.keystep}: rho {value['rho']:+.2f}, "
                  f"p {value['p']:.2g} ({value['runs']} runs)")
    write_json_atomic(args.out, result)
    print(f"wrote {args.out}")
    return result


if __name__ == "__main__":
    main()
