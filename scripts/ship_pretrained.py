"""Put a finished pre-training run into the package as a shipped checkpoint (``--init NAME``).

    python scripts/ship_pretrained.py --run RUN --name sugar-cpu --eval EVAL.json --commit COMMIT \
        --command "sugar-bc pretrain ..." --command "sugar-bc pretrain-eval ..." --wall-seconds S [--fp32 encoder]

Writes ``sugar_policy/weights/NAME/``: ``model.safetensors`` (the run's latest weights in fp16, except the tensors
under each ``--fp32`` prefix, kept in fp32), ``pretrained.json`` and ``provenance.json`` (the commands, the corpus's
sub-corpora with their seeds, counts and options, the run's config, steps and commit, notes, the weights' SHA-256,
their size, the fp32 prefixes and the ``pretrain-eval`` numbers). The weights must fit ``MAX_BYTES``.
"""

from __future__ import annotations

import argparse
import json
import shutil
from collections.abc import Sequence
from pathlib import Path

import torch
from safetensors.torch import save_file

from sugar_envs.files import write_json_atomic
from sugar_policy.model.pretrained import (
    PRETRAINED_FILE,
    WEIGHTS_FILE,
    RunLayout,
    are_dotted_prefixes,
    under_prefix,
    unmatched_prefixes,
)
from sugar_policy.pretrain.run import load_pretrained_model
from sugar_policy.pretrain.shipped import PROVENANCE_FILE, SHIPPED, WEIGHTS_ROOT, sha256_of

READ_SUB_CORPORA = tuple(f"{part}{kind}" for part in ("", "val-", "heldout-") for kind in ("single", "multi"))
"""What pre-training (training, validation) and ``pretrain-eval`` read; other folders beside them go unsummarised."""


MAX_BYTES = 10 * 1024 * 1024
"""The most a shipped ``model.safetensors`` may weigh (10 MB): all of a ``cpu`` model fits in fp16, not in fp32."""


def halve_except(model: torch.nn.Module, keep: tuple[str, ...]) -> None:
    """Cast the model's floating parameters and buffers to fp16 in place, except those under a ``keep`` prefix
    and the tensors they share (the decoder's final norm is the encoder's)."""
    kept = {tensor.data_ptr() for name, tensor in model.state_dict(keep_vars=True).items() if under_prefix(name, keep)}
    with torch.no_grad():
        for module in model.modules():
            for tensor in [*module.parameters(recurse=False), *module.buffers(recurse=False)]:
                if tensor.is_floating_point() and tensor.data_ptr() not in kept:
                    tensor.data = tensor.data.half()


def unshared_state(model: torch.nn.Module) -> dict[str, torch.Tensor]:
    """The model's state dict with each tensor it holds under several names kept once, under the first of them in
    sorted order (the name ``save_model`` keeps; ``load_model`` fills in the others). ``save_model`` also records
    the dropped names in the file's metadata, whose order changes from process to process, so two ships of the same
    weights would differ in their bytes and hash; this file has no metadata."""
    state, seen = {}, {}
    for name, tensor in sorted(model.state_dict().items()):
        if tensor.data_ptr() not in seen:
            seen[tensor.data_ptr()] = name
            state[name] = tensor.contiguous()
    return state


def corpus_summary(data: Path) -> dict:
    summary = {}
    for sub in sorted(data / name for name in READ_SUB_CORPORA if (data / name / "corpus.json").exists()):
        info = json.loads((sub / "corpus.json").read_text())
        summary[sub.name] = {"seed": info["seed"], "count": info["count"], "options": info["options"],
                             "catalogue": info["catalogue"], "commit": info.get("commit")}
    return summary


def ship(run: str | Path, name: str, evaluation_file: str | Path, commit: str, commands: Sequence[str],
         wall_seconds: float, notes: Sequence[str] = (), root: Path = WEIGHTS_ROOT, fp32: Sequence[str] = (),
         max_bytes: int = MAX_BYTES) -> Path:
    """Write ``root/SHIPPED[name]`` from run ``run``'s latest weights (fp16 but under the ``fp32`` prefixes) and
    its ``pretrain-eval`` JSON; the folder is replaced in one rename, so an interrupted call leaves the previous
    one."""
    if name not in SHIPPED:
        raise ValueError(f"{name!r} is not a shipped name; add it to SHIPPED first: {sorted(SHIPPED)}")
    fp32 = tuple(fp32)
    if not are_dotted_prefixes(fp32):
        raise ValueError(f"--fp32 takes dotted parameter-name prefixes (encoder, grasp_head), got {list(fp32)}")
    config = json.loads(RunLayout(run).config.read_text())
    model = load_pretrained_model(run)
    if unmatched := unmatched_prefixes(model.state_dict(), fp32):
        raise ValueError(f"--fp32 {unmatched} match no tensor of {run}")
    evaluation = json.loads(Path(evaluation_file).read_text())
    if evaluation["meta"]["step"] != model.step:
        raise ValueError(f"{evaluation_file} scored step {evaluation['meta']['step']}, "
                         f"the run's latest is {model.step}")
    target = root / SHIPPED[name]
    tmp = target.with_name(f".{target.name}.tmp")
    shutil.rmtree(tmp, ignore_errors=True)
    tmp.mkdir(parents=True)
    halve_except(model, fp32)
    weights = tmp / WEIGHTS_FILE
    save_file(unshared_state(model), str(weights))
    weights.chmod(0o644)  # readable by whoever installs the package
    if (size := weights.stat().st_size) > max_bytes:
        shutil.rmtree(tmp)
        raise ValueError(f"the weights take {size} bytes, over the {max_bytes} a shipped checkpoint may: "
                         f"keep fewer tensors in fp32 than {list(fp32)}")
    marker = json.loads((model.source / PRETRAINED_FILE).read_text())
    write_json_atomic(tmp / PRETRAINED_FILE, marker)
    write_json_atomic(tmp / PROVENANCE_FILE, {
        "name": name, "commands": list(commands), "commit": commit, "steps": model.step,
        "wall_seconds": wall_seconds, "notes": list(notes), "sha256": sha256_of(weights),
        "bytes": size, "dtype": "float16",
        "float32": list(fp32), "parameters": sum(p.numel() for p in model.parameters()),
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
    parser.add_argument("--fp32", action="append", default=[],
                        help="a parameter-name prefix whose tensors stay fp32, the rest fp16 (repeat)")
    args = parser.parse_args()
    try:
        target = ship(args.run, args.name, args.eval, args.commit, args.command, args.wall_seconds, args.note,
                      fp32=args.fp32)
    except ValueError as error:
        raise SystemExit(str(error)) from None
    print(f"wrote {target} ({(target / WEIGHTS_FILE).stat().st_size} bytes)")


if __name__ == "__main__":
    main()
