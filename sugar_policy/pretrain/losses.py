"""The losses and geometry of SUGAR's five pre-training tasks, as pure torch functions (no model, no simulator).

SUGAR (Chen et al., CVPR 2024) pre-trains its point-cloud encoder on five tasks; this module holds what each
needs, batched over B (shapes are written (B, N, C)) and differentiable where it is a loss:

- masked point modelling: ``random_group_mask`` / ``masked_group_indices`` pick the groups to hide, and
  ``chamfer_with_colour`` compares the reconstructed groups with the hidden ones (xyz Chamfer + colour error);
- instance segmentation: ``instance_targets`` (drop instances under 32 points, keep the plane or not),
  ``match_instances`` (Hungarian matching, DETR/Mask2Former style) and ``instance_losses`` (mask BCE + Dice,
  objectness, feature SmoothL1 on the matched pairs), on ``dice_loss`` / ``mask_bce``;
- referring-expression grounding: ``grounding_loss`` and, not in SUGAR, ``object_choice_loss``;
- grasp pose synthesis: ``rotation_from_6d`` and ``grasp_loss`` (half-turn symmetric pose error by default);
- cross-modal learning: ``cml_loss``;
- and ``interpolate_features`` (3-NN inverse-distance upsampling of group tokens to every point).

Conventions:

- Chamfer distances are *squared* Euclidean distances (the L2 Chamfer of Point-MAE that SUGAR's equation uses):
  the squared form is smooth at zero and weighs outliers more, which is what makes it the usual MPM target.
- Losses that can have nothing to average (no valid mask, no grasp) return a zero that keeps the graph (0 times
  the predictions' sum), so every head still gets a (zero) gradient, as DistributedDataParallel wants.
- Logits are raw scores; probabilities are their sigmoid. Boolean targets may be bool or {0, 1} floats.

Timing (CPU, 1 thread, float32, forward + backward, median of 20; a 2-core machine shared with another job, so
indicative only): batch 16, 4096 points, 128 groups of 32 points:

- ``chamfer_with_colour`` on the 16 x 77 masked groups (ratio 0.6): ~12 ms; on all 16 x 128 groups: ~21 ms
  (back-propagating through ``cdist`` instead, xyz term only: ~21 ms and ~43 ms);
- ``match_instances`` (no gradient: padded cost matrices + 16 ``linear_sum_assignment`` calls), 30 queries x <= 10
  instances x 16 samples, 512-d features: ~11 ms, of which the assignments are ~0.05 ms;
- ``instance_losses`` on the same (padded, one gather): ~6.5 ms (a per-sample loop of the same terms: ~28 ms);
- ``interpolate_features`` of 128 group tokens of 384 channels to 16 x 4096 points: ~260 ms (the (16, 4096, 384)
  output alone is 100 MB; a GPU's job).
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from scipy.optimize import linear_sum_assignment

__all__ = [
    "cml_loss",
    "chamfer_with_colour",
    "dice_loss",
    "drop_small_instances",
    "grasp_loss",
    "grasp_symmetric_pose",
    "grounding_loss",
    "object_choice_loss",
    "object_scores",
    "instance_losses",
    "instance_targets",
    "interpolate_features",
    "mask_bce",
    "masked_group_indices",
    "match_instances",
    "pad_instances",
    "pairwise_costs",
    "random_group_mask",
    "rotation_from_6d",
    "rotation_to_6d",
]


def _graph_zero(*tensors: torch.Tensor) -> torch.Tensor:
    """A scalar 0 attached to the graph of ``tensors`` (so their parameters get a zero gradient)."""
    return sum(t.sum() for t in tensors) * 0.0


def _masked_mean(values: torch.Tensor, valid: torch.Tensor | None) -> torch.Tensor:
    """Mean of ``values`` (...) over ``valid`` (...) bool (all when None); a graph-attached 0 when none is valid.

    Boolean indexing, not multiplication by the mask: a non-finite value at an invalid entry stays out."""
    if valid is None:
        return values.mean() if values.numel() else _graph_zero(values)
    picked = values[valid.to(torch.bool)]
    return picked.mean() if picked.numel() else _graph_zero(values)


# -- masked point modelling ------------------------------------------------------------------------------------


def random_group_mask(batch: int, groups: int, ratio: float = 0.6, generator: torch.Generator | None = None,
                      device: torch.device | str | None = None) -> torch.Tensor:
    """(B, G) bool: True for the masked groups, exactly ``round(ratio * G)`` per sample, uniformly at random.

    The draw is made on ``generator``'s device (CPU by default) from ``torch.rand``, so a seeded generator gives
    the same mask every time; the result is then moved to ``device`` (the generator's device when None)."""
    if not 0.0 <= ratio <= 1.0:
        raise ValueError(f"ratio must be in [0, 1], got {ratio}")
    count = round(ratio * groups)
    draw_device = generator.device if generator is not None else (device or "cpu")
    noise = torch.rand(batch, groups, generator=generator, device=draw_device)
    chosen = noise.argsort(dim=1)[:, :count]
    mask = torch.zeros(batch, groups, dtype=torch.bool, device=draw_device)
    mask.scatter_(1, chosen, True)
    return mask if device is None else mask.to(device)


def masked_group_indices(mask: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """(B, G - M) visible and (B, M) masked group indices of a (B, G) bool mask with M True in every row, each in
    increasing order (for ``torch.gather`` of group tokens or points)."""
    counts = mask.sum(dim=1)
    if mask.shape[0] and not bool((counts == counts[0]).all()):
        raise ValueError(f"every sample must mask as many groups, got {counts.tolist()}")
    masked = int(counts[0]) if mask.shape[0] else 0
    order = torch.argsort(mask.to(torch.int8), dim=1, stable=True)  # visible (0) first, then masked (1)
    return order[:, : mask.shape[1] - masked], order[:, mask.shape[1] - masked:]


def chamfer_with_colour(pred: torch.Tensor, target: torch.Tensor,
                        colour_weight: float = 0.05) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
    """SUGAR's masked-point-modelling loss: per masked group, the L2 Chamfer distance on xyz plus
    ``colour_weight`` times the colour error of the xyz-matched pairs, averaged over the B * M groups.

    ``pred`` (B, M, S, 6) and ``target`` (B, M, T, 6): M masked groups, each of S predicted / T true points, xyz
    relative to the group centre then rgb. For each predicted point the nearest target point is found on xyz
    only (and the other way round); then

    - xyz term = mean over predicted points of the *squared* distance to their nearest target point + mean over
      target points of the squared distance to their nearest predicted point (Point-MAE's L2 Chamfer, which
      SUGAR's equation uses: squared, not the distance itself);
    - colour term = the same two means of the squared rgb difference (summed over the 3 channels) between each
      point and its xyz-nearest partner.

    Returns ``(loss, parts)``: ``loss`` = mean over groups of xyz + ``colour_weight`` * colour, a scalar;
    ``parts`` = {"xyz", "colour"}, the two unweighted terms, detached (for logging).

    The nearest neighbours come from ``torch.cdist`` without gradient, and the matched pairs' differences are
    then computed directly: the value is the Chamfer distance and the gradient is that of the min (almost
    everywhere), without back-propagating through ``cdist`` (its sqrt is not differentiable at zero distance).
    """
    if pred.dim() != 4 or target.dim() != 4 or pred.shape[-1] != 6 or target.shape[-1] != 6:
        raise ValueError(f"pred and target must be (B, M, S, 6), got {tuple(pred.shape)} and {tuple(target.shape)}")
    if pred.shape[:2] != target.shape[:2]:
        raise ValueError(f"pred and target must have the same (B, M), got {tuple(pred.shape)}, {tuple(target.shape)}")
    batch, groups, size, _ = pred.shape
    if batch * groups == 0:
        zero = _graph_zero(pred, target)
        return zero, {"xyz": zero.detach(), "colour": zero.detach()}
    p = pred.reshape(batch * groups, size, 6)
    t = target.reshape(batch * groups, target.shape[2], 6).to(pred.dtype)
    with torch.no_grad():
        distance = torch.cdist(p[..., :3], t[..., :3])  # (B M, S, T)
        nearest_target = distance.min(dim=2).indices  # (B M, S): each predicted point's nearest target point
        nearest_pred = distance.min(dim=1).indices  # (B M, T); min().indices: ~3x faster than argmin on CPU
    matched_target = torch.gather(t, 1, nearest_target[..., None].expand(-1, -1, 6))
    matched_pred = torch.gather(p, 1, nearest_pred[..., None].expand(-1, -1, 6))
    forward = (p - matched_target) ** 2  # (B M, S, 6)
    backward = (t - matched_pred) ** 2  # (B M, T, 6)
    xyz = forward[..., :3].sum(-1).mean(-1) + backward[..., :3].sum(-1).mean(-1)  # (B M,)
    colour = forward[..., 3:].sum(-1).mean(-1) + backward[..., 3:].sum(-1).mean(-1)
    loss = (xyz + colour_weight * colour).mean()
    return loss, {"xyz": xyz.mean().detach(), "colour": colour.mean().detach()}


# -- masks: instance segmentation and grounding -----------------------------------------------------------------


def dice_loss(logits: torch.Tensor, targets: torch.Tensor, valid: torch.Tensor | None = None) -> torch.Tensor:
    """Soft Dice loss of (B, Q, N) mask logits against (B, Q, N) {0, 1} targets, averaged over the (B, Q) masks
    where ``valid`` is True (all when None): per mask 1 - (2 sum(p t) + 1) / (sum(p) + sum(t) + 1), p = sigmoid.

    Any leading shape (..., N) with ``valid`` (...) works the same; 0 (graph-attached) when no mask is valid."""
    prob = logits.sigmoid()
    targets = targets.to(prob.dtype)
    per_mask = 1 - (2 * (prob * targets).sum(-1) + 1) / (prob.sum(-1) + targets.sum(-1) + 1)
    return _masked_mean(per_mask, valid)


def mask_bce(logits: torch.Tensor, targets: torch.Tensor, valid: torch.Tensor | None = None) -> torch.Tensor:
    """Binary cross-entropy (with logits) of (B, Q, N) masks against (B, Q, N) {0, 1} targets: the mean over the
    N points of each mask, then over the (B, Q) masks where ``valid`` is True (all when None).

    Any leading shape (..., N) with ``valid`` (...) works the same; 0 (graph-attached) when no mask is valid."""
    per_point = F.binary_cross_entropy_with_logits(logits, targets.to(logits.dtype), reduction="none")
    return _masked_mean(per_point.mean(-1), valid)


def drop_small_instances(instance_id: torch.Tensor, min_points: int = 32) -> torch.Tensor:
    """(K,) long: the instance ids of an (N,) instance-id cloud that cover at least ``min_points`` points, in
    increasing order (SUGAR drops smaller instances from the targets; id 0, the table/plane, included if big
    enough: whether to keep it is the caller's choice, see ``instance_targets``). Negative ids are ignored."""
    ids = instance_id.reshape(-1).long()
    ids = ids[ids >= 0]
    counts = torch.bincount(ids) if ids.numel() else ids.new_zeros(0)
    return torch.nonzero(counts >= min_points).reshape(-1)


def instance_targets(instance_id: torch.Tensor, min_points: int = 32, keep_plane: bool | torch.Tensor = True,
                     ) -> tuple[list[torch.Tensor], list[torch.Tensor]]:
    """The instance-segmentation targets of a (B, N) long instance-id batch (0 = the table/plane, 1..K objects).

    Returns ``(masks, ids)``: per sample, (K_b, N) bool masks of its instances with at least ``min_points``
    points, and the (K_b,) long ids they came from, in increasing id order. The plane (id 0) is among them only
    where ``keep_plane`` (a bool, or (B,) bool per sample) is True; SUGAR keeps it, with zero features, in half
    of the samples, which the caller draws. Points of dropped instances are background (False in every mask)."""
    if instance_id.dim() != 2:
        raise ValueError(f"instance_id must be (B, N), got {tuple(instance_id.shape)}")
    batch = instance_id.shape[0]
    keep = torch.as_tensor(keep_plane, dtype=torch.bool).reshape(-1).expand(batch).tolist()
    masks, ids = [], []
    for b in range(batch):
        kept = drop_small_instances(instance_id[b], min_points)
        if not keep[b]:
            kept = kept[kept != 0]
        ids.append(kept)
        masks.append(instance_id[b][None, :] == kept[:, None].to(instance_id.device))
    return masks, ids


def pad_instances(gt_masks: list[torch.Tensor], gt_features: list[torch.Tensor] | None = None,
                  points: int | None = None) -> tuple[torch.Tensor, torch.Tensor | None, torch.Tensor]:
    """Stack per-sample targets into padded tensors: (B, K, N) bool masks, (B, K, F) features (None when
    ``gt_features`` is None) and (B, K) bool validity, K = max K_b (N = ``points`` when every K_b is 0)."""
    batch = len(gt_masks)
    most = max((len(m) for m in gt_masks), default=0)
    n = next((m.shape[-1] for m in gt_masks if m.dim() == 2), points)
    if n is None:
        raise ValueError("cannot tell the number of points: pass points=")
    device = gt_masks[0].device if batch else None
    masks = torch.zeros(batch, most, n, dtype=torch.bool, device=device)
    valid = torch.zeros(batch, most, dtype=torch.bool, device=device)
    features = None
    if gt_features is not None:
        dims = [f.shape[-1] for f in gt_features if f.dim() == 2]
        if not dims:
            raise ValueError("gt_features holds no (K, F) tensor")
        features = torch.zeros(batch, most, dims[0], dtype=gt_features[0].dtype, device=device)
    for b, m in enumerate(gt_masks):
        k = len(m)
        masks[b, :k] = m.to(torch.bool)
        valid[b, :k] = True
        if features is not None:
            features[b, :k] = gt_features[b]
    return masks, features, valid


def pairwise_costs(mask_logits: torch.Tensor, objectness_logits: torch.Tensor, query_features: torch.Tensor | None,
                   gt_masks: torch.Tensor, gt_features: torch.Tensor | None = None) -> dict[str, torch.Tensor]:
    """The (B, Q, K) matching costs between Q predicted and K padded true instances (padded columns are junk).

    ``mask_logits`` (B, Q, N), ``objectness_logits`` (B, Q), ``query_features`` (B, Q, F) or None,
    ``gt_masks`` (B, K, N) {0, 1}, ``gt_features`` (B, K, F) or None. Keys:

    - ``bce``: the points' mean BCE of each (query, instance) pair, in matmul form: BCE(x, t) = softplus(x) - x t,
      so its mean over the N points is softplus(x).mean() - (x . t) / N;
    - ``dice``: 1 - (2 p . t + 1) / (sum p + sum t + 1), p = sigmoid(x), also one matmul;
    - ``feature``: SmoothL1 (beta 1, mean over F) between each query's and instance's features (0 without them);
    - ``objectness``: 1 - sigmoid(objectness) of the query;
    - ``total``: their sum (every weight 1, DETR/Mask2Former style).
    """
    x = mask_logits.float()
    t = gt_masks.to(x.dtype)
    n = x.shape[-1]
    bce = F.softplus(x).mean(-1)[:, :, None] - torch.bmm(x, t.transpose(1, 2)) / n
    prob = x.sigmoid()
    dice = 1 - (2 * torch.bmm(prob, t.transpose(1, 2)) + 1) / (prob.sum(-1)[:, :, None] + t.sum(-1)[:, None, :] + 1)
    objectness = (1 - objectness_logits.float().sigmoid())[:, :, None].expand_as(bce)
    if query_features is not None and gt_features is not None:
        shape = (*bce.shape, query_features.shape[-1])  # (B, Q, K, F)
        feature = F.smooth_l1_loss(query_features.float()[:, :, None].expand(shape),
                                   gt_features.float()[:, None].expand(shape), reduction="none", beta=1.0).mean(-1)
    else:
        feature = torch.zeros_like(bce)
    return {"bce": bce, "dice": dice, "feature": feature, "objectness": objectness,
            "total": bce + dice + feature + objectness}


def match_instances(mask_logits: torch.Tensor, objectness_logits: torch.Tensor, query_features: torch.Tensor | None,
                    gt_masks: list[torch.Tensor], gt_features: list[torch.Tensor] | None = None,
                    ) -> list[tuple[torch.Tensor, torch.Tensor]]:
    """Hungarian matching of Q predicted instances to each sample's K_b true ones, without gradient.

    ``mask_logits`` (B, Q, N), ``objectness_logits`` (B, Q), ``query_features`` (B, Q, F) or None; per sample
    ``gt_masks[b]`` (K_b, N) bool and ``gt_features[b]`` (K_b, F) (the list None: no feature cost). The cost of a
    pair is mask BCE + mask Dice + feature SmoothL1 + (1 - sigmoid(objectness)), every weight 1
    (``pairwise_costs``, computed for the whole batch on padded targets); ``scipy.optimize.linear_sum_assignment``
    then picks the min(Q, K_b) pairs of least total cost.

    Returns per sample ``(query_idx, gt_idx)``, two (min(Q, K_b),) long tensors on the logits' device, ordered by
    query index (both empty when K_b = 0)."""
    if len(gt_masks) != mask_logits.shape[0]:
        raise ValueError(f"{len(gt_masks)} target lists for a batch of {mask_logits.shape[0]}")
    device = mask_logits.device
    with torch.no_grad():
        masks, features, _ = pad_instances(gt_masks, gt_features, mask_logits.shape[-1])
        use_features = query_features is not None and features is not None
        costs = pairwise_costs(mask_logits, objectness_logits, query_features if use_features else None,
                               masks.to(device), features.to(device) if use_features else None)
        total = costs["total"].cpu().numpy()
    matches = []
    for b, m in enumerate(gt_masks):
        rows, cols = linear_sum_assignment(total[b, :, : len(m)]) if len(m) else ([], [])
        matches.append((torch.as_tensor(rows, dtype=torch.long, device=device),
                        torch.as_tensor(cols, dtype=torch.long, device=device)))
    return matches


def instance_losses(mask_logits: torch.Tensor, objectness_logits: torch.Tensor, query_features: torch.Tensor | None,
                    gt_masks: list[torch.Tensor], gt_features: list[torch.Tensor] | None,
                    matches: list[tuple[torch.Tensor, torch.Tensor]]) -> dict[str, torch.Tensor]:
    """The instance-segmentation losses given ``match_instances``' ``matches`` (inputs as there), unweighted:

    - ``mask_bce`` and ``mask_dice``: ``mask_bce`` / ``dice_loss`` of the matched (query, instance) pairs,
      averaged over every matched pair of the batch;
    - ``objectness``: BCE with logits over all B * Q queries, target 1 for the matched ones and 0 for the rest;
    - ``feature``: SmoothL1 (beta 1, mean over pairs and F) between matched queries' and instances' features.

    All on padded tensors, gathered with one index per batch (no per-sample loop). A term with nothing to average
    (no match; no features) is a graph-attached 0."""
    batch, queries, _ = mask_logits.shape
    device = mask_logits.device
    masks, features, _ = pad_instances(gt_masks, gt_features, mask_logits.shape[-1])
    sample = torch.cat([torch.full((len(q),), b, dtype=torch.long) for b, (q, _) in enumerate(matches)]
                       + [torch.zeros(0, dtype=torch.long)]).to(device)
    query = torch.cat([q.to(device) for q, _ in matches] + [torch.zeros(0, dtype=torch.long, device=device)])
    gt = torch.cat([g.to(device) for _, g in matches] + [torch.zeros(0, dtype=torch.long, device=device)])
    pred = mask_logits[sample, query]  # (P, N)
    target = masks.to(device)[sample, gt].to(pred.dtype)  # (P, N)
    objectness_target = torch.zeros(batch, queries, dtype=objectness_logits.dtype, device=device)
    objectness_target[sample, query] = 1.0
    objectness = F.binary_cross_entropy_with_logits(objectness_logits, objectness_target)
    if query_features is not None and features is not None and len(query):
        feature = F.smooth_l1_loss(query_features[sample, query], features.to(device)[sample, gt].to(
            query_features.dtype), beta=1.0)
    else:
        feature = _graph_zero(query_features) if query_features is not None else _graph_zero(mask_logits)
    return {"mask_bce": mask_bce(pred, target) if len(query) else _graph_zero(mask_logits),
            "mask_dice": dice_loss(pred, target) if len(query) else _graph_zero(mask_logits),
            "objectness": objectness, "feature": feature}


def grounding_loss(logits: torch.Tensor, target: torch.Tensor,
                   valid: torch.Tensor | None = None) -> dict[str, torch.Tensor]:
    """Referring-expression grounding: (B, N) point logits of "belongs to the referred object" against (B, N)
    {0, 1} targets. ``bce``: the points' mean BCE per sample; ``dice``: the soft Dice loss per sample; both
    averaged over the samples where ``valid`` (B,) bool is True (all when None)."""
    return {"bce": mask_bce(logits, target, valid), "dice": dice_loss(logits, target, valid)}


def object_scores(logits: torch.Tensor, masks: torch.Tensor) -> torch.Tensor:
    """(..., K) mean of the (..., N) point logits over each of K (K, N) bool object masks: how grounding scores an
    object, for the choice loss and for ``pick``."""
    member = masks.to(logits.dtype)
    return (logits @ member.T) / member.sum(1).clamp_min(1)


def object_choice_loss(logits: torch.Tensor, target: torch.Tensor, valid: torch.Tensor,
                       objects: list[torch.Tensor]) -> torch.Tensor:
    """Grounding's choice of object (not in SUGAR): cross-entropy of the referred object among the scene's, each
    scored by the mean of its points' logits, for (B, E, N) point logits, (B, E, N) bool targets, (B, E) valid
    slots and per cloud (K_b, N) bool object masks. The mask losses score every point alike, so a wrong object
    costs no more than a ragged edge; this scores the choice itself, as ``picked_object_hits`` measures it.
    Averaged over the expressions whose target is exactly one of the masks (a target under the instance size
    limit has no mask and is skipped); a graph-keeping zero when none is."""
    total, count = _graph_zero(logits), 0
    for b, masks in enumerate(objects):
        if not len(masks) or not bool(valid[b].any()):
            continue
        scores = object_scores(logits[b], masks)  # (E, K)
        member = masks.to(logits.dtype)
        best, label = (target[b].to(logits.dtype) @ member.T).max(1)  # the object holding most of the target
        size = target[b].sum(1).to(logits.dtype)
        exact = valid[b] & (size > 0) & (best == size) & (best == member.sum(1)[label])
        if bool(exact.any()):
            total = total + F.cross_entropy(scores[exact], label[exact], reduction="sum")
            count += int(exact.sum())
    return total / max(count, 1)


def place_loss(pred: torch.Tensor, target: torch.Tensor, valid: torch.Tensor) -> torch.Tensor:
    """Place grounding: the mean Euclidean distance (normalised units) between predicted (B, P, 3) and target
    (B, P, 3) points over the ``valid`` (B, P) slots (0 when none is valid). A distance, not its square, so a
    10 cm miss weighs like the other tasks' losses instead of vanishing."""
    distance = (pred - target).norm(dim=-1)
    return (distance * valid).sum() / valid.sum().clamp_min(1)


# -- grasp pose synthesis --------------------------------------------------------------------------------------


def rotation_from_6d(x: torch.Tensor) -> torch.Tensor:
    """(..., 3, 3) rotation matrices from (..., 6) vectors by Gram-Schmidt (Zhou et al. 2019, as SUGAR uses it).

    a1 = x[..., :3], a2 = x[..., 3:]; first column = normalize(a1), third = normalize(first x a2), second =
    third x first; the matrix's columns are [first, second, third]. This equals Zhou et al.'s
    b2 = normalize(a2 - (b1 . a2) b1), b3 = b1 x b2 (the first two columns are b1 and the part of a2 orthogonal to
    it), so ``rotation_from_6d(rotation_to_6d(R)) == R``. (PyTorch3D's ``rotation_6d_to_matrix`` stacks rows
    instead: its 6D vector is the transpose's.) Degenerate when a2 is parallel to a1."""
    first = F.normalize(x[..., :3], dim=-1)
    third = F.normalize(torch.cross(first, x[..., 3:], dim=-1), dim=-1)
    second = torch.cross(third, first, dim=-1)
    return torch.stack([first, second, third], dim=-1)


def rotation_to_6d(rotation: torch.Tensor) -> torch.Tensor:
    """(..., 6): the first two columns of (..., 3, 3) rotations, the inverse of ``rotation_from_6d``."""
    return torch.cat([rotation[..., :, 0], rotation[..., :, 1]], dim=-1)


def grasp_symmetric_pose(pose: torch.Tensor) -> torch.Tensor:
    """(..., 4, 4): the same parallel-jaw grasp turned by a half turn about its approach axis z (x, y negated)."""
    flipped = pose.clone()
    flipped[..., :3, :2] = -flipped[..., :3, :2]
    return flipped


def grasp_loss(logit: torch.Tensor, offset: torch.Tensor, rot6d: torch.Tensor, points_xyz: torch.Tensor,
               target_valid: torch.Tensor, target_pose: torch.Tensor,
               symmetric: bool = True, neighbours: torch.Tensor | None = None,
               position_weight: float = 1.0) -> dict[str, torch.Tensor]:
    """Grasp pose synthesis: per point, a "has a grasp" logit and a grasp pose.

    ``logit`` (B, N); ``offset`` (B, N, 3) from the point to the predicted grasp (TCP) position; ``rot6d``
    (B, N, 6) its rotation (``rotation_from_6d``); ``points_xyz`` (B, N, 3); ``target_valid`` (B, N) bool: the
    point has a grasp; ``target_pose`` (B, N, 4, 4) its grasp (z = approach, y = closing axis; read only where
    valid). Returns

    - ``bce``: BCE with logits of ``logit`` against ``target_valid`` over all B * N points;
    - ``pose``: squared error of the predicted pose's 3 x 4 top rows [R | point + offset] against the target's,
      averaged over the 12 entries and then over the valid points (a graph-attached 0 when none is valid).

    ``symmetric`` (default True, a deviation from SUGAR's plain L2): a parallel-jaw grasp is the same grasp after
    a half turn about its approach axis, so each point's error is the smaller of those against the target and
    against ``grasp_symmetric_pose(target)``; a correct grasp with its fingers swapped is not penalised.
    False gives the paper's plain L2.

    ``neighbours`` (B, N, K) long, optional (another deviation; None: SUGAR's one target per point): each valid
    point's error is the smallest against the grasps of the K points it names (its own and its neighbours' on the
    same object, ``pretrain.batch.grasp_neighbour_index``), as Contact-GraspNet scores a prediction against the nearest
    of the grasps around its point. A point's label is the grasp whose contact is nearest, so neighbouring points
    often carry grasps tens of degrees apart; one target each asks the network for their mean, which grasps
    nothing.

    ``position_weight`` (default 1, SUGAR's plain L2) multiplies the squared error of the 3 position entries before
    the mean over the 12 (another deviation): positions are in the cloud's normalised frame, so at weight 1 a 1 cm
    error in a cloud of radius 0.5 m costs as much as a rotation error of about 1 degree; weight W makes it about
    sqrt(W) degrees."""
    bce = F.binary_cross_entropy_with_logits(logit, target_valid.to(logit.dtype))
    valid = target_valid.to(torch.bool)
    if not bool(valid.any()):
        return {"bce": bce, "pose": _graph_zero(offset, rot6d)}
    rotation = rotation_from_6d(rot6d[valid])  # (P, 3, 3)
    position = points_xyz[valid].to(offset.dtype) + offset[valid]  # (P, 3)
    pred = torch.cat([rotation, position[:, :, None]], dim=-1)  # (P, 3, 4)
    if neighbours is None:
        goal = target_pose[valid][:, None]  # (P, 1, 4, 4)
    else:
        if neighbours.shape[:2] != valid.shape:
            raise ValueError(f"neighbours must be (B, N, K) with (B, N) = {tuple(valid.shape)}, "
                             f"got {tuple(neighbours.shape)}")
        rows = valid.nonzero()[:, 0]
        goal = target_pose[rows[:, None], neighbours[valid]]  # (P, K, 4, 4)
    goal = goal.to(pred.dtype)
    weight = torch.ones(4, dtype=pred.dtype, device=pred.device)
    weight[3] = position_weight  # the last column of [R | t]

    def pose_error(target: torch.Tensor) -> torch.Tensor:  # (P, K)
        return (((pred[:, None] - target[..., :3, :]) ** 2) * weight).mean(dim=(-2, -1))

    error = pose_error(goal)
    if symmetric:
        error = torch.minimum(error, pose_error(grasp_symmetric_pose(goal)))
    return {"bce": bce, "pose": error.min(dim=-1).values.mean()}


# -- upsampling and cross-modal ----------------------------------------------------------------------------------


def interpolate_features(points_xyz: torch.Tensor, centres: torch.Tensor, features: torch.Tensor,
                         k: int = 3) -> torch.Tensor:
    """(B, N, C) per-point features from (B, G, C) group features at (B, G, 3) ``centres``: each point's
    inverse-distance weighted mean over its ``k`` nearest centres (weights 1 / (d + 1e-8) with d the Euclidean
    distance, normalised to sum to 1; PointNet++'s feature propagation). A point on a centre takes that centre's
    features. Differentiable with respect to ``features``; the weights are computed without gradient."""
    k = min(k, centres.shape[1])
    with torch.no_grad():
        distance = torch.cdist(points_xyz.to(centres.dtype), centres)  # (B, N, G)
        nearest, index = distance.topk(k, dim=-1, largest=False)  # (B, N, k)
        weight = 1.0 / (nearest + 1e-8)
        weight = weight / weight.sum(-1, keepdim=True)
        # the weights as a dense (B, N, G) matrix with k non-zeros a row (as big as the distances): one bmm, forward
        # and backward, is ~4x faster than gathering (B, N, k, C) neighbour features
        dense = torch.zeros_like(distance, dtype=features.dtype).scatter_(2, index, weight.to(features.dtype))
    return torch.bmm(dense, features)


def cml_loss(pred: torch.Tensor, teacher: torch.Tensor) -> torch.Tensor:
    """Cross-modal learning: SmoothL1 (beta 1, mean over B * F) between (B, F) predicted embeddings and a frozen
    teacher's (B, F) (CLIP image/text features); the teacher is detached."""
    return F.smooth_l1_loss(pred, teacher.detach().to(pred.dtype), beta=1.0)
