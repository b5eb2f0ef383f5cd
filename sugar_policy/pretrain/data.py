"""Pre-training batches from a scene corpus: samples held in memory, prepared, grouped and collated by task.

A pre-training corpus folder (``scripts/make_corpus.sh``) holds sub-corpora made by ``sugar-bc scenes``:
``single`` and ``multi`` for training, ``val-single`` / ``val-multi`` for the validation metric and
``heldout-*`` for ``sugar-bc pretrain-eval``. ``CorpusArrays`` loads one of them into memory in its packed form
(about 70 kB a sample), so a step reads no file.

Each batch is of one *kind* (``KINDS``), which decides its tasks (``TASKS_OF``):

- ``single``: single objects; masked point modelling + cross-modal learning (teacher: a description);
- ``multi``: multi-object scenes; masked points, cross-modal (teacher: the caption), instances, grounding, and
  place grounding where the run asks for it (``places_per_scene`` of each of ``place_kinds``: phrases that name a
  point beside an object);
- ``grasp``: multi-object scenes with their grasp labels; grasp pose synthesis.

``KindBatchSampler`` lays the kinds out over the steps: stage 1 (the first ``stage1_steps``) single objects only,
then a repeating cycle with the ``mix`` proportions (2 : 1 : 1 in SUGAR). The kind of a step depends only on its
position, and the samples on (seed, epoch, kind), so a run is repeatable.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, fields, replace
from pathlib import Path

import numpy as np
import torch
from torch.utils.data import Dataset, Sampler

from sugar_envs.scenes.expressions import MIN_VISIBLE_POINTS, Place, objects_of, place_expressions
from sugar_envs.scenes.shards import SHARD_DIR, CorpusError, _open_shard, read_corpus_info, shard_path
from sugar_policy.model.grouping import group_cloud
from sugar_policy.pretrain.batch import PreparedSample, SamplePrepConfig, grasp_neighbour_index, prepare_sample
from sugar_policy.pretrain.recolour import recolour_sample, rendered_colours
from sugar_policy.pretrain.text_bank import TextBank

KINDS = ("single", "multi", "grasp")
TASKS_OF = {"single": ("mpm", "cml"), "multi": ("mpm", "cml", "ins", "reg", "pla"), "grasp": ("gps",)}
SOURCE_OF = {"single": "single", "multi": "multi", "grasp": "multi"}
"""Which sub-corpus each kind of batch draws from."""


class CorpusArrays:
    """Every sample of one corpus in memory: the shards' arrays concatenated, metadata parsed. With
    ``grasp_min_width`` > 0 (m), points whose grasp label is narrower (the distance between its two contacts) carry
    no grasp label."""

    def __init__(self, root: str | Path, grasp_min_width: float = 0.0):
        if not grasp_min_width >= 0:
            raise ValueError(f"grasp_min_width must be >= 0 (m), got {grasp_min_width!r}")
        self.root = Path(root)
        info = read_corpus_info(self.root)
        self.info = info
        self.image_features: np.ndarray | None = None
        """(S, F) image-teacher features (``pretrain --image-teacher``), or None."""
        count, shard_size = int(info["count"]), int(info["shard_size"])
        points, instances, grasp_index, poses, self.meta = [], [], [], [], []
        table_rows = 0
        for shard in range(-(-count // shard_size)):
            path = shard_path(self.root, shard)
            if not path.exists():
                raise CorpusError(f"{path}: missing shard (the corpus is unfinished: re-run `sugar-bc scenes` with "
                                  f"the same options to complete it)")
            with _open_shard(path) as file:
                points.append(file["points"][()])
                instances.append(file["instance_id"][()])
                index = file["grasp_index"][()]
                if grasp_min_width > 0:
                    narrow = file["grasp_widths"][()] < grasp_min_width
                    index = np.where((index >= 0) & ~narrow[np.maximum(index, 0)], index, -1)
                grasp_index.append(np.where(index >= 0, index + table_rows, -1).astype(np.int32))
                table = file["grasp_poses"][()]
                poses.append(table)
                table_rows += len(table)
                for text in file["metadata"][()]:
                    meta = json.loads(text.decode() if isinstance(text, bytes) else text)
                    self.meta.append({"objects": meta["objects"], "expressions": meta["expressions"],
                                      "caption": meta["caption"], "kind": meta["kind"], "index": meta["index"]})
        self.points = np.concatenate(points)  # (S, N, 6) float16
        self.instance_id = np.concatenate(instances)  # (S, N) uint8
        self.grasp_index = np.concatenate(grasp_index)  # (S, N) int32, -1 = none
        self.grasp_poses = np.concatenate(poses) if poses else np.zeros((0, 4, 4), np.float32)
        if len(self.points) != count or len(self.meta) != count:
            raise CorpusError(f"{self.root}: {len(self.points)} samples in the shards, corpus.json says {count}")

    def __len__(self) -> int:
        return len(self.meta)

    def sample(self, i: int) -> dict:
        """Sample ``i`` as ``prepare_sample`` reads it (points float32, dense grasp poses) plus its metadata."""
        index = self.grasp_index[i]
        valid = index >= 0
        pose = np.tile(np.eye(4, dtype=np.float32), (len(index), 1, 1))
        pose[valid] = self.grasp_poses[index[valid]]
        return {"points": self.points[i].astype(np.float32), "instance_id": self.instance_id[i].astype(np.int64),
                "grasps": {"valid": valid, "pose": pose}, **self.meta[i]}

    def places(self, i: int, kinds: tuple[str, ...] = ("side",)) -> list[Place]:
        """Sample ``i``'s place phrases of ``kinds`` (``place_expressions`` of its objects as the metadata records
        them)."""
        return place_expressions(objects_of(self.meta[i]["objects"]), kinds)

    def strings(self, place_kinds: tuple[str, ...] = ()) -> tuple[set[str], set[str]]:
        """(teacher strings: descriptions and captions, expressions, with the place phrases of ``place_kinds``) of
        every sample."""
        sentences, expressions = set(), set()
        for i, meta in enumerate(self.meta):
            sentences.add(meta["caption"])
            for obj in meta["objects"]:
                sentences.update(obj["descriptions"])
                sentences.add(obj["description"])
            expressions.update(text for text, _ in meta["expressions"])
            if place_kinds and meta["kind"] == "multi":
                expressions.update(place.text for place in self.places(i, place_kinds))
        return sentences, expressions


def sub_corpus(data: str | Path, name: str) -> Path:
    path = Path(data) / name
    if not (path / SHARD_DIR).is_dir():
        raise CorpusError(f"{data} has no sub-corpus {name!r} (expected {path}/corpus.json and {path}/{SHARD_DIR}; "
                          f"make the corpus with scripts/make_corpus.sh or `sugar-bc scenes --out {path}`)")
    return path


@dataclass(frozen=True)
class GroupingSpec:
    """The model's FPS/kNN grouping, computed in the data loader."""

    num_points: int
    num_groups: int
    group_size: int


class PretrainDataset(Dataset):
    """Global index ``k`` over the kinds: [single samples | multi samples | multi samples as grasp batches].

    Item ``k`` is one prepared sample (a dict of numpy arrays and strings); its random draws (plane kept or not,
    rotation, the description, the expressions and the places, and with ``recolour`` > 0 a single object's paint,
    ``sugar_policy.pretrain.recolour``) come from (seed, epoch, k), so an epoch is repeatable."""

    def __init__(self, corpora: dict[str, CorpusArrays], bank: TextBank, grouping: GroupingSpec,
                 prep: SamplePrepConfig, seed: int, min_instance_points: int = 32, deterministic: bool = False,
                 expressions_per_scene: int = 1, places_per_scene: int = 0, place_kinds: tuple[str, ...] = ("side",),
                 grasp_neighbours: int = 1, recolour: float = 0.0):
        self.corpora, self.bank, self.grouping, self.prep = corpora, bank, grouping, prep
        self.recolour = recolour
        single = corpora.get("single")
        self.rendered = (rendered_colours(single.points, single.instance_id, single.meta)
                         if recolour > 0 and single is not None else None)
        self.grasp_neighbours = grasp_neighbours
        self.expressions_per_scene, self.places_per_scene = expressions_per_scene, places_per_scene
        self.place_kinds = place_kinds
        self.seed, self.min_instance_points, self.deterministic = seed, min_instance_points, deterministic
        self.epoch = 0
        self.offsets, start = {}, 0
        for kind in KINDS:
            source = corpora.get(SOURCE_OF[kind])
            size = len(source) if source is not None else 0
            self.offsets[kind] = (start, size)
            start += size
        self.total = start
        for arrays in corpora.values():
            if arrays.points.shape[1] != grouping.num_points:
                raise CorpusError(f"{arrays.root}: samples of {arrays.points.shape[1]} points, the model takes "
                                  f"{grouping.num_points}")

    def __len__(self) -> int:
        return self.total

    def set_epoch(self, epoch: int) -> None:
        self.epoch = epoch

    def kind_of(self, k: int) -> tuple[str, int]:
        for kind in KINDS:
            start, size = self.offsets[kind]
            if start <= k < start + size:
                return kind, k - start
        raise IndexError(f"index {k} outside 0..{self.total - 1}")

    def __getitem__(self, k: int) -> dict:
        kind, i = self.kind_of(k)
        raw = self.corpora[SOURCE_OF[kind]].sample(i)
        epoch = 0 if self.deterministic else self.epoch
        rng = np.random.default_rng([self.seed, epoch, k])
        descriptions = raw["objects"][0]["descriptions"] if kind == "single" else []
        if kind == "single" and self.rendered is not None:
            # a stream of its own: the other draws stay those of a run without recolouring
            paint_rng = np.random.default_rng([self.seed, epoch, k, 1])
            if paint_rng.random() < self.recolour:
                raw, descriptions = recolour_sample(raw, self.rendered, paint_rng)
        prepared = prepare_sample(raw, self.prep, rng)
        centre_idx, group_idx = group_cloud(prepared.points[:, :3].astype(np.float64), self.grouping.num_groups,
                                            self.grouping.group_size)
        item = {"kind": kind, "points": prepared.points, "centre_idx": centre_idx, "group_idx": group_idx,
                "radius": prepared.radius}
        if kind == "grasp":
            item.update(grasp_valid=prepared.grasp_valid, grasp_pose=prepared.grasp_pose)
            if self.grasp_neighbours > 1:
                item["grasp_neighbours"] = grasp_neighbour_index(prepared.points[:, :3], prepared.instance_id,
                                                                 prepared.grasp_valid, self.grasp_neighbours)
            return item
        image_features = self.corpora[SOURCE_OF[kind]].image_features
        if image_features is not None:
            item["image_teacher"] = image_features[i]
        if kind == "single":
            item["teacher"] = self.bank.sentence(descriptions[int(rng.integers(len(descriptions)))])
            return item
        item["teacher"] = self.bank.sentence(raw["caption"])
        item.update(self._instances(raw, prepared.instance_id, prepared.plane_kept))
        item.update(self._expression(raw, prepared.instance_id, rng))
        if self.places_per_scene:
            item.update(self._places(self.corpora["multi"].places(i, self.place_kinds), prepared, rng))
        return item

    def _instances(self, raw: dict, instance_id: np.ndarray, plane_kept: bool) -> dict:
        """Masks (K, N) of the instances with >= min points (the plane where kept, with a zero feature)."""
        counts = np.bincount(instance_id, minlength=256)
        features = {obj["instance_id"]: self.bank.sentence(obj["description"]) for obj in raw["objects"]}
        ids = [i for i in np.flatnonzero(counts >= self.min_instance_points).tolist()
               if (i == 0 and plane_kept) or i in features]
        zero = torch.zeros(self.bank.feature_dim)
        return {"instance_masks": instance_id[None, :] == np.asarray(ids, np.int64)[:, None],
                "instance_features": torch.stack([features.get(i, zero) for i in ids]) if ids
                else torch.zeros(0, self.bank.feature_dim)}

    def _expression(self, raw: dict, instance_id: np.ndarray, rng: np.random.Generator) -> dict:
        """``expressions_per_scene`` distinct referring expressions whose targets are in the cloud (fewer where the
        scene has fewer; grounding skips the empty slots)."""
        present = set(np.unique(instance_id).tolist())
        choices = [(text, target) for text, target in raw["expressions"] if target in present]
        count = min(self.expressions_per_scene, len(choices))
        picked = [choices[int(i)] for i in rng.choice(len(choices), size=count, replace=False)] if count else []
        return {"expressions": [text for text, _ in picked],
                "expression_tokens": [self.bank.expression(text) for text, _ in picked],
                "expression_targets": [instance_id == target for _, target in picked]}

    def _places(self, places: list[Place], prepared: PreparedSample, rng: np.random.Generator) -> dict:
        """``places_per_scene`` distinct place phrases of each kind whose objects all have >=
        ``MIN_VISIBLE_POINTS`` in the cloud, with their points in the network's frame (fewer where the scene has
        fewer)."""
        counts = np.bincount(prepared.instance_id, minlength=256)
        picked = []
        for kind in self.place_kinds:
            choices = [p for p in places if p.kind == kind and min(counts[i] for i in p.objects) >= MIN_VISIBLE_POINTS]
            count = min(self.places_per_scene, len(choices))
            if count:
                picked += [choices[int(i)] for i in rng.choice(len(choices), size=count, replace=False)]
        return {"places": [p.text for p in picked], "place_kinds": [p.kind for p in picked],
                "place_tokens": [self.bank.expression(p.text) for p in picked],
                "place_targets": [((prepared.rotation @ np.asarray(p.point)) - prepared.centre) / prepared.radius
                                  for p in picked]}


class KindBatchSampler(Sampler[list[int]]):
    """Batches of one kind each: step s of the run is ``single`` while s < ``stage1_steps``, then follows the
    ``mix`` cycle (single, multi, grasp, single for 2 : 1 : 1). An epoch is ``steps_per_epoch`` batches;
    within a kind, samples follow a permutation seeded by (seed, epoch, kind). Rank r of W takes every W-th
    sample of a batch of ``batch_size * W``, so all ranks train the same kind at every step."""

    def __init__(self, dataset: PretrainDataset, batch_size: int, seed: int, stage1_steps: int,
                 mix: tuple[int, int, int], steps_per_epoch: int, rank: int = 0, world: int = 1):
        self.dataset, self.batch_size, self.seed = dataset, batch_size, seed
        self.stage1_steps, self.steps_per_epoch, self.rank, self.world = stage1_steps, steps_per_epoch, rank, world
        self.cycle = interleave(mix)
        for kind in set(self.cycle) | ({"single"} if stage1_steps else set()):
            if dataset.offsets[kind][1] == 0:
                raise CorpusError(f"the curriculum needs {kind} batches but the corpus has no "
                                  f"{SOURCE_OF[kind]} samples")
        self.epoch, self.start = 0, 0

    def set_epoch(self, epoch: int) -> None:
        self.epoch = epoch

    def set_start(self, position: int) -> None:
        """The next epoch's pass begins at batch ``position`` (a resumed run continues mid-epoch); once."""
        self.start = position

    def __len__(self) -> int:
        return self.steps_per_epoch

    def kind_at(self, step: int) -> str:
        return "single" if step < self.stage1_steps else self.cycle[(step - self.stage1_steps) % len(self.cycle)]

    def __iter__(self):
        cursors, orders = {}, {}
        per_step = self.batch_size * self.world
        for position in range(self.steps_per_epoch):
            kind = self.kind_at(self.epoch * self.steps_per_epoch + position)
            start, size = self.dataset.offsets[kind]
            if kind not in orders:
                generator = torch.Generator().manual_seed(hash_seed(self.seed, self.epoch, KINDS.index(kind)))
                orders[kind], cursors[kind] = torch.randperm(size, generator=generator), 0
            picked = [(cursors[kind] + j) % size for j in range(per_step)]
            cursors[kind] += per_step
            if position >= self.start:
                yield [start + int(orders[kind][p]) for p in picked[self.rank::self.world]]
        self.start = 0


def hash_seed(*values: int) -> int:
    return int(np.random.SeedSequence(list(values)).generate_state(1, np.uint64)[0] % (2**63))


def interleave(mix: tuple[int, int, int]) -> tuple[str, ...]:
    """The kinds in proportion ``mix`` (single, multi, grasp), spread out by a smooth weighted round robin:
    (2, 1, 1) -> single, multi, grasp, single."""
    counts = dict(zip(KINDS, mix, strict=True))
    total = sum(counts.values())
    if total == 0 or min(mix) < 0:
        raise ValueError(f"mix must be three counts >= 0 with a positive sum, got {mix}")
    cycle, credit = [], dict.fromkeys(KINDS, 0.0)
    for _ in range(total):  # largest remaining share first (a smooth weighted round robin)
        for kind in KINDS:
            credit[kind] += counts[kind]
        kind = max(KINDS, key=lambda k: credit[k])
        credit[kind] -= total
        cycle.append(kind)
    return tuple(cycle)


@dataclass
class PretrainBatch:
    """A batch of one kind; fields of the other kinds' tasks are None."""

    kind: str
    points: torch.Tensor
    """(B, N, 6) normalised xyz, rgb in [-1, 1]."""
    centre_idx: torch.Tensor
    """(B, G) FPS centres."""
    group_idx: torch.Tensor
    """(B, G, S) kNN members."""
    teacher: torch.Tensor | None = None
    """(B, F) text-teacher feature of each cloud (description or caption)."""
    image_teacher: torch.Tensor | None = None
    """(B, F_img) image-teacher feature of each cloud (its views' CLIP embedding), where one is configured."""
    instance_masks: list[torch.Tensor] | None = None
    """Per sample (K_b, N) bool masks of the target instances."""
    instance_features: list[torch.Tensor] | None = None
    """Per sample (K_b, F) their teacher features (zero for the plane)."""
    expression_tokens: torch.Tensor | None = None
    """(B, E, L, Dt) token states of E expressions per cloud (zeros in empty slots)."""
    expression_padding: torch.Tensor | None = None
    """(B, E, L) True = padding."""
    expression_target: torch.Tensor | None = None
    """(B, E, N) bool: the points of each referred object."""
    expression_valid: torch.Tensor | None = None
    """(B, E) bool: the slot holds an expression."""
    place_tokens: torch.Tensor | None = None
    """(B, P, L, Dt) token states of P place phrases per cloud (zeros in empty slots); None: no place task."""
    place_padding: torch.Tensor | None = None
    """(B, P, L) True = padding."""
    place_target: torch.Tensor | None = None
    """(B, P, 3) each phrase's point in the normalised frame."""
    place_valid: torch.Tensor | None = None
    """(B, P) bool: the slot holds a phrase."""
    radius: torch.Tensor | None = None
    """(B,) normalisation radius of each cloud (m): distances in metres for the place metric."""
    grasp_valid: torch.Tensor | None = None
    """(B, N) bool: the point has a grasp."""
    grasp_pose: torch.Tensor | None = None
    """(B, N, 4, 4) its grasp in the normalised frame."""
    grasp_neighbours: torch.Tensor | None = None
    """(B, N, K) long: the points whose grasps each point's prediction may match (``grasp_neighbour_index``);
    None: only its own."""

    def __len__(self) -> int:
        return self.points.shape[0]

    def to(self, device: torch.device | str) -> PretrainBatch:
        moved = {}
        for f in fields(self):
            value = getattr(self, f.name)
            if isinstance(value, torch.Tensor):
                moved[f.name] = value.to(device)
            elif isinstance(value, list):
                moved[f.name] = [v.to(device) for v in value]
        return replace(self, **moved)

    @classmethod
    def collate(cls, items: list[dict]) -> PretrainBatch:
        if not items:
            raise ValueError("cannot collate an empty batch")
        kinds = {item["kind"] for item in items}
        if len(kinds) != 1:
            raise ValueError(f"a pre-training batch must be of one kind, got {sorted(kinds)}")
        kind = kinds.pop()

        def stack(key: str, dtype=None) -> torch.Tensor:
            return torch.stack([torch.as_tensor(np.asarray(item[key]) if not isinstance(item[key], torch.Tensor)
                                                else item[key]) for item in items]).to(dtype)

        batch = cls(kind=kind, points=stack("points", torch.float32), centre_idx=stack("centre_idx", torch.long),
                    group_idx=stack("group_idx", torch.long))
        if kind == "grasp":
            batch.grasp_valid, batch.grasp_pose = stack("grasp_valid", torch.bool), stack("grasp_pose", torch.float32)
            if "grasp_neighbours" in items[0]:
                batch.grasp_neighbours = stack("grasp_neighbours", torch.long)
            return batch
        batch.teacher = stack("teacher", torch.float32)
        if "image_teacher" in items[0]:
            batch.image_teacher = stack("image_teacher", torch.float32)
        if kind == "multi":
            batch.instance_masks = [torch.as_tensor(item["instance_masks"]) for item in items]
            batch.instance_features = [item["instance_features"] for item in items]
            targets = [[torch.as_tensor(t) for t in item["expression_targets"]] for item in items]
            (batch.expression_tokens, batch.expression_padding, batch.expression_target,
             batch.expression_valid) = pad_phrases([item["expression_tokens"] for item in items], targets,
                                                   torch.zeros(batch.points.shape[1], dtype=torch.bool))
            if "place_tokens" in items[0]:
                targets = [[torch.as_tensor(t, dtype=torch.float32) for t in item["place_targets"]] for item in items]
                batch.place_tokens, batch.place_padding, batch.place_target, batch.place_valid = pad_phrases(
                    [item["place_tokens"] for item in items], targets, torch.zeros(3))
                batch.radius = torch.tensor([item["radius"] for item in items], dtype=torch.float32)
        return batch


def pad_phrases(tokens: list[list[torch.Tensor]], targets: list[list[torch.Tensor]], empty: torch.Tensor
                ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    """Per cloud a list of phrases' token states (L_i, Dt) and targets -> (B, E, L, Dt) tokens, (B, E, L) padding
    (True = pad), (B, E, *target) targets (``empty`` in empty slots) and (B, E) valid slots."""
    b = len(tokens)
    slots = max(1, max(len(row) for row in tokens))
    states = [state for row in tokens for state in row]
    dim = states[0].shape[-1] if states else 1
    length = max((len(state) for state in states), default=1)
    out = torch.zeros(b, slots, length, dim)
    padding = torch.ones(b, slots, length, dtype=torch.bool)
    padding[:, :, 0] = False  # one unpadded (zero) token keeps an empty slot's attention defined
    target = empty.expand(b, slots, *empty.shape).clone()
    valid = torch.zeros(b, slots, dtype=torch.bool)
    for i, (row, goals) in enumerate(zip(tokens, targets, strict=True)):
        for e, (state, goal) in enumerate(zip(row, goals, strict=True)):
            out[i, e, : len(state)] = state
            padding[i, e, : len(state)] = False
            target[i, e] = goal
            valid[i, e] = True
    return out, padding, target, valid
