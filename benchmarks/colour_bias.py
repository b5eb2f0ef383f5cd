"""How much a pre-trained checkpoint's recognition reads colour rather than shape. It takes the held-out split's
objects of seen categories in held-out colours (``pretrain-eval``'s ``unseen_colour`` group) and recognises them
as they are and painted each colour of the table. Prints a table and writes JSON.

    python benchmarks/colour_bias.py --checkpoint sugar-cpu-grasp-12k --data corpus [--samples 500]
        [--colours silver red ...] [--out outputs/bench/colour_bias.json]

An object is painted as ``sugar-bc pretrain --recolour`` paints (``sugar_policy.pretrain.recolour.paint``): each
point keeps its shading, in the colour as the training corpus (``single``) renders it. Top-1 is ``pretrain-eval``'s
recognition (the nearest of the category prompts), on the same samples and draws. A model that recognises shapes
scores about the same in every colour; one that reads colour scores well only in the colours a category came in
during training.
"""

from __future__ import annotations

from collections import Counter
from copy import copy
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import torch
import tyro
from tqdm import tqdm

from sugar_envs.colors import COLOURS
from sugar_envs.files import write_json_atomic

AS_RENDERED = "as rendered"


@dataclass(frozen=True)
class ColourBiasConfig:
    """Recognition of held-out-colour objects repainted."""

    checkpoint: str
    """Pre-training run, checkpoint directory or shipped name."""
    data: str
    """Corpus folder with ``single`` (the rendered colours) and ``heldout-single``."""
    samples: int = 500
    """The first samples of ``heldout-single`` looked at (``pretrain-eval``'s default); those of the
    ``unseen_colour`` group are scored."""
    colours: tuple[str, ...] = ()
    """Colour names to paint (empty: every colour of the table)."""
    batch_size: int = 16
    """Clouds per forward pass."""
    out: str = "outputs/bench/colour_bias.json"
    """JSON file to write."""

    def __post_init__(self) -> None:
        for name in ("samples", "batch_size"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or value < 1:
                raise ValueError(f"{name} must be an int >= 1, got {value!r}")
        unknown = sorted(set(self.colours) - {c.name for c in COLOURS})
        if unknown:
            raise ValueError(f"unknown colours {unknown}; the table has {[c.name for c in COLOURS]}")
        if not self.out.endswith(".json"):
            raise ValueError(f"out must be a .json file, got {self.out!r}")


def painted_corpus(arrays, rows: list[int], rgb: np.ndarray):
    """A shallow copy of ``arrays`` (CorpusArrays) whose samples ``rows`` have their objects painted ``rgb``."""
    from sugar_policy.pretrain.recolour import paint

    painted = copy(arrays)
    painted.points = arrays.points.copy()
    for k in rows:
        colours = painted.points[k, :, 3:6].astype(np.float32)
        painted.points[k, :, 3:6] = paint(colours, arrays.instance_id[k] > 0, rgb)
    return painted


def recognise(model, arrays, rows: list[int], categories: list[str], prompt_features: torch.Tensor, bank,
              grouping, batch_size: int) -> list[str]:
    """The top-1 category of each sample ``rows`` of ``arrays``, prepared as ``pretrain-eval`` prepares it."""
    from sugar_policy.pretrain.batch import SamplePrepConfig
    from sugar_policy.pretrain.data import PretrainBatch, PretrainDataset
    from sugar_policy.pretrain.metrics import VALIDATION_SEED, MetricTotals, recognition

    dataset = PretrainDataset({"single": arrays}, bank, grouping, SamplePrepConfig(rotate=False), VALIDATION_SEED,
                              deterministic=True)
    answers = []
    with torch.no_grad(), torch.random.fork_rng(devices=[]):
        torch.manual_seed(VALIDATION_SEED)
        for first in range(0, len(rows), batch_size):
            chunk = rows[first:first + batch_size]
            labels = torch.tensor([categories.index(arrays.meta[k]["objects"][0]["category"]) for k in chunk])
            batch = PretrainBatch.collate([dataset[k] for k in chunk])
            top1 = recognition(model, batch, prompt_features, labels, MetricTotals())
            answers += [categories[i] for i in top1.tolist()]
    return answers


def score(colour: str, truth: list[str], answers: list[str]) -> dict:
    """One table row: top-1 overall and per category, and the wrong answers most often given."""
    hits = Counter(t for t, a in zip(truth, answers, strict=True) if t == a)
    samples = Counter(truth)
    return {"colour": colour, "top1": sum(hits.values()) / len(truth),
            "per_category": {c: {"hits": hits[c], "samples": samples[c]} for c in sorted(samples)},
            "named": dict(Counter(a for t, a in zip(truth, answers, strict=True) if t != a).most_common())}


def format_table(rows: list[dict]) -> str:
    categories = list(rows[0]["per_category"])
    lines = [f"| colour | top-1 | {' | '.join(categories)} | most often named instead |",
             "|---" * (len(categories) + 3) + "|"]
    for row in rows:
        cells = [f"{row['per_category'][c]['hits']}/{row['per_category'][c]['samples']}" for c in categories]
        named = ", ".join(f"{name} {count}" for name, count in list(row["named"].items())[:3])
        lines.append(f"| {row['colour']} | {row['top1']:.3f} | {' | '.join(cells)} | {named} |")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> dict:
    from sugar_policy.bc.collect import git_commit
    from sugar_policy.pretrain.data import CorpusArrays, GroupingSpec, sub_corpus
    from sugar_policy.pretrain.evaluate import object_group
    from sugar_policy.pretrain.metrics import catalogue_categories, heldout_categories, prompt_of
    from sugar_policy.pretrain.recolour import rendered_colours
    from sugar_policy.pretrain.run import load_pretrained_model
    from sugar_policy.pretrain.text_bank import TextBank

    config = tyro.cli(ColourBiasConfig, args=argv, description=__doc__.split("\n\n")[0])
    model = load_pretrained_model(config.checkpoint, "cpu")
    heldout = CorpusArrays(sub_corpus(config.data, "heldout-single"))
    training = CorpusArrays(sub_corpus(config.data, "single"))
    rendered = rendered_colours(training.points, training.instance_id, training.meta)
    del training
    categories = catalogue_categories(heldout.root)
    unseen = heldout_categories(heldout.root)
    rows = [k for k in range(min(config.samples, len(heldout)))
            if object_group(heldout.meta[k]["objects"][0]["category"], unseen, "heldout") == "unseen_colour"]
    if not rows:
        raise ValueError(f"the first {config.samples} samples of {heldout.root} have no seen category in a held-out "
                         f"colour")
    prompts = [prompt_of(c) for c in categories]
    bank = TextBank.build(heldout.strings()[0] | set(prompts), set(), model.text_config)  # items carry teachers
    prompt_features = torch.stack([bank.sentence(p) for p in prompts])
    mc = model.config
    grouping = GroupingSpec(mc.num_points, mc.num_groups, mc.group_size)
    truth = [heldout.meta[k]["objects"][0]["category"] for k in rows]
    table = []
    for colour in tqdm([AS_RENDERED, *(config.colours or [c.name for c in COLOURS])], desc="colours", unit="colour"):
        arrays = heldout if colour == AS_RENDERED else painted_corpus(heldout, rows, rendered[colour])
        answers = recognise(model, arrays, rows, categories, prompt_features, bank, grouping, config.batch_size)
        table.append(score(colour, truth, answers))
    print(format_table(table))
    report = {"config": asdict(config), "rows": table, "samples": len(rows),
              "rendered_colours": {name: rgb.tolist() for name, rgb in rendered.items()},
              "meta": {"checkpoint": str(model.source), "step": model.step, "commit": git_commit()}}
    write_json_atomic(Path(config.out), report)
    return report


if __name__ == "__main__":
    main()
