"""Metrics of the pre-training tasks on prepared batches, for the validation at every checkpoint and for
``sugar-bc pretrain-eval``.

- recognition: the [txt] output of a single object's full (unmasked) encoding against the teacher's sentence
  embeddings of category prompts (``a cube``, ``a teddy bear``, ...): nearest by cosine, top-1 / top-5;
- grounding: the predicted mask (sigmoid > 0.5) of the referred object against its points: IoU, Acc@0.25,
  Acc@0.5; the same for the mask snapped to the instance query that overlaps it most (``*_snapped``,
  ``model.snap_to_instances``);
- instances: predicted instances are queries with objectness > 0.5 and their masks (sigmoid > 0.5); mean IoU of
  the object instances after Hungarian matching on IoU (0 for a missed one), and AP@0.5 over the dataset with
  predictions ranked by objectness (a prediction that covers the kept table is neither right nor wrong);
- masked points: the xyz Chamfer distance of the reconstructed groups (normalised units);
- grasps: the share of each cloud's 10 highest-scoring points that have a grasp label;
- places (where the model has the place head): the distance (cm) of the located point from the named one, and
  the share within 5 cm.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F
from scipy.optimize import linear_sum_assignment

from sugar_policy.pretrain.data import CorpusArrays, GroupingSpec, PretrainBatch, PretrainDataset
from sugar_policy.pretrain.losses import chamfer_with_colour, object_scores
from sugar_policy.pretrain.masks import mask_iou, mask_iou_rows
from sugar_policy.pretrain.model import snap_to_instances
from sugar_policy.pretrain.text_bank import TextBank

VALIDATION_SEED = 12345
"""Seed of the validation samples' preparation and masks: the same clouds at every checkpoint."""


def category_prompts(corpus_root: str | Path) -> list[str]:
    """``a {category}`` for every category of the corpus's catalogue (seen and held out), sorted."""
    return [prompt_of(c) for c in catalogue_categories(corpus_root)]


def prompt_of(category: str) -> str:
    return f"a {category}"


def catalogue_categories(corpus_root: str | Path) -> list[str]:
    manifest = json.loads((Path(corpus_root) / "catalogue.json").read_text())
    return sorted({entry["category"] for entry in manifest})


def heldout_categories(corpus_root: str | Path) -> set[str]:
    """Categories with no object in the training split."""
    manifest = json.loads((Path(corpus_root) / "catalogue.json").read_text())
    seen = {e["category"] for e in manifest if e["split"] == "train"}
    return {e["category"] for e in manifest} - seen


def average_precision(scores: list[float], hits: list[bool], positives: int) -> float:
    """All-point interpolated AP of predictions ranked by score (hits: true positive or not)."""
    if positives == 0:
        return float("nan")
    order = np.argsort(-np.asarray(scores, float), kind="stable")
    tp = np.asarray(hits, float)[order]
    if not len(tp):
        return 0.0
    recall = np.cumsum(tp) / positives
    precision = np.cumsum(tp) / np.arange(1, len(tp) + 1)
    precision = np.maximum.accumulate(precision[::-1])[::-1]
    steps = np.diff(np.concatenate([[0.0], recall]))
    return float((steps * precision).sum())


class MetricTotals:
    """Sums over batches of the metrics below."""

    def __init__(self):
        self.values: dict[str, list[float]] = {}
        self.ap_scores, self.ap_hits, self.ap_positives = [], [], 0

    def add(self, name: str, values) -> None:
        self.values.setdefault(name, []).extend(float(v) for v in np.atleast_1d(values))

    def mean(self, name: str) -> float:
        values = self.values.get(name, [])
        return float(np.mean(values)) if values else float("nan")


def recognition(model, batch: PretrainBatch, prompt_features: torch.Tensor, labels: torch.Tensor,
                totals: MetricTotals, prefix: str = "recognition") -> torch.Tensor:
    """``labels`` (B,) index of each cloud's category among the prompts; returns (B,) the index of the prompt
    nearest each cloud's [txt] feature (its top-1 answer)."""
    encoding = model.encode(batch.points, batch.centre_idx, batch.group_idx)
    _, text = model.cross_modal(encoding)
    similarity = F.normalize(text, dim=-1) @ F.normalize(prompt_features, dim=-1).T
    ranks = (similarity > similarity.gather(1, labels[:, None])).sum(1)
    totals.add(f"{prefix}_top1", (ranks < 1).float())
    totals.add(f"{prefix}_top5", (ranks < 5).float())
    return similarity.argmax(dim=1)


def masked_points(model, batch: PretrainBatch, totals: MetricTotals, prefix: str) -> None:
    out = model(batch)
    _, parts = chamfer_with_colour(out["mpm"].pred, out["mpm"].target)
    totals.add(f"{prefix}_mpm_xyz", parts["xyz"])


def scene_tasks(model, batch: PretrainBatch, object_masks: list[torch.Tensor], plane_masks: list[torch.Tensor | None],
                totals: MetricTotals, expression_labels: list[tuple[str, ...]] | None = None,
                place_kinds: list[str] | None = None) -> None:
    """Instances and grounding on a multi-object batch; ``object_masks[b]`` (K, N) the objects' masks,
    ``plane_masks[b]`` (N,) the kept table's points or None; ``expression_labels``, labels of each expression in
    slot order (cloud, then slot; such as its type), adds Acc@0.5 and pick per label; ``place_kinds``, the kind of
    each place phrase in the same order, adds the place metrics per kind."""
    encoding = model.encode(batch.points, batch.centre_idx, batch.group_idx)
    features = model.point_features(batch.points, encoding)
    logits = model.ground(encoding, features, batch.expression_tokens, batch.expression_padding)
    valid = batch.expression_valid
    ins = model.instances(encoding, features)
    if bool(valid.any()):
        target = batch.expression_target[valid]
        hits = {}
        for suffix, pred in (("", logits[valid] > 0), ("_snapped", snap_to_instances(logits, ins.mask_logits)[valid])):
            iou = mask_iou_rows(pred, target)
            hits[suffix] = (iou >= 0.5).float()
            totals.add(f"grounding_iou{suffix}", iou)
            totals.add(f"grounding_acc_25{suffix}", (iou >= 0.25).float())
            totals.add(f"grounding_acc_50{suffix}", hits[suffix])
        hit_50 = hits[""]
        picked = picked_object_hits(logits[valid], target, [object_masks[b] for b in valid.nonzero()[:, 0].tolist()])
        totals.add("grounding_pick", picked)
        if expression_labels is not None:
            for labels, hit, pick in zip(expression_labels, hit_50.tolist(), picked.tolist(), strict=True):
                for label in labels:
                    totals.add(f"grounding_acc_50_{label}", hit)
                    totals.add(f"grounding_pick_{label}", pick)
    if model.heads.place and batch.place_valid is not None and bool(batch.place_valid.any()):
        error = (model.locate(encoding, batch.place_tokens, batch.place_padding) - batch.place_target).norm(dim=-1)
        centimetres = (error * batch.radius[:, None] * 100)[batch.place_valid]
        totals.add("place_error_cm", centimetres)
        totals.add("place_acc_5cm", (centimetres <= 5).float())
        if place_kinds is not None:
            for kind, distance in zip(place_kinds, centimetres.tolist(), strict=True):
                totals.add(f"place_error_cm_{kind}", distance)
                totals.add(f"place_acc_5cm_{kind}", float(distance <= 5))
    keep = ins.objectness_logits > 0
    for b in range(len(batch)):
        pred = ins.mask_logits[b][keep[b]] > 0
        scores = ins.objectness_logits[b][keep[b]].sigmoid()
        gt = object_masks[b]
        if len(gt) == 0:
            continue
        iou = mask_iou(pred, gt) if len(pred) else torch.zeros(0, len(gt))
        matched = np.zeros(len(gt))
        if len(pred):
            rows, cols = linear_sum_assignment(-iou.numpy())
            matched[cols] = iou.numpy()[rows, cols]
        totals.add("instances_iou", matched)
        taken = np.zeros(len(gt), bool)
        plane_iou = (mask_iou(pred, plane_masks[b][None]) [:, 0] if plane_masks[b] is not None and len(pred)
                     else torch.zeros(len(pred)))
        totals.ap_positives += len(gt)
        for q in torch.argsort(scores, descending=True).tolist():
            row = iou[q].numpy().copy()
            row[taken] = -1
            best = int(row.argmax())
            if row[best] >= 0.5:
                taken[best] = True
                totals.ap_scores.append(float(scores[q]))
                totals.ap_hits.append(True)
            elif float(plane_iou[q]) < 0.5:
                totals.ap_scores.append(float(scores[q]))
                totals.ap_hits.append(False)


def picked_object_hits(logits: torch.Tensor, targets: torch.Tensor, objects: list[torch.Tensor]) -> torch.Tensor:
    """(E,) 1.0 where the object whose points have the highest mean logit is the named one (IoU >= 0.5 with the
    target mask), for E expressions' (E, N) logits and targets and each one's (K, N) object masks: grounding's
    choice of object, apart from the quality of its mask."""
    hits = torch.zeros(len(logits))
    for i, (row, target, masks) in enumerate(zip(logits, targets, objects, strict=True)):
        if len(masks):
            chosen = int(object_scores(row.float(), masks).argmax())
            hits[i] = float(mask_iou(masks[chosen][None], target[None])[0, 0] >= 0.5)
    return hits


def grasp_precision(model, batch: PretrainBatch, totals: MetricTotals, top: int = 10) -> None:
    encoding = model.encode(batch.points, batch.centre_idx, batch.group_idx)
    grasps = model.grasps(model.point_features(batch.points, encoding))
    best = grasps.logit.topk(top, dim=1).indices
    totals.add("grasp_precision_at_10", batch.grasp_valid.gather(1, best).float().mean(1))


def batches(dataset: PretrainDataset, kind: str, count: int, batch_size: int):
    """(indices, batch, prepared samples) of the first ``count`` samples of ``kind``."""
    start, size = dataset.offsets[kind]
    indices = list(range(start, start + min(count, size)))
    for first in range(0, len(indices), batch_size):
        chunk = indices[first:first + batch_size]
        items = [dataset[k] for k in chunk]
        yield chunk, PretrainBatch.collate(items), items


def object_and_plane_masks(items: list[dict]) -> tuple[list, list]:
    """The object instances (K, N) and the kept plane (N,) of each prepared sample."""
    objects, planes = [], []
    for item in items:
        masks = torch.as_tensor(item["instance_masks"])
        is_plane = torch.as_tensor(item["instance_features"]).abs().sum(1) == 0
        objects.append(masks[~is_plane])
        planes.append(masks[is_plane][0] if bool(is_plane.any()) else None)
    return objects, planes


class Validator:
    """The per-task validation metrics of a model on fixed samples of the validation corpora."""

    def __init__(self, corpora: dict[str, CorpusArrays], bank: TextBank, grouping: GroupingSpec, config, prompts,
                 batch_size: int = 16):
        self.dataset = PretrainDataset(corpora, bank, grouping, config.prep, VALIDATION_SEED,
                                       config.min_instance_points, deterministic=True,
                                       places_per_scene=min(1, config.places_per_scene),
                                       place_kinds=config.place_kinds)
        self.count, self.batch_size = config.val_samples, batch_size
        self.prompts = prompts
        self.prompt_features = torch.stack([bank.sentence(p) for p in prompts])
        self.labels = {}
        if "single" in corpora:
            single = corpora["single"]
            for i in range(min(self.count, len(single))):
                self.labels[i] = prompts.index(prompt_of(single.meta[i]["objects"][0]["category"]))

    def __call__(self, model) -> dict[str, float]:
        device = next(model.parameters()).device
        totals = MetricTotals()
        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(VALIDATION_SEED)
            for kind in ("single", "multi", "grasp"):
                if self.dataset.offsets[kind][1] == 0:
                    continue
                for chunk, batch, items in batches(self.dataset, kind, self.count, self.batch_size):
                    batch = batch.to(device)
                    if kind == "single":
                        masked_points(model, batch, totals, "single")
                        start = self.dataset.offsets["single"][0]
                        labels = torch.tensor([self.labels[k - start] for k in chunk], device=device)
                        recognition(model, batch, self.prompt_features.to(device), labels, totals)
                    elif kind == "multi":
                        masked_points(model, batch, totals, "multi")
                        scene_tasks(model, batch, *object_and_plane_masks(items), totals)
                    else:
                        grasp_precision(model, batch, totals)
        metrics = {name: totals.mean(name) for name in totals.values}
        if totals.ap_positives:
            metrics["instances_ap50"] = average_precision(totals.ap_scores, totals.ap_hits, totals.ap_positives)
        return metrics
