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
from pathlib import Path

from safetensors.torch import save_model

from sugar_envs.files import write_json_atomic
from sugar_policy.model.pretrained import PRETRAINED_FILE, WEIGHTS_FILE, RunLayout
from sugar_policy.pretrain.run import load_pretrained_model
from sugar_policy.pretrain.shipped import PROVENANCE_FILE, SHIPPED, WEIGHTS_ROOT, sha256_of


def corpus_summary(data: Path) -> dict:
    summary = {}
    for sub in sorted(p for p in data.iterdir() if (p / "corpus.json").exists()):
        info = json.loads((sub / "corpus.json").read_text())
        summary[sub.name] = {"seed": info["seed"], "count": info["count"], "options": info["options"],
                             "catalogue": info["catalogue"], "commit": info.get("commit")}
    return summary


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
    layout = RunLayout(args.run)
    config = json.loads(layout.config.read_text())
    model = load_pretrained_model(args.run)
    evaluation = json.loads(Path(args.eval).read_text())
    if evaluation["meta"]["step"] != model.step:
        raise SystemExit(f"{args.eval} scored step {evaluation['meta']['step']}, the run's latest is {model.step}")
    target = WEIGHTS_ROOT / SHIPPED[args.name]
    tmp = target.with_name(f".{target.name}.tmp")
    shutil.rmtree(tmp, ignore_errors=True)
    tmp.mkdir(parents=True)
    save_model(model.half(), str(tmp / WEIGHTS_FILE))
    (tmp / WEIGHTS_FILE).chmod(0o644)  # readable by whoever installs the package
    marker = json.loads((model.source / PRETRAINED_FILE).read_text())
    write_json_atomic(tmp / PRETRAINED_FILE, marker)
    weights = tmp / WEIGHTS_FILE
    write_json_atomic(tmp / PROVENANCE_FILE, {
        "name": args.name, "commands": args.command, "commit": args.commit, "steps": model.step,
        "wall_seconds": args.wall_seconds, "notes": args.note, "sha256": sha256_of(weights),
        "bytes": weights.stat().st_size,
        "dtype": "float16", "parameters": sum(p.numel() for p in model.parameters()),
        "corpus": corpus_summary(Path(config["pretrain"]["data"])), "pretrain_config": config["pretrain"],
        "model_config": config["model"], "evaluation": {k: evaluation[k] for k in
                                                        ("recognition", "grounding", "instances", "grasps")},
    })
    shutil.rmtree(target, ignore_errors=True)
    tmp.replace(target)
    print(f"wrote {target} ({(target / WEIGHTS_FILE).stat().st_size} bytes)")


if __name__ == "__main__":
    main()
