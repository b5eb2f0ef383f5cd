"""``PolicyBatch``: the one typed input of ``SugarPolicy.forward``, built by the processor or the data loader."""

from __future__ import annotations

from dataclasses import dataclass, fields, replace

import torch

SAMPLE_TENSORS = ("points", "centre", "radius", "prev_action", "step", "centre_idx", "group_idx", "target",
                  "task_index")
"""Tensor keys of one sample dict (``processor.prepare_cloud`` and the datasets make them); the batch stacks them."""


@dataclass
class PolicyBatch:
    """B observations of keystep envs in model form (world-frame poses, normalised clouds)."""

    points: torch.Tensor
    """(B, N, 6) cloud: (xyz - centre) / radius, then rgb * 2 - 1."""
    centre: torch.Tensor
    """(B, 3) mean of each raw cloud (world, m)."""
    radius: torch.Tensor
    """(B,) largest distance of a raw point to its centre (m)."""
    prev_action: torch.Tensor
    """(B, 8) gripper state: tool position (world, m), quaternion w x y z, openness."""
    step: torch.Tensor
    """(B,) int64 keystep index."""
    instruction: list[str]
    """B instructions."""
    centre_idx: torch.Tensor | None = None
    """(B, G) farthest-point centres of ``points`` (None: the model computes them)."""
    group_idx: torch.Tensor | None = None
    """(B, G, S) kNN members of each centre (None: the model computes them)."""
    target: torch.Tensor | None = None
    """(B, 8) the next keystep, for training and teacher-forced evaluation."""
    task: list[str] | None = None
    """B task ids, where known."""
    task_index: torch.Tensor | None = None
    """(B,) int64 index of each task in the dataset's task list, where known."""
    text: torch.Tensor | None = None
    """(B, L, Dt) text-encoder token states of ``instruction`` (None: the policy encodes the instructions)."""
    text_padding: torch.Tensor | None = None
    """(B, L) True where ``text`` is padding."""

    def __post_init__(self) -> None:
        b = self.points.shape[0]
        if self.points.ndim != 3 or self.points.shape[2] != 6:
            raise ValueError(f"points must be (B, N, 6), got {tuple(self.points.shape)}")
        expected = {"centre": (b, 3), "radius": (b,), "prev_action": (b, 8), "step": (b,)}
        for name, shape in expected.items():
            if tuple(getattr(self, name).shape) != shape:
                raise ValueError(f"{name} must have shape {shape}, got {tuple(getattr(self, name).shape)}")
        if len(self.instruction) != b:
            raise ValueError(f"{len(self.instruction)} instructions for a batch of {b}")
        if (self.centre_idx is None) != (self.group_idx is None):
            raise ValueError("give both centre_idx and group_idx, or neither")
        if (self.text is None) != (self.text_padding is None):
            raise ValueError("give both text and text_padding, or neither")

    def __len__(self) -> int:
        return self.points.shape[0]

    def to(self, device: torch.device | str) -> PolicyBatch:
        moved = {f.name: getattr(self, f.name).to(device) for f in fields(self)
                 if isinstance(getattr(self, f.name), torch.Tensor)}
        return replace(self, **moved)

    @classmethod
    def collate(cls, samples: list[dict]) -> PolicyBatch:
        """Stack sample dicts (tensor keys of ``SAMPLE_TENSORS``, ``instruction``, optional ``task``)."""
        if not samples:
            raise ValueError("cannot collate an empty batch")
        stacked = {key: torch.stack([s[key] for s in samples]) for key in SAMPLE_TENSORS if key in samples[0]}
        tasks = [s["task"] for s in samples] if "task" in samples[0] else None
        return cls(**stacked, instruction=[s["instruction"] for s in samples], task=tasks)
