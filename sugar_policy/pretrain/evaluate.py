"""``sugar-bc pretrain-eval``: a pre-trained checkpoint on the held-out corpora (objects and colours never trained
on, seeds never used in training).

- **recognition** (``heldout-single``): the [txt] output of each object's full encoding, nearest among the
  teacher's embeddings of ``a {category}`` for every catalogue category; top-1 / top-5 for the held-out categories
  and for seen categories in held-out colours, with the chance levels (1 / categories, 5 / categories);
- **grounding** (``heldout-multi``): one referring expression per scene; IoU of the predicted mask, Acc@0.25,
  Acc@0.5, and Acc@0.5 per expression type (attribute, superlative, relation); beside them ``pick``, the share
  whose highest mean logit over an object's points is on the named object: the choice of object apart from the
  quality of its mask; and ``*_snapped``, the same metrics for the mask replaced by the instance head's mask that
  overlaps it most (``model.snap_to_instances``);
- **places** (``heldout-multi``, only for a model with the place head): one place phrase of each kind per scene
  (``side`` and ``far_side``, whichever kinds the run trained on); the located point's distance from the named one
  (cm) and the share within 5 cm, over all phrases and per kind;
- **instances** (``heldout-multi``): mean IoU of the matched object instances and AP@0.5;
- **grasps** (``heldout-single``, simulator): per object, the ``grasps_per_object`` points with the highest grasp
  logits give grasp poses, each tried in a simulated close-and-lift (``sugar_envs.scenes.grasp_check``); the
  same number of grasps drawn at random from the object's antipodal library is the baseline. Both open the
  gripper fully (the model predicts no width). Beside them, for each predicted grasp, the library grasp nearest
  to its position: the median distance to it and its lift rate, which say whether the predictions miss by place
  (the nearest library grasps lift, the predictions do not) or pick places where grasps are hard. ``refined``: the
  ``grasp_candidates`` highest-logit grasps refined on the object's cloud (``sugar_envs.scenes.cloud_grasps``),
  the ``grasps_per_object`` best-scoring of them tried. Two model-free controls say what the model adds:
  ``topdown_centroid``, straight down above the cloud's centroid at random yaws, and the same refined. Two rows
  swap parts between the predictions and that control to say which part fails: ``predicted_rotation_at_centroid``
  and ``topdown_at_predicted_position`` (``swapped_grasps``).
  ``*_downward_share``: the share of the predicted, random library and top-down grasps (floating) whose approach
  is within 45 degrees of straight down, which says whether a grasp head has learnt more than the top-down mode.

The clouds are shown as the corpus recorded them, in the robot's frame (no rotation about the vertical): the
expressions name the robot's left and right, which a rotated cloud no longer has. The table is kept half the time,
as in training. Metric definitions: ``sugar_policy.pretrain.metrics``. The JSON has the top-level keys
``recognition``, ``grounding``, ``instances`` and ``grasps`` (metric name -> value, fractions in [0, 1]), ``places``
for a model with the place head, and ``meta``; beside them two breakdowns that say where a score is lost:
``recognition_errors`` (per group, the objects named wrong and what they were named) and ``grasp_categories`` (per
category, the predicted and random lift rates, floating and on the table).
"""

from __future__ import annotations

from collections import Counter, defaultdict
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from tqdm import tqdm

from sugar_envs.files import write_json_atomic
from sugar_envs.scenes.expressions import EXPRESSION_TYPES, PLACE_KINDS, expression_type
from sugar_policy.pretrain.batch import SamplePrepConfig, prepare_sample
from sugar_policy.pretrain.data import CorpusArrays, GroupingSpec, PretrainDataset, sub_corpus
from sugar_policy.pretrain.losses import rotation_from_6d
from sugar_policy.pretrain.metrics import (
    VALIDATION_SEED,
    MetricTotals,
    average_precision,
    batches,
    catalogue_categories,
    heldout_categories,
    object_and_plane_masks,
    prompt_of,
    recognition,
    scene_tasks,
)
from sugar_policy.pretrain.text_bank import TextBank

SPLIT_GROUPS = {"heldout": ("unseen_category", "unseen_colour"), "val": ("seen",)}
"""The object groups each split reports recognition and grounding for: held-out objects are of a category training
never saw, or of a seen category in a held-out colour; validation objects are training's."""


def object_group(category: str, unseen: set[str], split: str) -> str:
    if split == "val":
        return "seen"
    return "unseen_category" if category in unseen else "unseen_colour"


def target_group(meta: dict, text: str, unseen: set[str], split: str = "heldout") -> str:
    """The group of the object that expression ``text`` of a scene (its ``meta``) names."""
    target = dict(meta["expressions"])[text]
    return object_group(next(o["category"] for o in meta["objects"] if o["instance_id"] == target), unseen, split)


@dataclass(frozen=True)
class PretrainEvalConfig:
    """Evaluate a pre-trained checkpoint on held-out scenes."""

    checkpoint: str
    """Pre-training run, checkpoint directory or shipped name (``sugar-cpu``)."""
    data: str
    """Corpus folder with ``heldout-single`` and ``heldout-multi`` (``scripts/make_corpus.sh``)."""
    out: str
    """JSON file to write."""
    split: str = "heldout"
    """Corpora scored: ``heldout`` (objects and colours training never drew; the targets are set on it) or ``val``
    (``val-single`` / ``val-multi``: new scenes of training's objects, to see what the unseen objects cost)."""
    samples: int = 500
    """Samples of each held-out corpus scored (at most as many as there are)."""
    grasp_objects: int = 50
    """Objects of ``heldout-single`` whose grasps are tried in the simulator (0: skip the grasp test)."""
    grasps_per_object: int = 4
    """Predicted (and random library) grasps tried per object."""
    grasp_candidates: int = 16
    """Predicted grasps (highest logits) refined on the cloud, of which the ``grasps_per_object`` best-scoring
    ones are tried as the refined grasps (``sugar_envs.scenes.cloud_grasps``)."""
    batch_size: int = 16
    """Clouds per forward pass."""
    device: str = "auto"
    """``auto``, ``cpu`` or ``cuda``."""

    def __post_init__(self) -> None:
        for name in ("samples", "grasp_objects", "grasps_per_object", "grasp_candidates", "batch_size"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or value < (0 if name == "grasp_objects" else 1):
                raise ValueError(f"{name} must be an int >= {0 if name == 'grasp_objects' else 1}, got {value!r}")
        if self.grasp_candidates < self.grasps_per_object:
            raise ValueError(f"grasp_candidates ({self.grasp_candidates}) must be at least grasps_per_object "
                             f"({self.grasps_per_object})")
        if self.split not in SPLIT_GROUPS:
            raise ValueError(f"split must be one of {sorted(SPLIT_GROUPS)}, got {self.split!r}")
        if not self.out.endswith(".json"):
            raise ValueError(f"out must be a .json file, got {self.out!r}")


def evaluate_pretrained(config: PretrainEvalConfig) -> dict:
    from sugar_policy.bc.collect import git_commit
    from sugar_policy.pretrain.run import load_pretrained_model
    from sugar_policy.trainer import resolve_device

    device = resolve_device(config.device)
    model = load_pretrained_model(config.checkpoint, str(device))
    single = CorpusArrays(sub_corpus(config.data, f"{config.split}-single"))
    multi = CorpusArrays(sub_corpus(config.data, f"{config.split}-multi"))
    groups = SPLIT_GROUPS[config.split]
    categories = catalogue_categories(single.root)
    prompts = [prompt_of(c) for c in categories]
    places = model.heads.place
    place_kinds = PLACE_KINDS if places else ()
    sentences, expressions = multi.strings(place_kinds)
    bank = TextBank.build(sentences | single.strings()[0] | set(prompts), expressions, model.text_config)
    mc = model.config
    grouping = GroupingSpec(mc.num_points, mc.num_groups, mc.group_size)
    dataset = PretrainDataset({"single": single, "multi": multi}, bank, grouping, SamplePrepConfig(rotate=False),
                              VALIDATION_SEED, deterministic=True, places_per_scene=int(places),
                              place_kinds=place_kinds)
    totals = MetricTotals()
    unseen = heldout_categories(single.root)
    prompt_features = torch.stack([bank.sentence(p) for p in prompts]).to(device)
    answered = {group: [] for group in groups}  # (category, colour, top-1 answer) of each recognised object
    with torch.no_grad(), torch.random.fork_rng(devices=[]):
        torch.manual_seed(VALIDATION_SEED)
        for chunk, batch, _ in tqdm(list(batches(dataset, "single", config.samples, config.batch_size)),
                                 desc="recognition", unit="batch"):
            cats = [single.meta[k]["objects"][0]["category"] for k in chunk]
            labels = torch.tensor([categories.index(c) for c in cats], device=device)
            for group in groups:
                chosen = [i for i, c in enumerate(cats) if object_group(c, unseen, config.split) == group]
                if chosen:
                    answers = recognition(model, subset(batch, chosen).to(device), prompt_features, labels[chosen],
                                          totals, prefix=group)
                    for i, answer in zip(chosen, answers.tolist(), strict=True):
                        obj = single.meta[chunk[i]]["objects"][0]
                        answered[group].append((obj["category"], obj["colour"], categories[answer]))
        start = dataset.offsets["multi"][0]
        for chunk, batch, items in tqdm(batches(dataset, "multi", config.samples, config.batch_size),
                                        total=-(-min(config.samples, dataset.offsets["multi"][1]) // config.batch_size),
                                        desc="grounding + instances", unit="batch"):
            labels = [(expression_type(text), target_group(multi.meta[k - start], text, unseen, config.split))
                      for k, item in zip(chunk, items, strict=True) for text in item["expressions"]]
            kinds = [kind for item in items for kind in item.get("place_kinds", [])]
            scene_tasks(model, batch.to(device), *object_and_plane_masks(items), totals, labels, kinds)
    label_names = (*EXPRESSION_TYPES, *groups)
    grasp_rates, grasp_categories = (grasp_lift_rates(model, single, grouping, config, device)
                                     if config.grasp_objects else ({}, {}))
    report = {
        "recognition": {
            **{f"{g}_top{k}": totals.mean(f"{g}_top{k}") for g in groups for k in (1, 5)},
            "chance_top1": 1 / len(categories), "chance_top5": min(1.0, 5 / len(categories)),
            **{f"{g}_samples": len(totals.values.get(f"{g}_top1", [])) for g in groups},
        },
        "recognition_errors": {group: recognition_errors(answered[group]) for group in groups},
        "grounding": {"acc_25": totals.mean("grounding_acc_25"), "acc_50": totals.mean("grounding_acc_50"),
                      "miou": totals.mean("grounding_iou"), "pick": totals.mean("grounding_pick"),
                      **{f"{name}_snapped": totals.mean(f"grounding_{name}_snapped") for name in ("acc_25", "acc_50")},
                      "miou_snapped": totals.mean("grounding_iou_snapped"),
                      **{f"acc_50_{label}": totals.mean(f"grounding_acc_50_{label}") for label in label_names},
                      **{f"pick_{label}": totals.mean(f"grounding_pick_{label}") for label in label_names},
                      **{f"expressions_{label}": len(totals.values.get(f"grounding_acc_50_{label}", []))
                         for label in label_names},
                      "expressions": len(totals.values.get("grounding_iou", []))},
        "instances": {"miou": totals.mean("instances_iou"),
                      "ap50": average_precision(totals.ap_scores, totals.ap_hits, totals.ap_positives),
                      "instances": totals.ap_positives},
        "grasps": grasp_rates,
        "grasp_categories": grasp_categories,
        **({"places": place_report(totals, place_kinds)} if places else {}),
        "meta": {"checkpoint": str(model.source), "step": model.step, "data": str(config.data),
                 "split": config.split, "categories": len(categories), "heldout_categories": sorted(unseen),
                 "commit": git_commit()},
    }
    write_json_atomic(Path(config.out), report)
    return report


def recognition_errors(answered: list[tuple[str, str, str]]) -> list[dict]:
    """Per (category, colour) of the recognised objects that have a wrong top-1 answer: samples, wrong answers and
    what they were named (most often first), the objects with the most wrong answers first."""
    samples = Counter((category, colour) for category, colour, _ in answered)
    named: dict[tuple[str, str], Counter] = {}
    for category, colour, answer in answered:
        if answer != category:
            named.setdefault((category, colour), Counter())[answer] += 1
    rows = [{"category": category, "colour": colour, "samples": samples[category, colour],
             "wrong": sum(names.values()), "named": dict(names.most_common())}
            for (category, colour), names in named.items()]
    return sorted(rows, key=lambda row: (-row["wrong"], row["category"], row["colour"]))


def format_recognition_errors(report: dict, rows: int = 5) -> str:
    """The objects recognised wrong most often, per group: ``blob/white 20 of 141: block 10, domino 9``."""
    lines = []
    for group, errors in report.get("recognition_errors", {}).items():
        for row in errors[:rows]:
            names = ", ".join(f"{name} {count}" for name, count in row["named"].items())
            lines.append(f"recognition errors ({group}): {row['category']}/{row['colour']} {row['wrong']} of "
                         f"{row['samples']}: {names}")
    return "\n".join(lines)


def place_report(totals: MetricTotals, kinds: tuple[str, ...]) -> dict:
    """Place error (cm), share within 5 cm and phrase count over all phrases, then per kind (``_side``,
    ``_far_side``)."""
    report = {}
    for suffix in ("", *(f"_{kind}" for kind in kinds)):
        report[f"error_cm{suffix}"] = totals.mean(f"place_error_cm{suffix}")
        report[f"acc_5cm{suffix}"] = totals.mean(f"place_acc_5cm{suffix}")
        report[f"phrases{suffix}"] = len(totals.values.get(f"place_error_cm{suffix}", []))
    return report


def subset(batch, rows: list[int]):
    from dataclasses import replace

    index = torch.tensor(rows)
    return replace(batch, points=batch.points[index], centre_idx=batch.centre_idx[index],
                   group_idx=batch.group_idx[index], teacher=None if batch.teacher is None else batch.teacher[index])


def predicted_grasps(model, sample: dict, grouping: GroupingSpec, count: int, device) -> np.ndarray:
    """(count, 4, 4) world-frame TCP poses at the points of highest grasp logit of one object's cloud."""
    from sugar_policy.model.grouping import group_cloud

    prepared = prepare_sample(sample, SamplePrepConfig(keep_plane=1.0, rotate=False), np.random.default_rng(0))
    centre_idx, group_idx = group_cloud(prepared.points[:, :3].astype(np.float64), grouping.num_groups,
                                        grouping.group_size)
    points = torch.as_tensor(prepared.points)[None].to(device)
    encoding = model.encode(points, torch.as_tensor(centre_idx)[None].to(device),
                            torch.as_tensor(group_idx)[None].to(device))
    grasps = model.grasps(model.point_features(points, encoding))
    best = grasps.logit[0].topk(count).indices
    rotation = rotation_from_6d(grasps.rot6d[0, best]).cpu().numpy()
    position = (points[0, best, :3] + grasps.offset[0, best]).cpu().numpy() * prepared.radius + prepared.centre
    poses = np.tile(np.eye(4), (count, 1, 1))
    poses[:, :3, :3], poses[:, :3, 3] = rotation, position
    return poses


DOWNWARD_COSINE = float(np.cos(np.radians(45)))
"""A grasp counts as downward (``*_downward_share``) when its approach axis is within 45 degrees of straight down."""
DOWNWARD_KINDS = ("predicted", "random", "topdown_centroid")
"""The floating grasps whose ``*_downward_share`` is reported."""


SWAPPED_KINDS = ("predicted_rotation_at_centroid", "topdown_at_predicted_position")
"""The floating rows that split a predicted grasp's failure into its rotation and its position (``swapped_grasps``)."""


def swapped_grasps(predicted: np.ndarray, topdown: np.ndarray) -> dict[str, np.ndarray]:
    """The predicted grasps (K, 4, 4) with their position or their rotation taken from the top-down control's
    (K, 4, 4): each predicted rotation at the control's TCP above the centroid, and each control rotation (straight
    down, a random yaw) at the predicted TCP. Lifting like the control in the first row and like the predictions in
    the second means the predictions miss by position; the other way round, by rotation."""
    at_centroid, at_predicted = predicted.copy(), topdown.copy()
    at_centroid[:, :3, 3] = topdown[:, :3, 3]
    at_predicted[:, :3, 3] = predicted[:, :3, 3]
    return dict(zip(SWAPPED_KINDS, (at_centroid, at_predicted), strict=True))


def nearest_by_position(pose: np.ndarray, library: np.ndarray) -> tuple[int, float]:
    """(index, distance in m) of the grasp of ``library`` (L, 4, 4) whose position is nearest to ``pose``'s."""
    distances = np.linalg.norm(library[:, :3, 3] - pose[:3, 3], axis=1)
    index = int(distances.argmin())
    return index, float(distances[index])


def grasp_lift_rates(model, single: CorpusArrays, grouping: GroupingSpec, config: PretrainEvalConfig,
                     device) -> tuple[dict, dict]:
    """Lift rates, on held-out single objects, of the predicted grasps, of the same refined on the cloud, of random
    antipodal library grasps, of the library grasps nearest to the predicted ones, and of top-down grasps at the
    cloud's centroid unrefined and refined (model-free controls): floating (the ``lift_trial`` default) and, as
    ``table_*``, on the table the object rests on in its sample (refined above the table; the random ones drawn
    among the library grasps clear of it, the pool the training labels come from; only on the objects with at
    least ``grasps_per_object`` such grasps, so every table row has the same objects and trials). Returns (those
    rates, ``category_lift_rates`` of the predicted and random grasps)."""
    from sugar_envs.fusion import TABLE_TOP_Z
    from sugar_envs.scenes.catalogue import load_catalogue
    from sugar_envs.scenes.cloud_grasps import (
        CloudRefineConfig,
        cloud_normals,
        refine_grasps,
        topdown_centroid_grasps,
    )
    from sugar_envs.scenes.generate import library_seed, object_mesh, pose_matrix
    from sugar_envs.scenes.grasp_check import lift_trial
    from sugar_envs.scenes.grasps import PANDA_MAX_OPENING, collision_free_in_scene, grasp_library

    catalogue = load_catalogue(single.info["options"]["catalogue"]).by_key()
    library_size = int(single.info["options"]["grasp_library_size"])
    rng = np.random.default_rng(VALIDATION_SEED)
    yaw_rng = np.random.default_rng(VALIDATION_SEED + 1)  # its own stream: the random library picks stay as they were
    table_rng = np.random.default_rng(VALIDATION_SEED + 2)  # and the floating rows stay as they were
    above_table = CloudRefineConfig(floor_z=TABLE_TOP_Z)
    lifts: dict[str, list[bool]] = defaultdict(list)
    downward: dict[str, list[bool]] = defaultdict(list)
    per_object: dict[str, list[tuple[int, int]]] = defaultdict(list)  # (lifts, trials) per object, for the interval
    categories: list[str] = []  # of each object in per_object's floating rows
    table_categories: list[str] = []  # and in its table rows
    clear: list[bool] = []
    distances, objects, table_objects = [], 0, 0
    count = config.grasps_per_object
    for i in tqdm(range(min(config.grasp_objects, len(single))), desc="grasp lift tests", unit="object"):
        sample = single.sample(i)
        described = sample["objects"][0]
        obj = catalogue[described["key"]]
        resting = pose_matrix(described["pose"])
        to_object = np.linalg.inv(resting)
        xyz = sample["points"][:, :3].astype(np.float64)
        with torch.no_grad():
            candidates = predicted_grasps(model, sample, grouping, config.grasp_candidates, device)
        library = grasp_library(obj.key, object_mesh(obj), library_size, library_seed(obj.key))
        picks = rng.choice(len(library), size=min(count, len(library)), replace=False) if len(library) else []
        topdown = topdown_centroid_grasps(xyz, yaw_rng.uniform(0, np.pi, size=count))
        on_table = library.transformed(resting)
        feasible = np.flatnonzero(collision_free_in_scene(on_table, [], table_z=TABLE_TOP_Z))
        normals = cloud_normals(xyz)
        predicted = candidates[:count]
        world = {"predicted": predicted,  # the world frame of the sample, as the model sees it
                 "refined": refine_grasps(candidates, xyz, count, normals=normals),
                 "topdown_centroid": topdown,
                 "topdown_centroid_refined": refine_grasps(topdown, xyz, count, normals=normals),
                 **swapped_grasps(predicted, topdown)}
        floating = {name: to_object @ poses for name, poses in world.items()}  # every kind in the object's frame
        floating["random"] = library.poses[picks].astype(np.float64)
        if len(library):
            nearest = [nearest_by_position(pose, library.poses.astype(np.float64)) for pose in floating["predicted"]]
            floating["nearest_library"] = library.poses[[index for index, _ in nearest]].astype(np.float64)
            distances += [distance for _, distance in nearest]
        for name, poses in floating.items():
            outcomes = [lift_trial(obj, pose, PANDA_MAX_OPENING).lifted for pose in poses]
            lifts[name] += outcomes
            if name in ("predicted", "random"):
                per_object[name].append((sum(outcomes), len(outcomes)))
            if name in DOWNWARD_KINDS:  # the approach axis (z) in the sample's world frame, whose z is up
                downward[name] += list((resting[:3, :3] @ poses[:, :3, 2].T)[2] < -DOWNWARD_COSINE)
        categories.append(described["category"])
        objects += 1
        if len(feasible) < count:  # every table row on the same objects, each with count trials
            continue
        table = {"predicted": world["predicted"],
                 "refined": refine_grasps(candidates, xyz, count, above_table, normals),
                 "random": on_table.poses[table_rng.choice(feasible, size=count, replace=False)].astype(np.float64),
                 "topdown_centroid": topdown,
                 "topdown_centroid_refined": refine_grasps(topdown, xyz, count, above_table, normals)}
        for name, poses in table.items():
            outcomes = [lift_trial(obj, pose, PANDA_MAX_OPENING, resting_pose=resting) for pose in poses]
            lifts[f"table_{name}"] += [outcome.lifted for outcome in outcomes]
            if name in ("predicted", "random"):
                per_object[f"table_{name}"].append((sum(o.lifted for o in outcomes), len(outcomes)))
            if name == "predicted":
                clear += [outcome.clear_of_table for outcome in outcomes]
        table_categories.append(described["category"])
        table_objects += 1

    def rate(outcomes: list[bool]) -> float:
        return float(np.mean(outcomes)) if outcomes else float("nan")

    names = ("predicted", "refined", "random", "nearest_library", "topdown_centroid", "topdown_centroid_refined",
             *SWAPPED_KINDS)
    table_names = [f"table_{name}" for name in ("predicted", "refined", "random", "topdown_centroid",
                                                "topdown_centroid_refined")]
    differences = {}
    bootstrap_rng = np.random.default_rng(VALIDATION_SEED + 3)
    for prefix in ("", "table_"):
        point, low, high = rate_difference_interval(per_object[f"{prefix}predicted"], per_object[f"{prefix}random"],
                                                    bootstrap_rng)
        differences.update({f"{prefix}predicted_minus_random": point, f"{prefix}predicted_minus_random_low": low,
                            f"{prefix}predicted_minus_random_high": high})
    by_category = category_lift_rates({prefix: (prefix_categories, per_object[f"{prefix}predicted"],
                                                per_object[f"{prefix}random"])
                                       for prefix, prefix_categories in (("", categories),
                                                                         ("table_", table_categories))})
    return {**{f"{name}_lift_rate": rate(lifts[name]) for name in (*names, *table_names)},
            **differences,
            **{f"{name}_downward_share": rate(downward[name]) for name in DOWNWARD_KINDS},
            "table_predicted_clear_rate": rate(clear),
            "nearest_library_distance_cm": float(np.median(distances) * 100) if distances else float("nan"),
            "objects": objects, "predicted_trials": len(lifts["predicted"]), "random_trials": len(lifts["random"]),
            "table_objects": table_objects, "table_trials": len(lifts["table_predicted"])}, by_category


def category_lift_rates(rows: dict[str, tuple[list[str], list[tuple[int, int]], list[tuple[int, int]]]]) -> dict:
    """Category -> its objects and the lift rates of its predicted and random grasps, per row prefix ("" floating,
    "table_"), from ``rows`` prefix -> (category of each object, (lifts, trials) of its predicted grasps, of its
    random ones); categories with the most objects first. Says where the predictions lose to random grasps."""
    report: dict[str, dict] = {}
    for prefix, (categories, predicted, random) in rows.items():
        if not len(categories) == len(predicted) == len(random):
            raise ValueError(f"{prefix or 'floating'} rows: {len(categories)} categories for {len(predicted)} and "
                             f"{len(random)} objects")
        for category in sorted(set(categories)):
            chosen = [i for i, c in enumerate(categories) if c == category]
            row = report.setdefault(category, {})
            row[f"{prefix}objects"] = len(chosen)
            for name, outcomes in (("predicted", predicted), ("random", random)):
                lifted, trials = (sum(outcomes[i][k] for i in chosen) for k in (0, 1))
                row[f"{prefix}{name}_lift_rate"] = lifted / trials if trials else float("nan")
    return dict(sorted(report.items(), key=lambda item: (-item[1].get("objects", 0), item[0])))


def format_grasp_categories(report: dict) -> str:
    """Per category (held-out ones marked), the floating lift rates of predicted and random grasps:
    ``grasps (teddy bear, held-out category) 52 objects: predicted 0.562, random 0.923``."""
    heldout = set(report.get("meta", {}).get("heldout_categories", []))
    lines = []
    for category, row in report.get("grasp_categories", {}).items():  # every category has floating rows
        mark = ", held-out category" if category in heldout else ""
        lines.append(f"grasps ({category}{mark}) {row['objects']} objects: predicted {row['predicted_lift_rate']:.3f}, "
                     f"random {row['random_lift_rate']:.3f}")
    return "\n".join(lines)


def rate_difference_interval(first: list[tuple[int, int]], second: list[tuple[int, int]], rng: np.random.Generator,
                             resamples: int = 2000) -> tuple[float, float, float]:
    """(pooled lift rate of ``first`` - that of ``second``, 2.5%, 97.5%): ``first[i]`` and ``second[i]`` are the
    (lifts, trials) of one object, and the bootstrap resamples objects, since the grasps tried on one object are not
    independent trials. Only the objects with trials on both sides count (a cone has no library grasps to draw
    random ones from: its predicted grasps would count on one side only). NaNs where no object has both."""
    a, b = np.asarray(first, float).reshape(-1, 2), np.asarray(second, float).reshape(-1, 2)
    if len(a) != len(b):
        raise ValueError(f"{len(a)} and {len(b)} objects: the two rates must be on the same objects")
    both = (a[:, 1] > 0) & (b[:, 1] > 0)
    a, b = a[both], b[both]
    if not len(a):
        return float("nan"), float("nan"), float("nan")
    point = a[:, 0].sum() / a[:, 1].sum() - b[:, 0].sum() / b[:, 1].sum()
    picks = rng.integers(0, len(a), size=(resamples, len(a)))
    with np.errstate(invalid="ignore", divide="ignore"):  # a resample without trials is dropped
        draws = a[picks, 0].sum(1) / a[picks, 1].sum(1) - b[picks, 0].sum(1) / b[picks, 1].sum(1)
    low, high = np.nanpercentile(draws, [2.5, 97.5])
    return float(point), float(low), float(high)


def format_report(report: dict) -> str:
    tasks = [task for task in ("recognition", "grounding", "instances", "grasps", "places") if task in report]
    width = max([len("metric"), *(len(name) for task in tasks for name in report[task])])
    lines = [f"{'task':<12} {'metric':<{width}} {'value':>8}"]
    for task in tasks:
        for name, value in report[task].items():
            text = f"{value:8.3f}" if isinstance(value, float) else f"{value:>8}"
            lines.append(f"{task:<12} {name:<{width}} {text}")
    return "\n".join(lines)
