"""SUGAR's pre-training loss on a batch of one kind: the sum of its tasks' weighted losses.

Every task's loss is back-propagated on multi-object batches, as the paper writes it (SUGAR's released code
overwrites the scene batches' masked-point and cross-modal losses; we do not). Scalars of tasks a batch does not
train are absent (the trainer averages each metric over the steps that have it).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import torch

from sugar_policy.pretrain.losses import (
    chamfer_with_colour,
    cml_loss,
    grasp_loss,
    grounding_loss,
    instance_losses,
    match_instances,
    object_choice_loss,
    place_loss,
)
from sugar_policy.strict import reject_unknown_keys

TASK_NAMES = ("mpm", "cml", "ins", "reg", "gps", "pla")
STAGE1_TASKS = ("mpm", "cml")
"""The tasks a batch of single objects can train: what stage 1 may train."""


@dataclass(frozen=True)
class PretrainLossConfig:
    """Weights and settings of the five losses."""

    mask_ratio: float = 0.6
    """Share of groups hidden in masked point modelling (SUGAR: 0.6)."""
    colour_weight: float = 0.05
    """Weight of the colour error next to the xyz Chamfer distance (SUGAR: 0.05)."""
    mpm: float = 1.0
    """Weight of masked point modelling."""
    cml: float = 1.0
    """Weight of cross-modal learning."""
    ins: float = 1.0
    """Weight of instance segmentation (mask BCE + Dice + objectness + feature)."""
    reg: float = 1.0
    """Weight of referring-expression grounding (BCE + Dice, plus ``reg_choice`` times the choice loss)."""
    reg_choice: float = 0.0
    """Weight, inside grounding's loss, of the cross-entropy of the referred object among the scene's objects, each
    scored by its points' mean logit (not in SUGAR; 0: off)."""
    gps: float = 1.0
    """Weight of grasp pose synthesis (BCE + pose)."""
    pla: float = 1.0
    """Weight of place grounding (distance in normalised units), where the run grounds places
    (``PretrainConfig.places_per_scene`` > 0)."""
    symmetric_grasps: bool = True
    """Score a grasp's pose against the better of it and its half turn about the approach axis (False: plain L2)."""
    grasp_neighbours: int = 1
    """Score each point's grasp pose against the nearest of the grasps of itself and its ``grasp_neighbours`` - 1
    nearest points with a grasp on the same object (1: its own grasp only, as SUGAR; not in SUGAR above 1)."""
    grasp_position_weight: float = 1.0
    """Weight of the grasp position's squared error (normalised units) beside the rotation's in the pose loss (1:
    SUGAR's plain L2 over the 12 entries of [R | t], where 1 cm in a cloud of radius 0.5 m costs as much as about 1
    degree; W: about sqrt(W) degrees; not in SUGAR above 1)."""

    def __post_init__(self) -> None:
        if not 0 < self.mask_ratio < 1:
            raise ValueError(f"mask_ratio must be in (0, 1), got {self.mask_ratio}")
        if isinstance(self.grasp_neighbours, bool) or not isinstance(self.grasp_neighbours, int) \
                or self.grasp_neighbours < 1:
            raise ValueError(f"grasp_neighbours must be an int >= 1, got {self.grasp_neighbours!r}")
        for name in ("colour_weight", "reg_choice", "grasp_position_weight", *TASK_NAMES):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, (int, float)) or value < 0:
                raise ValueError(f"{name} must be a number >= 0, got {value!r}")

    @property
    def trained_tasks(self) -> frozenset[str]:
        """The tasks of weight > 0: those a run computes (a single-task run, such as the scratch rows of
        pretrain-eval, computes one)."""
        return frozenset(name for name in TASK_NAMES if getattr(self, name) > 0)

    def to_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def from_dict(cls, values: dict) -> PretrainLossConfig:
        reject_unknown_keys(cls, values, "pre-training loss config")
        return cls(**values)


class PretrainObjective:
    """``objective(model, batch, step) -> (total, scalars)`` for the shared Trainer: the first ``stage1_steps``
    steps train only ``stage1_tasks`` (default: every task of weight > 0), the later ones every task of weight
    > 0."""

    metric_names = ("total", "mpm", "mpm_xyz", "mpm_colour", "cml", "cml_text", "cml_image", "ins", "ins_mask_bce",
                    "ins_mask_dice", "ins_objectness", "ins_feature", "reg", "reg_bce", "reg_dice", "reg_choice",
                    "gps", "gps_bce", "gps_pose", "pla")

    def __init__(self, config: PretrainLossConfig, stage1_steps: int = 0, stage1_tasks: frozenset[str] | None = None):
        self.config = config
        self.tasks = config.trained_tasks
        if not self.tasks:
            raise ValueError("every task has weight 0: nothing to train")
        self.stage1_steps = stage1_steps
        self.stage1_tasks = self.tasks if stage1_tasks is None else frozenset(stage1_tasks)
        if stage1_steps and not (self.stage1_tasks and self.stage1_tasks <= self.tasks):
            raise ValueError(f"stage 1's tasks {sorted(self.stage1_tasks)} must be a non-empty subset of the tasks "
                             f"of weight > 0 {sorted(self.tasks)}")

    def __call__(self, model: torch.nn.Module, batch, step: int) -> tuple[torch.Tensor, dict[str, float]]:
        c = self.config
        tasks = self.stage1_tasks if step < self.stage1_steps else self.tasks
        out = model(batch, mask_ratio=c.mask_ratio, tasks=tasks)
        losses, scalars = {}, {}
        if "mpm" in out:
            losses["mpm"], parts = chamfer_with_colour(out["mpm"].pred, out["mpm"].target, c.colour_weight)
            scalars.update(mpm_xyz=float(parts["xyz"].detach()), mpm_colour=float(parts["colour"].detach()))
        if "cml" in out:
            image, text = out["cml"]
            losses["cml"] = cml_loss(text, batch.teacher)
            scalars["cml_text"] = float(losses["cml"].detach())
            if image is not None:
                if batch.image_teacher is None:
                    raise ValueError("the model has an image head but the batch holds no image-teacher features")
                image_loss = cml_loss(image, batch.image_teacher)
                scalars["cml_image"] = float(image_loss.detach())
                losses["cml"] = losses["cml"] + image_loss
        if "ins" in out:
            ins = out["ins"]
            matches = match_instances(ins.mask_logits, ins.objectness_logits, ins.features, batch.instance_masks,
                                      batch.instance_features)
            parts = instance_losses(ins.mask_logits, ins.objectness_logits, ins.features, batch.instance_masks,
                                    batch.instance_features, matches)
            losses["ins"] = sum(parts.values())
            scalars.update({f"ins_{k}": float(v.detach()) for k, v in parts.items()})
        if "reg" in out:
            parts = grounding_loss(out["reg"], batch.expression_target, batch.expression_valid)
            losses["reg"] = parts["bce"] + parts["dice"]
            scalars.update(reg_bce=float(parts["bce"].detach()), reg_dice=float(parts["dice"].detach()))
            if c.reg_choice > 0:
                choice = object_choice_loss(out["reg"], batch.expression_target, batch.expression_valid,
                                            batch.instance_masks)
                losses["reg"] = losses["reg"] + c.reg_choice * choice
                scalars["reg_choice"] = float(choice.detach())
        if "pla" in out:
            losses["pla"] = place_loss(out["pla"], batch.place_target, batch.place_valid)
        if "gps" in out:
            gps = out["gps"]
            parts = grasp_loss(gps.logit, gps.offset, gps.rot6d, batch.points[..., :3], batch.grasp_valid,
                               batch.grasp_pose, symmetric=c.symmetric_grasps, neighbours=batch.grasp_neighbours,
                               position_weight=c.grasp_position_weight)
            losses["gps"] = parts["bce"] + parts["pose"]
            scalars.update(gps_bce=float(parts["bce"].detach()), gps_pose=float(parts["pose"].detach()))
        if not losses:
            raise ValueError(f"a {batch.kind} batch trains none of the tasks of weight > 0 ({sorted(self.tasks)}): "
                             f"give {batch.kind} batches no share in --mix")
        total = sum(getattr(c, name) * loss for name, loss in losses.items())
        scalars.update({name: float(loss.detach()) for name, loss in losses.items()}, total=float(total.detach()))
        return total, scalars
