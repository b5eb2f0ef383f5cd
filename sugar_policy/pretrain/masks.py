"""IoU of boolean point masks, the one formula that the metrics and ``model.snap_to_instances`` share (a module of
its own: ``metrics`` imports ``model``)."""

from __future__ import annotations

import torch


def mask_iou(pred: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """(..., P, K) IoU between (..., P, N) and (..., K, N) bool masks (0 where both are empty)."""
    p, t = pred.float(), target.float()
    inter = p @ t.transpose(-1, -2)
    union = p.sum(-1)[..., :, None] + t.sum(-1)[..., None, :] - inter
    return inter / union.clamp_min(1)


def mask_iou_rows(pred: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """(E,) IoU of each row of (E, N) bool masks with the same row of ``target`` (0 where both are empty)."""
    return mask_iou(pred[:, None], target[:, None])[:, 0, 0]
