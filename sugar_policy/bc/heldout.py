"""Teacher-forced errors of a trained policy on held-out expert demos (``sugar-bc heldout``), no simulator.

Each keystep of each held-out demo is fed to the policy with the expert's observation and gripper state; the
predicted keystep is compared with the expert's. Per task and keystep index: median position error, the share
within 1 and 2 cm, median orientation error (degrees, sign-invariant) and its two parts (``rotation_parts_deg``:
the tilt of the approach axis and the turn about it), gripper-openness accuracy, and the mean
share of the action heatmap on the group centres within ``NEAR_TARGET_M`` of the expert's position (whether the
position comes from the heatmap on the target or from the offset head). This tells which keystep of a chained
task limits it, without running episodes; it does not replace ``sugar-bc eval``.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from torch.utils.data import DataLoader

from sugar_envs.files import write_json_atomic
from sugar_policy.bc.dataset import KeystepDataset
from sugar_policy.model.batch import PolicyBatch
from sugar_policy.model.policy import PolicyOutput, SugarPolicy

NEAR_TARGET_M = 0.03
"""Radius (m) around the expert's position within which ``heatmap_near_target`` counts the heatmap's mass."""


@dataclass(frozen=True)
class HeldoutConfig:
    """``sugar-bc heldout``: teacher-forced keystep errors of a trained policy on held-out demos."""

    checkpoint: str
    """Run directory, checkpoint directory or saved policy."""
    data: str
    """Demo directory of held-out demos (collected from other seeds than the training ones)."""
    tasks: tuple[str, ...] | None = None
    """Tasks to measure (or ``all``); default: the tasks the policy was trained on."""
    out: str | None = None
    """Directory of the per-task JSON (default: RUN/heldout next to the checkpoint's run)."""
    device: str = "auto"
    """``auto`` (CUDA if available), ``cpu`` or ``cuda``."""


def heatmap_near_target(output: PolicyOutput, target_position: torch.Tensor,
                        radius: float = NEAR_TARGET_M) -> torch.Tensor:
    """(B,) the heatmap's mass on the group centres within ``radius`` (m) of the target positions (B, 3)."""
    near = torch.linalg.norm(output.centres - target_position[:, None], dim=-1) < radius  # B G
    return (output.heatmap * near).sum(1)


def rotation_parts_deg(predicted: np.ndarray, expert: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The orientation error of (M, 4) predicted tool quaternions (w x y z) against (M, 4) expert ones, in degrees:

    - ``total``: the angle of the rotation between them (sign-invariant, 0-180; ``predicted`` is taken as unit);
    - ``tilt``: the angle between their approach axes (the tool's z), 0-180;
    - ``turn``: the angle about the expert's approach axis between their closing axes (the tool's y, the
      predicted one projected onto the plane normal to the expert's approach), 0-180. A grasp whose yaw does not
      follow the object's turn has a large ``turn`` and a small ``tilt``."""
    from scipy.spatial.transform import Rotation

    goal = expert / np.linalg.norm(expert, axis=1, keepdims=True)
    total = np.degrees(2 * np.arccos(np.clip(np.abs((predicted * goal).sum(1)), 0, 1)))
    predicted, expert = (Rotation.from_quat(q[:, [1, 2, 3, 0]]) for q in (predicted, expert))  # scipy: x y z w
    approach_p, approach_e = predicted.apply([0.0, 0.0, 1.0]), expert.apply([0.0, 0.0, 1.0])
    tilt = np.degrees(np.arccos(np.clip((approach_p * approach_e).sum(1), -1.0, 1.0)))
    closing_p, closing_e = predicted.apply([0.0, 1.0, 0.0]), expert.apply([0.0, 1.0, 0.0])
    closing_p = closing_p - (closing_p * approach_e).sum(1, keepdims=True) * approach_e
    norm = np.linalg.norm(closing_p, axis=1)
    cosine = (closing_p * closing_e).sum(1) / np.maximum(norm, 1e-12)
    # a predicted closing axis along the expert's approach has no direction about it: 90 degrees off
    turn = np.where(norm > 1e-9, np.degrees(np.arccos(np.clip(cosine, -1.0, 1.0))), 90.0)
    return total, tilt, turn


def keystep_errors(policy: SugarPolicy, data: str | Path, task_id: str, batch_size: int = 16) -> dict:
    """Per-keystep error summary of ``policy`` on every demo of ``task_id`` in ``data``."""
    config = policy.config
    dataset = KeystepDataset(data, [task_id], num_points=config.num_points, train=False,
                             env_options=policy.env_options, grouping=(config.num_groups, config.group_size))
    device = next(policy.parameters()).device
    errors: dict[int, list[tuple[float, float, float, float, bool, float]]] = {}
    for batch in DataLoader(dataset, batch_size=batch_size, collate_fn=PolicyBatch.collate):
        with torch.no_grad():
            out = policy(batch.to(device))
        action, target = out.action().cpu().numpy(), batch.target.numpy()
        position = np.linalg.norm(action[:, :3] - target[:, :3], axis=1)
        angle, tilt, turn = rotation_parts_deg(action[:, 3:7], target[:, 3:7])
        opened = (action[:, 7] >= 0.5) == (target[:, 7] >= 0.5)
        near = heatmap_near_target(out, batch.target[:, :3].to(device)).cpu().numpy()
        for step, *values in zip(batch.step.tolist(), position, angle, tilt, turn, opened, near, strict=True):
            errors.setdefault(step, []).append(tuple(values))
    rows = []
    for step in sorted(errors):
        p, a, ti, tu, o, h = (np.array(column) for column in zip(*errors[step], strict=True))
        rows.append({"keystep": step, "samples": len(p), "position_median_cm": 100 * float(np.median(p)),
                     "within_1cm": float(np.mean(p < 0.01)), "within_2cm": float(np.mean(p < 0.02)),
                     "rotation_median_deg": float(np.median(a)), "tilt_median_deg": float(np.median(ti)),
                     "turn_median_deg": float(np.median(tu)), "openness_accuracy": float(np.mean(o)),
                     "heatmap_near_target": float(np.mean(h))})
    return {"task": task_id, "data": str(data), "demos": len(dataset.episodes), "checkpoint": str(policy.source),
            "step": policy.step, "keysteps": rows}


def format_errors(report: dict) -> str:
    nan = float("nan")  # reports written before the tilt and turn columns
    lines = [f"{report['task']}: {report['demos']} held-out demos, checkpoint step {report['step']}",
             f"{'keystep':>7} {'samples':>7} {'pos cm':>7} {'<1 cm':>6} {'<2 cm':>6} {'rot deg':>7} {'tilt':>5} "
             f"{'turn':>5} {'open ok':>7} {'heat<3cm':>8}"]
    for r in report["keysteps"]:
        lines.append(f"{r['keystep']:>7} {r['samples']:>7} {r['position_median_cm']:>7.2f} {r['within_1cm']:>6.2f} "
                     f"{r['within_2cm']:>6.2f} {r['rotation_median_deg']:>7.1f} {r.get('tilt_median_deg', nan):>5.1f} "
                     f"{r.get('turn_median_deg', nan):>5.1f} {r['openness_accuracy']:>7.2f} "
                     f"{r['heatmap_near_target']:>8.2f}")
    return "\n".join(lines)


def write_report(report: dict, out: Path) -> Path:
    return write_json_atomic(out / f"{report['task']}.json", report)
