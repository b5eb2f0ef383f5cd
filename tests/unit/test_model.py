import dataclasses
from dataclasses import replace

import numpy as np
import pytest
import torch
from transforms3d.euler import quat2euler

from sugar_policy.model.batch import PolicyBatch
from sugar_policy.model.config import PRESETS, ModelConfig
from sugar_policy.model.grouping import (
    farthest_point_sample,
    farthest_point_sample_numpy,
    group_cloud,
    group_cloud_torch,
    knn_indices,
)
from sugar_policy.model.policy import (
    PolicyOutput,
    SugarPolicy,
    count_parameters,
    policy_loss,
    quat_multiply,
    quat_to_euler,
)

TINY = ModelConfig(num_points=256, num_groups=32, group_size=16, dim=64, depth=3, heads=4,
                   pointnet_widths=(16, 32, 64), drop_path=0.0, text_dim=24, max_text_tokens=16)


def brute_force_fps(xyz, count):
    chosen = [0]
    while len(chosen) < count:
        best, best_distance = None, -1.0
        for i in range(len(xyz)):
            distance = min(float(np.sum((xyz[i] - xyz[j]) ** 2)) for j in chosen)
            if distance > best_distance:
                best, best_distance = i, distance
        chosen.append(best)
    return np.array(chosen)


def test_fps_matches_brute_force_and_torch():
    xyz = np.random.default_rng(0).normal(size=(120, 3))
    reference = brute_force_fps(xyz, 12)
    assert np.array_equal(farthest_point_sample(xyz, 12), reference)  # fpsample where installed
    assert np.array_equal(farthest_point_sample_numpy(xyz, 12), reference)
    torch_result = group_cloud_torch(torch.from_numpy(xyz)[None].float(), 12, 4)[0][0].numpy()
    assert np.array_equal(torch_result, reference)
    with pytest.raises(ValueError, match="cannot sample"):
        farthest_point_sample(xyz, 121)


def test_knn_matches_brute_force():
    rng = np.random.default_rng(1)
    xyz, queries = rng.normal(size=(200, 3)), rng.normal(size=(10, 3))
    reference = np.argsort(((queries[:, None] - xyz[None]) ** 2).sum(-1), axis=1)[:, :8]
    assert np.array_equal(knn_indices(xyz, queries, 8), reference)
    centres, members = group_cloud(xyz, 10, 8)
    t_centres, t_members = group_cloud_torch(torch.from_numpy(xyz)[None].float(), 10, 8)
    assert np.array_equal(t_centres[0].numpy(), centres)
    assert all(set(a) == set(b) for a, b in zip(t_members[0].numpy(), members, strict=True))


def inputs(config, batch=2, text_tokens=5, seed=0):
    g = torch.Generator().manual_seed(seed)
    points = torch.rand(batch, config.num_points, 6, generator=g) * 2 - 1
    return PolicyBatch(points=points, prev_action=torch.randn(batch, 8, generator=g), centre=torch.zeros(batch, 3),
                       radius=torch.ones(batch), step=torch.tensor([0, 3][:batch]), instruction=["reach"] * batch,
                       text=torch.randn(batch, text_tokens, config.text_dim, generator=g),
                       text_padding=torch.zeros(batch, text_tokens, dtype=torch.bool))


@pytest.fixture
def policy():
    torch.manual_seed(0)
    return SugarPolicy(TINY).eval()


def test_forward_shapes_follow_the_docstrings(policy):
    out = policy(inputs(TINY))
    assert isinstance(out, PolicyOutput)
    assert out.position.shape == (2, 3) and out.quaternion.shape == (2, 4) and out.open_logit.shape == (2,)
    assert out.heatmap.shape == (2, TINY.num_groups)
    assert torch.allclose(out.quaternion.norm(dim=1), torch.ones(2))
    assert torch.allclose(out.heatmap.sum(1), torch.ones(2))
    assert out.action().shape == (2, 8)


def test_encoding_is_invariant_to_point_order(policy):
    batch = inputs(TINY, batch=1)
    centres, members = group_cloud_torch(batch.points[..., :3], TINY.num_groups, TINY.group_size)
    reference = policy(replace(batch, centre_idx=centres, group_idx=members))
    perm = torch.randperm(TINY.num_points)
    inverse = torch.argsort(perm)
    # the same groups expressed in the new point order, with the groups and each group's members reordered
    group_order = torch.randperm(TINY.num_groups)
    out = policy(replace(batch, points=batch.points[:, perm], centre_idx=inverse[centres][:, group_order],
                         group_idx=inverse[members][:, group_order][..., torch.randperm(TINY.group_size)]))
    assert torch.allclose(out.position, reference.position, atol=1e-5)
    assert torch.allclose(out.quaternion, reference.quaternion, atol=1e-5)
    assert torch.allclose(out.heatmap, reference.heatmap[:, group_order], atol=1e-6)


def test_masked_padding_tokens_have_no_effect(policy):
    batch = inputs(TINY, text_tokens=5)
    reference = policy(batch)
    padded_text = torch.cat([batch.text, 100 * torch.randn(2, 4, TINY.text_dim)], dim=1)
    padding = torch.cat([batch.text_padding, torch.ones(2, 4, dtype=torch.bool)], dim=1)
    out = policy(replace(batch, text=padded_text, text_padding=padding))
    assert torch.allclose(out.position, reference.position, atol=1e-5)
    assert torch.allclose(out.open_logit, reference.open_logit, atol=1e-5)
    unmasked = policy(replace(batch, text=padded_text, text_padding=torch.zeros_like(padding)))
    assert not torch.allclose(unmasked.position, reference.position, atol=1e-4)


def test_decoder_layer_l_attends_to_encoder_layer_l(policy):
    batch = inputs(TINY)
    encoding = policy.encoder(batch.points)
    tokens, positions, padding = policy.prompts(batch.prev_action, batch.centre, batch.radius, batch.step,
                                                batch.text, batch.text_padding)
    _, reference = policy.decoder(tokens, positions, encoding, padding, return_layers=True)
    for changed in range(TINY.depth):
        layers = list(encoding.layers)
        layers[changed] = torch.randn_like(layers[changed])
        _, outputs = policy.decoder(tokens, positions, dataclasses.replace(encoding, layers=layers), padding,
                                    return_layers=True)
        for layer in range(TINY.depth):
            same = torch.allclose(outputs[layer], reference[layer], atol=1e-6)
            assert same == (layer < changed), (changed, layer)


def test_paper_preset_parameter_count_matches_the_paper():
    policy = SugarPolicy(PRESETS["paper"])
    total = count_parameters(policy)
    assert abs(total - 65.0e6) / 65.0e6 < 0.03 and abs(total - 65.4e6) / 65.4e6 < 0.03, total
    encoder = count_parameters(policy.encoder)
    decoder = count_parameters(policy.decoder) - count_parameters(policy.encoder.norm)  # the norm is shared
    assert abs(encoder - 21.8e6) / 21.8e6 < 0.03, encoder
    assert abs(decoder - 42.6e6) / 42.6e6 < 0.03, decoder
    assert count_parameters(SugarPolicy(PRESETS["cpu"])) < 5e6


def test_config_validation_names_the_bad_field():
    with pytest.raises(ValueError, match="unknown model config key"):
        ModelConfig.from_dict({"dims": 3})
    with pytest.raises(ValueError, match="divisible by heads"):
        ModelConfig(dim=100, heads=6)
    with pytest.raises(ValueError, match="num_groups"):
        ModelConfig(num_points=64, num_groups=128)
    assert ModelConfig.from_dict(PRESETS["cpu"].to_dict()) == PRESETS["cpu"]


def test_loss_is_sign_invariant_and_zero_at_the_target():
    target = torch.tensor([[0.1, 0.2, 0.3, 0.0, 1.0, 0.0, 0.0, 1.0]])
    exact = PolicyOutput(position=target[:, :3], quaternion=target[:, 3:7], open_logit=torch.tensor([20.0]),
                         heatmap=torch.ones(1, 1))
    flipped = dataclasses.replace(exact, quaternion=-target[:, 3:7])
    assert policy_loss(exact, target).total < 1e-6
    assert torch.isclose(policy_loss(exact, target).rotation, policy_loss(flipped, target).rotation)
    off = dataclasses.replace(exact, position=target[:, :3] + 0.1)
    assert torch.isclose(policy_loss(off, target).position, torch.tensor(0.01))


def test_offset_penalty_adds_its_weight_times_the_mean_squared_offset():
    target = torch.tensor([[0.1, 0.2, 0.3, 0.0, 1.0, 0.0, 0.0, 1.0]] * 2)
    output = PolicyOutput(position=target[:, :3], quaternion=target[:, 3:7], open_logit=torch.tensor([20.0, 20.0]),
                          heatmap=torch.ones(2, 1), offset=torch.tensor([[0.3, 0.0, 0.4], [0.0, 0.0, 0.0]]))
    plain, penalised = policy_loss(output, target), policy_loss(output, target, offset_penalty=0.5)
    assert torch.isclose(plain.offset, torch.tensor(0.125))  # (0.25 + 0) / 2
    assert torch.isclose(penalised.total - plain.total, torch.tensor(0.0625))


def test_quat_to_euler_matches_transforms3d():
    rng = np.random.default_rng(0)
    for _ in range(5):
        q = rng.normal(size=4)
        q /= np.linalg.norm(q)
        assert np.allclose(quat_to_euler(torch.tensor(q)).numpy(), quat2euler(q, "sxyz"), atol=1e-6)


def test_tiny_policy_overfits_a_handful_of_keysteps():
    torch.manual_seed(0)
    policy = SugarPolicy(TINY)
    batch = inputs(TINY, batch=2)
    target = torch.tensor([[0.3, -0.2, 0.1, 0, 1, 0, 0, 1.0], [-0.4, 0.5, 0.2, 0.5, 0.5, 0.5, 0.5, 0.0]])
    optimizer = torch.optim.AdamW(policy.parameters(), lr=2e-3)
    first = None
    for _ in range(150):
        loss = policy_loss(policy(batch), target)
        optimizer.zero_grad()
        loss.total.backward()
        optimizer.step()
        first = first if first is not None else loss.total.item()
    policy.eval()
    out = policy(batch)
    assert loss.total.item() < 0.05 * first
    assert (out.position - target[:, :3]).norm(dim=1).max() < 0.05
    assert ((out.open_logit > 0).float() == target[:, 7]).all()


def test_quat_multiply_composes_rotations_as_transforms3d_does():
    from transforms3d.quaternions import qmult

    rng = np.random.default_rng(1)
    a, b = rng.normal(size=(2, 5, 4))
    ours = quat_multiply(torch.tensor(a), torch.tensor(b)).numpy()
    assert np.allclose(ours, np.stack([qmult(x, y) for x, y in zip(a, b, strict=True)]), atol=1e-12)


def test_a_relative_rotation_head_keeps_the_gripper_orientation_at_output_zero_and_turns_from_it():
    torch.manual_seed(0)
    relative = SugarPolicy(replace(TINY, relative_rotation=True)).eval()
    batch = inputs(TINY)
    current = torch.nn.functional.normalize(batch.prev_action[:, 3:7], dim=1)
    last = relative.head[-1]
    with torch.no_grad():
        last.weight.zero_(), last.bias.zero_()
    assert torch.allclose(relative(batch).quaternion, current, atol=1e-6)
    with torch.no_grad():
        last.bias[:4] = torch.tensor([0.0, 0.0, 0.0, 1.0])  # + identity: a quarter turn about the tool's z
    quarter = torch.tensor([np.cos(np.pi / 4), 0.0, 0.0, np.sin(np.pi / 4)], dtype=torch.float32)
    expected = quat_multiply(current, quarter.expand(2, 4))
    assert torch.allclose(relative(batch).quaternion, expected, atol=1e-6)
    # the same weights without the option predict the head's own quaternion, whatever the gripper holds
    absolute = SugarPolicy(TINY).eval()
    absolute.load_state_dict(relative.state_dict())
    assert torch.allclose(absolute(batch).quaternion, torch.tensor([[0.0, 0.0, 0.0, 1.0]] * 2), atol=1e-6)
    assert ModelConfig.from_dict(replace(TINY, relative_rotation=True).to_dict()).relative_rotation
    with pytest.raises(ValueError, match="relative_rotation must be a bool"):
        replace(TINY, relative_rotation=1)
