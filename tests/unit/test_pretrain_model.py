"""The pre-training network: head shapes, masked groups that never reach the encoder, policy-compatible names, and
an overfit of one tiny batch that drives every task's loss down."""

import pytest
import torch

from sugar_policy.model.config import ModelConfig
from sugar_policy.model.policy import SugarPolicy
from sugar_policy.pretrain import losses
from sugar_policy.pretrain.losses import interpolate_features
from sugar_policy.pretrain.model import PretrainHeadsConfig, SugarPretrainModel, snap_to_instances

TINY = ModelConfig(num_points=128, num_groups=16, group_size=8, dim=32, depth=2, heads=2,
                   pointnet_widths=(16, 16, 32), drop_path=0.0, text_dim=12, max_text_tokens=6)
HEADS = PretrainHeadsConfig(mpm_depth=1, num_queries=4, text_teacher_dim=10, image_teacher_dim=7, place=True)


def disjoint_groups(batch):
    """Groups that share no point: group g holds points g*S .. (g+1)*S - 1, centred on its first point."""
    g, s = TINY.num_groups, TINY.group_size
    group_idx = torch.arange(g * s).view(1, g, s).expand(batch, -1, -1)
    return group_idx[..., 0].contiguous(), group_idx.contiguous()


def test_heads_give_their_shapes():
    torch.manual_seed(0)
    model = SugarPretrainModel(TINY, HEADS)
    points = torch.randn(2, TINY.num_points, 6)
    mask = losses.random_group_mask(2, TINY.num_groups, 0.6, torch.Generator().manual_seed(0))
    masked, visible = model.masked_points(points, mask)
    assert masked.pred.shape == masked.target.shape == (2, 10, TINY.group_size, 6)
    image, text = model.cross_modal(visible)
    assert image.shape == (2, 7) and text.shape == (2, 10)
    encoding = model.encode(points)
    features = model.point_features(points, encoding)
    assert features.shape == (2, TINY.num_points, TINY.dim)
    grasp = model.grasps(features)
    assert grasp.logit.shape == (2, 128) and grasp.offset.shape == (2, 128, 3) and grasp.rot6d.shape == (2, 128, 6)
    instances = model.instances(encoding, features)
    assert instances.mask_logits.shape == (2, 4, 128) and instances.objectness_logits.shape == (2, 4)
    assert instances.features.shape == (2, 4, 10)
    text = torch.randn(2, 3, 5, 12)
    logits = model.ground(encoding, features, text, torch.zeros(2, 3, 5, dtype=torch.bool))
    assert logits.shape == (2, 3, 128)
    one = model.ground(encoding, features, text[:, 1:2], torch.zeros(2, 1, 5, dtype=torch.bool))
    torch.testing.assert_close(one[:, 0], logits[:, 1])  # the expressions of a cloud do not see each other
    places = model.locate(encoding, text, torch.zeros(2, 3, 5, dtype=torch.bool))
    assert places.shape == (2, 3, 3)
    one = model.locate(encoding, text[:, 2:], torch.zeros(2, 1, 5, dtype=torch.bool))
    torch.testing.assert_close(one[:, 0], places[:, 2])
    without = SugarPretrainModel(TINY, PretrainHeadsConfig(num_queries=4, text_teacher_dim=10))
    assert not any(name.startswith("place_") for name in without.state_dict())
    assert SugarPretrainModel(TINY, PretrainHeadsConfig(num_queries=4, text_teacher_dim=10)).cross_modal(
        visible)[0] is None


def test_the_point_refinement_starts_as_plain_interpolation_and_reads_each_points_colour():
    torch.manual_seed(2)
    model = SugarPretrainModel(TINY, PretrainHeadsConfig(num_queries=4, text_teacher_dim=10, point_refine=True))
    points = torch.randn(1, TINY.num_points, 6)
    encoding = model.encode(points)
    plain = interpolate_features(points[..., :3], encoding.centres, encoding.features)
    torch.testing.assert_close(model.point_features(points, encoding), plain)
    torch.nn.init.normal_(model.point_refine[-1].weight)  # as after training: the refinement contributes
    recoloured = points.clone()
    recoloured[0, 5, 3:] = -recoloured[0, 5, 3:]
    moved = (model.point_features(recoloured, encoding) - model.point_features(points, encoding)).abs().sum(-1)
    assert moved[0, 5] > 0 and torch.count_nonzero(moved) == 1  # only the repainted point's feature changes
    assert SugarPretrainModel(TINY, PretrainHeadsConfig(num_queries=4, text_teacher_dim=10)).point_refine is None
    with pytest.raises(ValueError, match="point_refine"):
        PretrainHeadsConfig(point_refine=1)


def test_a_masked_group_never_reaches_the_visible_encoding():
    torch.manual_seed(1)
    model = SugarPretrainModel(TINY, HEADS).eval()
    points = torch.randn(1, TINY.num_points, 6)
    centre_idx, group_idx = disjoint_groups(1)
    mask = torch.zeros(1, TINY.num_groups, dtype=torch.bool)
    mask[0, [1, 4, 5, 9]] = True
    changed = points.clone()
    for g in (1, 4, 5, 9):
        changed[0, g * TINY.group_size:(g + 1) * TINY.group_size] += torch.randn(TINY.group_size, 6)
    first, first_visible = model.masked_points(points, mask, centre_idx, group_idx)
    second, second_visible = model.masked_points(changed, mask, centre_idx, group_idx)
    assert torch.equal(first_visible.features, second_visible.features)
    assert not torch.equal(first.target, second.target)
    assert first_visible.features.shape[1] == TINY.num_groups - 4
    # and the visible ones do reach it
    changed_visible = points.clone()
    changed_visible[0, 0:TINY.group_size] += 1.0
    assert not torch.equal(model.masked_points(changed_visible, mask, centre_idx, group_idx)[1].features,
                           first_visible.features)


def test_shared_weights_have_the_policy_names_and_shapes():
    pretrain = SugarPretrainModel(TINY, HEADS).state_dict()
    policy = SugarPolicy(TINY).state_dict()
    shared = [k for k in policy if k.startswith(("encoder.", "decoder.", "text_proj.", "text_pos"))]
    assert shared and all(k in pretrain and pretrain[k].shape == policy[k].shape for k in shared)


def tiny_batch(generator):
    """Two objects (instances 1 and 2) as blobs above a table plane (instance 0); object 1's points have grasps."""
    b, n = 2, TINY.num_points
    points = torch.rand(b, n, 6, generator=generator) * 2 - 1
    instance_id = torch.zeros(b, n, dtype=torch.long)
    instance_id[:, :48], instance_id[:, 48:96] = 1, 2
    points[:, :48, :3] = points[:, :48, :3] * 0.2 + torch.tensor([-0.5, 0.0, 0.2])
    points[:, 48:96, :3] = points[:, 48:96, :3] * 0.2 + torch.tensor([0.5, 0.0, 0.2])
    points[:, 96:, 2] = -0.5
    grasp_valid = torch.zeros(b, n, dtype=torch.bool)
    grasp_valid[:, :48] = True
    pose = torch.eye(4).repeat(b, n, 1, 1)
    pose[..., :3, 3] = points[..., :3] + 0.05
    return {"points": points, "instance_id": instance_id, "grasp_valid": grasp_valid, "grasp_pose": pose,
            "text": torch.randn(b, 4, 12, generator=generator), "text_padding": torch.zeros(b, 4, dtype=torch.bool),
            "ref_target": instance_id == 2, "place_target": torch.tensor([[[0.5, 0.45, 0.2]]]).expand(b, 1, 3),
            "txt_teacher": torch.randn(b, 10, generator=generator),
            "img_teacher": torch.randn(b, 7, generator=generator),
            "instance_features": [torch.randn(3, 10, generator=generator) for _ in range(b)]}


def task_losses(model, batch, mask):
    centre_idx, group_idx = disjoint_groups(2)
    points = batch["points"]
    masked, visible = model.masked_points(points, mask, centre_idx, group_idx)
    image, text = model.cross_modal(visible)
    encoding = model.encode(points, centre_idx, group_idx)
    features = model.point_features(points, encoding)
    grasp = model.grasps(features)
    grasp_terms = losses.grasp_loss(grasp.logit, grasp.offset, grasp.rot6d, points[..., :3], batch["grasp_valid"],
                                    batch["grasp_pose"])
    instances = model.instances(encoding, features)
    gt_masks, _ = losses.instance_targets(batch["instance_id"], min_points=32, keep_plane=True)
    matches = losses.match_instances(instances.mask_logits, instances.objectness_logits, instances.features, gt_masks,
                                     batch["instance_features"])
    ins = losses.instance_losses(instances.mask_logits, instances.objectness_logits, instances.features, gt_masks,
                                 batch["instance_features"], matches)
    ground = losses.grounding_loss(model.ground(encoding, features, batch["text"][:, None],
                                                batch["text_padding"][:, None])[:, 0], batch["ref_target"])
    place = model.locate(encoding, batch["text"][:, None], batch["text_padding"][:, None])
    return {
        "pla": losses.place_loss(place, batch["place_target"], torch.ones(2, 1, dtype=torch.bool)),
        "mpm": losses.chamfer_with_colour(masked.pred, masked.target)[0],
        "cml": losses.cml_loss(text, batch["txt_teacher"]) + losses.cml_loss(image, batch["img_teacher"]),
        "gps": grasp_terms["bce"] + grasp_terms["pose"],
        "ins": ins["mask_bce"] + ins["mask_dice"] + ins["objectness"] + ins["feature"],
        "reg": ground["bce"] + ground["dice"],
    }


def test_one_tiny_batch_is_overfitted_on_every_task():
    torch.manual_seed(0)
    generator = torch.Generator().manual_seed(0)
    model = SugarPretrainModel(TINY, HEADS)
    batch = tiny_batch(generator)
    mask = losses.random_group_mask(2, TINY.num_groups, 0.6, generator)
    optimiser = torch.optim.AdamW(model.parameters(), lr=3e-3)
    first = None
    for _ in range(150):
        terms = task_losses(model, batch, mask)
        if first is None:
            first = {k: float(v.detach()) for k, v in terms.items()}
        optimiser.zero_grad()
        sum(terms.values()).backward()
        optimiser.step()
    last = {k: float(v.detach()) for k, v in task_losses(model, batch, mask).items()}
    for task in first:
        assert last[task] < 0.5 * first[task], (task, first[task], last[task])


def test_a_grounding_mask_snaps_to_the_instance_mask_that_overlaps_it_most():
    def logits(rows, n=6):
        out = torch.full((len(rows), n), -1.0)
        for r, points in enumerate(rows):
            out[r, list(points)] = 1.0
        return out

    queries = torch.stack([logits([{0, 1, 2}, {3, 4}, set()]), logits([{0}, set(), set()])])  # B=2, Q=3, N=6
    ground = torch.stack([logits([{0, 1, 5}, {4}]), logits([{5}, {0, 1}])])  # B=2, E=2
    snapped = snap_to_instances(ground, queries)
    assert snapped.shape == (2, 2, 6) and snapped.dtype == torch.bool
    # IoU 2/4 with {0, 1, 2} beats 0 with {3, 4}; {4}: 1/2 with {3, 4}
    assert snapped[0, 0].nonzero().flatten().tolist() == [0, 1, 2]
    assert snapped[0, 1].nonzero().flatten().tolist() == [3, 4]
    assert snapped[1, 0].nonzero().flatten().tolist() == [5]  # no query overlaps it: kept
    assert snapped[1, 1].nonzero().flatten().tolist() == [0]  # the only overlapping query, though smaller
