"""Reference tests of the pre-training losses: each against a brute-force loop or hand-computed values."""

import itertools
import math

import numpy as np
import pytest
import torch
import torch.nn.functional as F

from sugar_policy.pretrain.losses import (
    chamfer_with_colour,
    cml_loss,
    dice_loss,
    drop_small_instances,
    grasp_loss,
    grasp_symmetric_pose,
    grounding_loss,
    instance_losses,
    instance_targets,
    interpolate_features,
    mask_bce,
    masked_group_indices,
    match_instances,
    object_choice_loss,
    pad_instances,
    pairwise_costs,
    place_loss,
    random_group_mask,
    rotation_from_6d,
    rotation_to_6d,
)
from sugar_policy.pretrain.objective import PretrainLossConfig


def generator(seed: int = 0) -> torch.Generator:
    return torch.Generator().manual_seed(seed)


def random_rotations(count: int, seed: int = 0) -> torch.Tensor:
    q = F.normalize(torch.randn(count, 4, generator=generator(seed), dtype=torch.float64), dim=-1)
    w, x, y, z = q.unbind(-1)
    return torch.stack([
        1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y),
        2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x),
        2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y),
    ], dim=-1).reshape(count, 3, 3)


# -- Chamfer ---------------------------------------------------------------------------------------------------


def chamfer_loop(pred, target, colour_weight):
    total, xyz_sum, colour_sum, count = 0.0, 0.0, 0.0, 0
    for b in range(pred.shape[0]):
        for m in range(pred.shape[1]):
            p, t = pred[b, m].tolist(), target[b, m].tolist()
            terms = []
            for source, other in ((p, t), (t, p)):
                xyz, colour = 0.0, 0.0
                for a in source:
                    nearest = min(other, key=lambda o, a=a: sum((a[i] - o[i]) ** 2 for i in range(3)))
                    xyz += sum((a[i] - nearest[i]) ** 2 for i in range(3))
                    colour += sum((a[i] - nearest[i]) ** 2 for i in range(3, 6))
                terms.append((xyz / len(source), colour / len(source)))
            xyz = terms[0][0] + terms[1][0]
            colour = terms[0][1] + terms[1][1]
            total += xyz + colour_weight * colour
            xyz_sum, colour_sum, count = xyz_sum + xyz, colour_sum + colour, count + 1
    return total / count, xyz_sum / count, colour_sum / count


def test_chamfer_matches_a_brute_force_loop_with_squared_distances():
    g = generator(1)
    pred = torch.rand(2, 3, 5, 6, generator=g)
    target = torch.rand(2, 3, 7, 6, generator=g)  # as many points need not be predicted as there are
    for weight in (0.05, 1.0):
        loss, parts = chamfer_with_colour(pred, target, colour_weight=weight)
        expected, xyz, colour = chamfer_loop(pred, target, weight)
        assert loss.item() == pytest.approx(expected, rel=1e-5)
        assert parts["xyz"].item() == pytest.approx(xyz, rel=1e-5)
        assert parts["colour"].item() == pytest.approx(colour, rel=1e-5)
    # a prediction equal to its target (in another order) costs nothing; a shift by d costs 2 d^2 (squared)
    shuffled = target[:, :, torch.randperm(7, generator=g)]
    assert chamfer_with_colour(shuffled, target)[0].item() == pytest.approx(0.0, abs=1e-7)
    spread = target.clone()
    spread[..., 0] += torch.arange(7.0)  # points a unit apart, so a shift by 0.1 keeps each one's neighbour
    shifted = spread.clone()
    shifted[..., 1] += 0.1
    loss, parts = chamfer_with_colour(shifted, spread)
    assert parts["xyz"].item() == pytest.approx(2 * 0.1**2, rel=1e-4) and parts["colour"].item() < 1e-12


def test_chamfer_colour_uses_the_xyz_neighbour_not_the_nearest_colour():
    target = torch.tensor([[[[0.0, 0, 0, 1, 0, 0], [1.0, 0, 0, 0, 1, 0]]]])
    pred = torch.tensor([[[[0.1, 0, 0, 0, 1, 0], [0.9, 0, 0, 1, 0, 0]]]])  # colours swapped
    _, parts = chamfer_with_colour(pred, target)
    assert parts["xyz"].item() == pytest.approx(2 * 0.01, rel=1e-5)
    assert parts["colour"].item() == pytest.approx(2 * 2.0, rel=1e-5)  # each pair differs by 2 in rgb


def test_chamfer_gradients_pass_gradcheck_in_float64():
    g = generator(2)
    pred = torch.rand(1, 2, 4, 6, generator=g, dtype=torch.float64, requires_grad=True)
    target = torch.rand(1, 2, 3, 6, generator=g, dtype=torch.float64, requires_grad=True)
    assert torch.autograd.gradcheck(lambda p, t: chamfer_with_colour(p, t)[0], (pred, target), eps=1e-6, atol=1e-5)


def test_chamfer_rejects_bad_shapes_and_handles_no_masked_group():
    with pytest.raises(ValueError):
        chamfer_with_colour(torch.zeros(1, 2, 4, 3), torch.zeros(1, 2, 4, 3))
    pred = torch.zeros(2, 0, 4, 6, requires_grad=True)
    loss, _ = chamfer_with_colour(pred, torch.zeros(2, 0, 4, 6))
    loss.backward()
    assert loss.item() == 0.0 and pred.grad is not None


# -- masks -----------------------------------------------------------------------------------------------------


def test_dice_and_bce_by_hand_on_a_single_mask():
    logits = torch.tensor([[[0.0, 2.0, -1.0, 3.0]]])
    targets = torch.tensor([[[1.0, 1.0, 0.0, 0.0]]])
    p = [0.5, 1 / (1 + math.exp(-2)), 1 / (1 + math.exp(1)), 1 / (1 + math.exp(-3))]
    dice = 1 - (2 * (p[0] + p[1]) + 1) / (sum(p) + 2 + 1)
    bce = (-math.log(p[0]) - math.log(p[1]) - math.log(1 - p[2]) - math.log(1 - p[3])) / 4
    assert dice_loss(logits, targets).item() == pytest.approx(dice, rel=1e-6)
    assert mask_bce(logits, targets).item() == pytest.approx(bce, rel=1e-6)
    assert mask_bce(logits, targets.bool()).item() == pytest.approx(bce, rel=1e-6)


def test_dice_and_bce_average_over_valid_masks_like_a_loop():
    g = generator(3)
    logits = torch.randn(3, 4, 9, generator=g)
    targets = (torch.rand(3, 4, 9, generator=g) > 0.5).float()
    valid = torch.rand(3, 4, generator=g) > 0.4
    valid[0, 0] = True
    logits[~valid] = float("nan")  # an invalid mask never enters the mean
    dices, bces = [], []
    for b in range(3):
        for q in range(4):
            if valid[b, q]:
                p = torch.sigmoid(logits[b, q])
                dices.append(1 - (2 * (p * targets[b, q]).sum() + 1) / (p.sum() + targets[b, q].sum() + 1))
                bces.append(F.binary_cross_entropy(p, targets[b, q]))
    assert dice_loss(logits, targets, valid).item() == pytest.approx(torch.stack(dices).mean().item(), rel=1e-5)
    assert mask_bce(logits, targets, valid).item() == pytest.approx(torch.stack(bces).mean().item(), rel=1e-5)
    none = torch.zeros(3, 4, dtype=torch.bool)
    clean = torch.randn(3, 4, 9, requires_grad=True)
    assert dice_loss(clean, targets, none).item() == 0.0 and mask_bce(clean, targets, none).item() == 0.0


def test_grounding_loss_is_per_sample_bce_and_dice():
    g = generator(4)
    logits = torch.randn(2, 16, generator=g)
    target = (torch.rand(2, 16, generator=g) > 0.7).float()
    out = grounding_loss(logits, target)
    assert out["bce"].item() == pytest.approx(F.binary_cross_entropy_with_logits(logits, target).item(), rel=1e-6)
    assert out["dice"].item() == pytest.approx(dice_loss(logits[:, None], target[:, None]).item(), rel=1e-6)
    only_first = grounding_loss(logits, target, torch.tensor([True, False]))
    assert only_first["dice"].item() == pytest.approx(dice_loss(logits[:1], target[:1]).item(), rel=1e-6)


def test_object_choice_loss_is_the_cross_entropy_of_the_named_object_by_mean_logit():
    objects = torch.tensor([[1, 1, 0, 0], [0, 0, 1, 1]], dtype=torch.bool)  # two objects of two points each
    logits = torch.tensor([[[1.0, 3.0, 0.0, 2.0],    # names object 1: mean logits 2 and 1
                            [0.0, 0.0, 4.0, 4.0],    # names object 0, a part of it only: skipped
                            [9.0, 9.0, 9.0, 9.0]],   # an empty slot: skipped
                           [[0.0, 0.0, 5.0, 1.0],    # names object 1: mean logits 0 and 3
                            [0.0, 0.0, 0.0, 0.0],
                            [0.0, 0.0, 0.0, 0.0]]], requires_grad=True)
    target = torch.zeros(2, 3, 4, dtype=torch.bool)
    target[0, 0, 2:] = True
    target[0, 1, 0] = True
    target[1, 0, 2:] = True
    valid = torch.tensor([[True, True, False], [True, False, False]])
    loss = object_choice_loss(logits, target, valid, [objects, objects])
    expected = (math.log(1 + math.exp(1.0)) + math.log(1 + math.exp(-3.0))) / 2
    assert loss.item() == pytest.approx(expected, rel=1e-6)
    loss.backward()
    assert logits.grad[0, 0].abs().sum() > 0 and logits.grad[0, 1:].abs().sum() == 0
    none = object_choice_loss(logits, target, torch.zeros(2, 3, dtype=torch.bool), [objects, objects[:0]])
    assert none.item() == 0 and none.requires_grad


# -- instance targets and matching ----------------------------------------------------------------------------


def test_instance_targets_drop_small_instances_and_keep_the_plane_on_request():
    ids = torch.tensor([0] * 40 + [1] * 31 + [2] * 32 + [4] * 50 + [-1] * 3)
    assert drop_small_instances(ids).tolist() == [0, 2, 4]
    assert drop_small_instances(ids, min_points=41).tolist() == [4]
    batch = torch.stack([ids, ids.flip(0)])
    masks, kept = instance_targets(batch, keep_plane=torch.tensor([True, False]))
    assert kept[0].tolist() == [0, 2, 4] and kept[1].tolist() == [2, 4]
    for b in range(2):
        assert masks[b].dtype == torch.bool and masks[b].shape == (len(kept[b]), len(ids))
        for mask, instance in zip(masks[b], kept[b], strict=True):
            assert torch.equal(mask, batch[b] == instance)
    masks, kept = instance_targets(batch, keep_plane=False)
    assert [k.tolist() for k in kept] == [[2, 4], [2, 4]]
    masks, kept = instance_targets(torch.ones(1, 10, dtype=torch.long))
    assert masks[0].shape == (0, 10) and kept[0].numel() == 0


def random_instances(g, batch, queries, points, counts, dim=4):
    logits = torch.randn(batch, queries, points, generator=g, dtype=torch.float64) * 2
    objectness = torch.randn(batch, queries, generator=g, dtype=torch.float64)
    features = torch.randn(batch, queries, dim, generator=g, dtype=torch.float64)
    gt_masks = [torch.rand(k, points, generator=g) > 0.5 for k in counts]
    gt_features = [torch.randn(k, dim, generator=g, dtype=torch.float64) for k in counts]
    return logits, objectness, features, gt_masks, gt_features


def elementwise_cost(logit, objectness, feature, mask, gt_feature):
    t = mask.double()
    p = torch.sigmoid(logit)
    bce = F.binary_cross_entropy_with_logits(logit, t).item()
    dice = (1 - (2 * (p * t).sum() + 1) / (p.sum() + t.sum() + 1)).item()
    feat = 0.0 if gt_feature is None else F.smooth_l1_loss(feature, gt_feature, beta=1.0).item()
    return bce + dice + feat + 1 - torch.sigmoid(objectness).item(), bce, dice, feat


def test_matmul_form_costs_equal_the_elementwise_definition():
    g = generator(5)
    logits, objectness, features, gt_masks, gt_features = random_instances(g, 2, 4, 11, [3, 2])
    masks, feats, valid = pad_instances(gt_masks, gt_features)
    assert masks.shape == (2, 3, 11) and feats.shape == (2, 3, 4) and valid.tolist() == [[1, 1, 1], [1, 1, 0]]
    costs = pairwise_costs(logits, objectness, features, masks, feats)
    for b in range(2):
        for q in range(4):
            for k in range(len(gt_masks[b])):
                total, bce, dice, feat = elementwise_cost(logits[b, q], objectness[b, q], features[b, q],
                                                          gt_masks[b][k], gt_features[b][k])
                assert costs["bce"][b, q, k].item() == pytest.approx(bce, rel=1e-5)
                assert costs["dice"][b, q, k].item() == pytest.approx(dice, rel=1e-5)
                assert costs["feature"][b, q, k].item() == pytest.approx(feat, rel=1e-5)
                assert costs["total"][b, q, k].item() == pytest.approx(total, rel=1e-5)
    no_features = pairwise_costs(logits, objectness, None, masks)
    assert torch.all(no_features["feature"] == 0)


def brute_force_matching(logits, objectness, features, mask, gt_feature):
    queries, count = logits.shape[0], len(mask)
    cost = np.array([[elementwise_cost(logits[q], objectness[q], None if gt_feature is None else features[q],
                                       mask[k], None if gt_feature is None else gt_feature[k])[0]
                      for k in range(count)] for q in range(queries)])
    if queries >= count:  # every instance gets a distinct query
        options = [(list(chosen), list(range(count))) for chosen in itertools.permutations(range(queries), count)]
    else:  # every query gets a distinct instance
        options = [(list(range(queries)), list(chosen)) for chosen in itertools.permutations(range(count), queries)]
    best = min(options, key=lambda o: cost[o[0], o[1]].sum())
    return {(q, k) for q, k in zip(*best, strict=True)}


@pytest.mark.parametrize("with_features", [True, False])
def test_hungarian_matching_equals_brute_force(with_features):
    g = generator(6 + with_features)
    for trial in range(8):
        queries = 2 + trial % 4  # 2..5
        counts = [trial % 4, 3, 1 + trial % 3]  # 0..3, including none and more instances than queries
        logits, objectness, features, gt_masks, gt_features = random_instances(g, 3, queries, 8, counts)
        gt_features = gt_features if with_features else None
        matches = match_instances(logits, objectness, features, gt_masks, gt_features)
        assert len(matches) == 3
        for b, (query_idx, gt_idx) in enumerate(matches):
            assert query_idx.dtype == torch.long and gt_idx.dtype == torch.long
            assert len(query_idx) == min(queries, counts[b])
            assert query_idx.tolist() == sorted(query_idx.tolist())
            expected = brute_force_matching(logits[b], objectness[b], features[b], gt_masks[b],
                                            None if gt_features is None else gt_features[b])
            assert set(zip(query_idx.tolist(), gt_idx.tolist(), strict=True)) == expected


def test_instance_losses_match_a_per_sample_loop():
    g = generator(8)
    logits, objectness, features, gt_masks, gt_features = random_instances(g, 3, 5, 12, [2, 0, 3])
    logits.requires_grad_(True)
    matches = match_instances(logits, objectness, features, gt_masks, gt_features)
    losses = instance_losses(logits, objectness, features, gt_masks, gt_features, matches)
    bces, dices, feats = [], [], []
    target = torch.zeros(3, 5, dtype=torch.float64)
    for b, (query_idx, gt_idx) in enumerate(matches):
        for q, k in zip(query_idx.tolist(), gt_idx.tolist(), strict=True):
            t = gt_masks[b][k].double()
            p = torch.sigmoid(logits[b, q])
            bces.append(F.binary_cross_entropy(p, t))
            dices.append(1 - (2 * (p * t).sum() + 1) / (p.sum() + t.sum() + 1))
            feats.append(F.smooth_l1_loss(features[b, q], gt_features[b][k], reduction="none"))
            target[b, q] = 1
    assert losses["mask_bce"].item() == pytest.approx(torch.stack(bces).mean().item(), rel=1e-6)
    assert losses["mask_dice"].item() == pytest.approx(torch.stack(dices).mean().item(), rel=1e-6)
    assert losses["feature"].item() == pytest.approx(torch.cat(feats).mean().item(), rel=1e-6)
    expected_objectness = F.binary_cross_entropy_with_logits(objectness, target)
    assert losses["objectness"].item() == pytest.approx(expected_objectness.item(), rel=1e-6)
    sum(losses.values()).backward()
    assert logits.grad is not None and torch.all(logits.grad[1] == 0)  # sample 1 has no instance
    without = instance_losses(logits, objectness, features, gt_masks, None, matches)
    assert without["feature"].item() == 0.0


def test_instance_losses_without_any_instance_are_zero_but_objectness():
    logits = torch.randn(2, 3, 6, requires_grad=True)
    objectness = torch.randn(2, 3, requires_grad=True)
    gt_masks = [torch.zeros(0, 6, dtype=torch.bool)] * 2
    matches = match_instances(logits, objectness, None, gt_masks)
    assert all(len(q) == 0 and len(k) == 0 for q, k in matches)
    losses = instance_losses(logits, objectness, None, gt_masks, None, matches)
    assert losses["mask_bce"].item() == 0 and losses["mask_dice"].item() == 0 and losses["feature"].item() == 0
    expected = F.binary_cross_entropy_with_logits(objectness, torch.zeros(2, 3))
    assert losses["objectness"].item() == pytest.approx(expected.item(), rel=1e-6)
    sum(losses.values()).backward()
    assert logits.grad is not None and objectness.grad is not None


# -- grasps ----------------------------------------------------------------------------------------------------


def test_gram_schmidt_gives_proper_rotations_and_recovers_a_rotation_from_its_first_two_columns():
    x = torch.randn(200, 6, generator=generator(9), dtype=torch.float64)
    rotation = rotation_from_6d(x)
    assert rotation.shape == (200, 3, 3)
    eye = torch.eye(3, dtype=torch.float64).expand(200, 3, 3)
    assert torch.allclose(rotation.transpose(1, 2) @ rotation, eye, atol=1e-10)
    assert torch.allclose(torch.linalg.det(rotation), torch.ones(200, dtype=torch.float64), atol=1e-10)
    # the first column is along a1; the second lies in the plane of a1 and a2, on a2's side
    assert torch.allclose(rotation[..., 0], F.normalize(x[:, :3], dim=-1), atol=1e-10)
    assert torch.all((rotation[..., 1] * x[:, 3:]).sum(-1) > 0)
    assert torch.allclose((rotation[..., 2] * x[:, 3:]).sum(-1), torch.zeros(200, dtype=torch.float64), atol=1e-10)
    truth = random_rotations(50)
    assert torch.allclose(rotation_from_6d(rotation_to_6d(truth)), truth, atol=1e-10)
    scaled = torch.cat([truth[..., :, 0] * 3, truth[..., :, 1] * 0.5 + truth[..., :, 0] * 2], dim=-1)
    assert torch.allclose(rotation_from_6d(scaled), truth, atol=1e-10)  # Zhou et al.'s Gram-Schmidt
    assert rotation_from_6d(torch.zeros(2, 4, 6)).shape == (2, 4, 3, 3)


def grasp_case(seed=10, batch=2, points=6):
    g = generator(seed)
    xyz = torch.randn(batch, points, 3, generator=g, dtype=torch.float64)
    pose = torch.zeros(batch, points, 4, 4, dtype=torch.float64)
    pose[..., :3, :3] = random_rotations(batch * points, seed).reshape(batch, points, 3, 3)
    pose[..., :3, 3] = xyz + 0.05 * torch.randn(batch, points, 3, generator=g, dtype=torch.float64)
    pose[..., 3, 3] = 1
    valid = torch.rand(batch, points, generator=g) > 0.4
    valid[0, 0] = True
    return g, xyz, pose, valid


def test_grasp_pose_loss_is_zero_for_either_symmetric_target_only_when_symmetric():
    g, xyz, pose, valid = grasp_case()
    logit = torch.randn(2, 6, generator=g, dtype=torch.float64)
    for goal in (pose, grasp_symmetric_pose(pose)):
        offset = goal[..., :3, 3] - xyz
        rot6d = rotation_to_6d(goal[..., :3, :3])
        rot6d[~valid] = float("nan")  # predictions where there is no grasp never enter the pose loss
        offset[~valid] = float("nan")
        out = grasp_loss(logit, offset, rot6d, xyz, valid, pose)
        assert out["pose"].item() == pytest.approx(0.0, abs=1e-12)
        assert out["bce"].item() == pytest.approx(F.binary_cross_entropy_with_logits(logit, valid.double()).item())
    plain = grasp_loss(logit, offset, rot6d, xyz, valid, pose, symmetric=False)["pose"].item()
    # the flipped grasp against the target: the x and y columns differ by twice a unit vector, 8 / 12 per point
    assert plain == pytest.approx(8 / 12, rel=1e-9)
    flipped = grasp_symmetric_pose(pose)
    assert torch.equal(flipped[..., :, 2:], pose[..., :, 2:]) and torch.equal(flipped[..., :3, :2], -pose[..., :3, :2])
    assert torch.equal(flipped[..., 3, :], pose[..., 3, :])


def test_grasp_pose_loss_against_a_loop_and_with_no_grasp():
    g, xyz, pose, valid = grasp_case(11)
    logit = torch.randn(2, 6, generator=g, dtype=torch.float64)
    offset = (0.1 * torch.randn(2, 6, 3, generator=g, dtype=torch.float64)).requires_grad_(True)
    rot6d = torch.randn(2, 6, 6, generator=g, dtype=torch.float64, requires_grad=True)
    out = grasp_loss(logit, offset, rot6d, xyz, valid, pose)
    errors = []
    for b, n in valid.nonzero().tolist():
        pred = torch.cat([rotation_from_6d(rot6d[b, n]), (xyz[b, n] + offset[b, n])[:, None]], dim=1)
        flip = pose[b, n, :3].clone()
        flip[:, :2] *= -1
        errors.append(min(((pred - pose[b, n, :3]) ** 2).mean().item(), ((pred - flip) ** 2).mean().item()))
    assert out["pose"].item() == pytest.approx(float(np.mean(errors)), rel=1e-9)
    none = grasp_loss(logit, offset, rot6d, xyz, torch.zeros(2, 6, dtype=torch.bool), pose)
    assert none["pose"].item() == 0.0
    (none["pose"] + out["pose"]).backward()
    assert offset.grad is not None and rot6d.grad is not None and torch.all(offset.grad[~valid] == 0)


def test_the_position_weight_scales_only_the_position_entries_of_the_pose_error():
    g, xyz, pose, valid = grasp_case(13)
    logit = torch.randn(2, 6, generator=g, dtype=torch.float64)
    rot6d = rotation_to_6d(pose[..., :3, :3])  # rotations exact: the error is all position
    offset = pose[..., :3, 3] - xyz + 0.01 * torch.randn(2, 6, 3, generator=g, dtype=torch.float64)
    at_one = grasp_loss(logit, offset, rot6d, xyz, valid, pose)["pose"].item()
    assert at_one > 0
    assert grasp_loss(logit, offset, rot6d, xyz, valid, pose, position_weight=50.0)["pose"].item() == \
        pytest.approx(50 * at_one, rel=1e-9)
    offset = pose[..., :3, 3] - xyz  # positions exact: the error is all rotation, whatever the weight
    rot6d = torch.randn(2, 6, 6, generator=g, dtype=torch.float64)
    assert grasp_loss(logit, offset, rot6d, xyz, valid, pose, position_weight=50.0)["pose"].item() == \
        pytest.approx(grasp_loss(logit, offset, rot6d, xyz, valid, pose)["pose"].item(), rel=1e-9)
    with pytest.raises(ValueError, match="grasp_position_weight"):
        PretrainLossConfig(grasp_position_weight=-1.0)


def test_grasp_pose_loss_takes_the_nearest_candidate_and_one_candidate_is_the_plain_loss():
    g, xyz, pose, valid = grasp_case(12)
    logit = torch.randn(2, 6, generator=g, dtype=torch.float64)
    offset = 0.1 * torch.randn(2, 6, 3, generator=g, dtype=torch.float64)
    rot6d = torch.randn(2, 6, 6, generator=g, dtype=torch.float64)
    own = torch.arange(6).expand(2, 6)[..., None]
    plain = grasp_loss(logit, offset, rot6d, xyz, valid, pose)
    assert grasp_loss(logit, offset, rot6d, xyz, valid, pose, neighbours=own)["pose"].item() == \
        pytest.approx(plain["pose"].item(), rel=1e-12)
    # every point predicts the grasp of point (n + 1) mod 6: zero once that point is a candidate, not before
    shifted = pose.roll(-1, dims=1)
    offset, rot6d = shifted[..., :3, 3] - xyz, rotation_to_6d(shifted[..., :3, :3])
    candidates = torch.stack([own[..., 0], (own[..., 0] + 1) % 6, (own[..., 0] + 3) % 6], dim=-1)
    assert grasp_loss(logit, offset, rot6d, xyz, valid, pose)["pose"].item() > 0.01
    assert grasp_loss(logit, offset, rot6d, xyz, valid, pose, neighbours=candidates)["pose"].item() == \
        pytest.approx(0.0, abs=1e-12)
    # against a loop: each valid point's smallest symmetric error over its candidates
    rot6d = torch.randn(2, 6, 6, generator=g, dtype=torch.float64)
    out = grasp_loss(logit, offset, rot6d, xyz, valid, pose, neighbours=candidates)
    errors = []
    for b, n in valid.nonzero().tolist():
        pred = torch.cat([rotation_from_6d(rot6d[b, n]), (xyz[b, n] + offset[b, n])[:, None]], dim=1)
        best = []
        for c in candidates[b, n].tolist():
            flip = pose[b, c, :3].clone()
            flip[:, :2] *= -1
            best.append(min(((pred - pose[b, c, :3]) ** 2).mean().item(), ((pred - flip) ** 2).mean().item()))
        errors.append(min(best))
    assert out["pose"].item() == pytest.approx(float(np.mean(errors)), rel=1e-9)
    with pytest.raises(ValueError, match="neighbours"):
        grasp_loss(logit, offset, rot6d, xyz, valid, pose, neighbours=candidates[:1])


# -- interpolation, cross-modal, masking -----------------------------------------------------------------------


def test_interpolate_features_matches_a_loop():
    g = generator(12)
    xyz = torch.rand(2, 20, 3, generator=g, dtype=torch.float64)
    centres = torch.rand(2, 5, 3, generator=g, dtype=torch.float64)
    features = torch.randn(2, 5, 4, generator=g, dtype=torch.float64, requires_grad=True)
    out = interpolate_features(xyz, centres, features)
    assert out.shape == (2, 20, 4)
    for b in range(2):
        for n in range(20):
            d = ((centres[b] - xyz[b, n]) ** 2).sum(-1).sqrt()
            order = d.argsort()[:3]
            w = 1 / (d[order] + 1e-8)
            assert torch.allclose(out[b, n], (w[:, None] * features[b, order]).sum(0) / w.sum(), atol=1e-12)
    out.sum().backward()
    assert torch.allclose(features.grad.sum(-1).sum(-1), torch.full((2,), 20.0 * 4, dtype=torch.float64))
    on_centre = interpolate_features(centres, centres, features)  # a point on a centre takes its features
    assert torch.allclose(on_centre, features, atol=1e-6)
    assert interpolate_features(xyz, centres[:, :2], features[:, :2]).shape == (2, 20, 4)  # k > G


def test_cml_loss_is_smooth_l1_with_a_detached_teacher():
    pred = torch.tensor([[0.0, 0.5, 3.0]], requires_grad=True)
    teacher = torch.tensor([[0.0, 0.0, 0.0]], requires_grad=True)
    loss = cml_loss(pred, teacher)
    assert loss.item() == pytest.approx((0 + 0.5 * 0.25 + 2.5) / 3)
    loss.backward()
    assert teacher.grad is None and pred.grad is not None


def test_random_group_mask_masks_exactly_round_ratio_and_is_seeded():
    for groups, ratio in ((128, 0.6), (64, 0.6), (10, 0.25), (7, 0.0), (7, 1.0)):
        mask = random_group_mask(5, groups, ratio, generator(13))
        assert mask.shape == (5, groups) and mask.dtype == torch.bool
        assert mask.sum(1).tolist() == [round(ratio * groups)] * 5
        assert torch.equal(mask, random_group_mask(5, groups, ratio, generator(13)))
    a, b = random_group_mask(4, 128, 0.6, generator(14)), random_group_mask(4, 128, 0.6, generator(15))
    assert not torch.equal(a, b) and not torch.equal(a[0], a[1])
    with pytest.raises(ValueError):
        random_group_mask(1, 8, 1.5)
    visible, masked = masked_group_indices(a)
    assert visible.shape == (4, 51) and masked.shape == (4, 77)
    for row in range(4):
        assert torch.equal(masked[row], a[row].nonzero().reshape(-1))
        assert torch.equal(visible[row], (~a[row]).nonzero().reshape(-1))
    with pytest.raises(ValueError):
        masked_group_indices(torch.tensor([[True, False], [True, True]]))


def test_place_loss_is_the_mean_distance_over_valid_slots():
    pred = torch.tensor([[[0.0, 0.0, 0.0], [1.0, 1.0, 1.0]], [[3.0, 4.0, 0.0], [9.0, 9.0, 9.0]]])
    target = torch.zeros(2, 2, 3)
    valid = torch.tensor([[True, False], [True, False]])
    assert place_loss(pred, target, valid).item() == pytest.approx((0.0 + 5.0) / 2)
    assert place_loss(pred, target, torch.zeros(2, 2, dtype=torch.bool)).item() == 0.0
