"""Put a finished pre-training run into the package as a shipped checkpoint (``--init NAME``).

    python scripts/ship_pretrained.py --run RUN --name sugar-cpu --eval EVAL.json --commit COMMIT \
        --command "sugar-bc pretrain ..." --command "sugar-bc pretrain-eval ..." --wall-seconds S

Writes ``sugar_policy/weights/NAME/``: ``model.safetensors`` (the run's latest weights in fp16), ``pretrained.json``
and ``provenance.json`` (the commands, the corpus's sub-corpora with their seeds, counts and options, the run's
config, steps and commit, notes, the weights' SHA-256, their size and the ``pretrain-eval`` numbers).
"""

from __future__ import annotations

import argparse
import json
import shutil
from collections.abc import Sequence
from pathlib import Path

from safetensors.torch import save_model

from sugar_envs.files import write_json_atomic
from sugar_policy.model.pretrained import PRETRAINED_FILE, WEIGHTS_FILE, RunLayout
from sugar_policy.pretrain.run import load_pretrained_model
from sugar_policy.pretrain.shipped import PROVENANCE_FILE, SHIPPED, WEIGHTS_ROOT, sha256_of

READ_SUB_CORPORA = tuple(f"{part}{kind}" for part in ("", "val-", "heldout-") for kind in ("single", "multi"))
"""What pre-training (training, validation) and ``pretrain-eval`` read; other folders beside them go unsummarised."""


def corpus_summary(data: Path) -> dict:
    summary = {}
    for sub in sorted(data / name for name in READ_SUB_CORPORA if (data / name / "corpus.json").exists()):
        info = json.loads((sub / "corpus.json").read_text())
        summary[sub.name] = {"seed": info["seed"], "count": info["count"], "options": info["options"],
                             "catalogue": info["catalogue"], "commit": info.get("commit")}
    return summary


def ship(run: str | Path, name: str, evaluation_file: str | Path, commit: str, commands: Sequence[str],
         wall_seconds: float, notes: Sequence[str] = (), root: Path = WEIGHTS_ROOT) -> Path:
    """Write ``root/SHIPPED[name]`` from run ``run``'s latest weights and its ``pretrain-eval`` JSON; the folder
    is replaced in one rename, so an interrupted call leaves the previous one."""
    if name not in SHIPPED:
        raise ValueError(f"{name!r} is not a shipped name; add it to SHIPPED first: {sorted(SHIPPED)}")
    config = json.loads(RunLayout(run).config.read_text())
    model = load_pretrained_model(run)
    evaluation = json.loads(Path(evaluation_file).read_text())
    if evaluation["meta"]["step"] != model.step:
        raise ValueError(f"{evaluation_file} scored step {evaluation['meta']['step']}, "
                         f"the run's latest is {model.step}")
    target = root / SHIPPED[name]
    tmp = target.with_name(f".{target.name}.tmp")
    shutil.rmtree(tmp, ignore_errors=True)
    tmp.mkdir(parents=True)
    save_model(model.half(), str(tmp / WEIGHTS_FILE))
    (tmp / WEIGHTS_FILE).chmod(0o644)  # readable by whoever installs the package
    marker = json.loads((model.source / PRETRAINED_FILE).read_text())
    write_json_atomic(tmp / PRETRAINED_FILE, marker)
    weights = tmp / WEIGHTS_FILE
    write_json_atomic(tmp / PROVENANCE_FILE, {
        "name": name, "commands": list(commands), "commit": commit, "steps": model.step,
        "wall_seconds": wall_seconds, "notes": list(notes), "sha256": sha256_of(weights),
        "bytes": weights.stat().st_size, "dtype": "float16", "parameters": sum(p.numel() for p in model.parameters()),
        "corpus": corpus_summary(Path(config["pretrain"]["data"])), "pretrain_config": config["pretrain"],
        "model_config": config["model"], "evaluation": {k: evaluation[k] for k in
                                                        ("recognition", "grounding", "instances", "grasps")},
    })
    shutil.rmtree(target, ignore_errors=True)
    tmp.replace(target)
    return target


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--run", required=True)
    parser.add_argument("--name", required=True, choices=sorted(SHIPPED))
    parser.add_argument("--eval", required=True, help="pretrain-eval JSON of the run's latest checkpoint")
    parser.add_argument("--commit", required=True, help="commit the run was trained at")
    parser.add_argument("--command", action="append", default=[], help="a command that made it (repeat)")
    parser.add_argument("--wall-seconds", type=float, required=True, help="wall time of the pre-training run")
    parser.add_argument("--note", action="append", default=[], help="what a reader should know about the run (repeat)")
    args = parser.parse_args()
    try:
        target = ship(args.run, args.name, args.eval, args.commit, args.command, args.wall_seconds, args.note)
    except ValueError as error:
        raise SystemExit(str(error)) from None
    print(f"wrote {target} ({(target / WEIGHTS_FILE).stat().st_size} bytes)")


if __name__ == "__main__":
    main()
