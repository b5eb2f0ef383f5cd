"""The self-contained policy: saved-policy files, the run layout, the legacy format, acting on observations."""

import json
from dataclasses import replace

import numpy as np
import pytest
import torch

from sugar_envs.observation import ObservationConfig
from sugar_envs.options import EnvOptions
from sugar_policy.model.batch import PolicyBatch
from sugar_policy.model.config import ModelConfig, TextConfig
from sugar_policy.model.policy import SugarPolicy, policy_loss
from sugar_policy.model.pretrained import (
    POLICY_FILE,
    WEIGHTS_FILE,
    LegacyCheckpointError,
    RunLayout,
    convert_legacy,
    load_matching_parameters,
    write_checkpoint_dir,
)
from sugar_policy.model.processor import observation_sample

TINY = ModelConfig(num_points=64, num_groups=8, group_size=8, dim=32, depth=2, heads=2,
                   pointnet_widths=(8, 16, 32), drop_path=0.0, text_dim=12, max_text_tokens=8)
OPTIONS = EnvOptions(observation=ObservationConfig(num_points=300), robot_mesh="full")


class HashTextEncoder:
    """Deterministic per-string token states without a language model (feature size of TINY)."""

    feature_dim = TINY.text_dim

    def encode(self, texts, device="cpu"):
        tokens = torch.stack([torch.randn(3, self.feature_dim, generator=torch.Generator().manual_seed(len(t)))
                              for t in texts])
        return tokens.to(device), torch.zeros(len(texts), 3, dtype=torch.bool, device=device)


def tiny_policy(seed=0, **kwargs) -> SugarPolicy:
    torch.manual_seed(seed)
    policy = SugarPolicy(TINY, TextConfig(), OPTIONS, ("SugarReachTarget-v0",), **kwargs)
    policy.attach_text_encoder(HashTextEncoder())
    return policy.eval()


def observation(seed=0, points=300) -> dict:
    rng = np.random.default_rng(seed)
    cloud = np.concatenate([rng.uniform(-0.3, 0.3, (points, 3)), rng.uniform(0, 1, (points, 3))], 1)
    return {"pointcloud": cloud.astype(np.float32), "instance_id": np.ones(points, np.int32),
            "gripper_pose": np.array([0.1, 0, 0.3, 0, 1, 0, 0], np.float32),
            "gripper_open": np.array([1.0], np.float32), "keystep": np.array([0], np.int32),
            "instruction": "reach the red target"}


def test_save_and_load_give_the_same_policy_and_its_metadata(tmp_path):
    policy = tiny_policy(step=42)
    policy.save_pretrained(tmp_path / "p")
    assert sorted(p.name for p in (tmp_path / "p").iterdir()) == [WEIGHTS_FILE, POLICY_FILE]
    loaded = SugarPolicy.from_pretrained(tmp_path / "p")
    assert loaded.config == TINY and loaded.env_options == OPTIONS and loaded.tasks == ("SugarReachTarget-v0",)
    assert loaded.step == 42 and loaded.source == tmp_path / "p" and not loaded.training
    own, other = policy.state_dict(), loaded.state_dict()
    assert own.keys() == other.keys() and all(torch.equal(own[k], other[k]) for k in own)
    loaded.attach_text_encoder(HashTextEncoder())
    policy.reset(seed=5)
    loaded.reset(seed=5)
    assert np.array_equal(policy.select_action(observation()), loaded.select_action(observation()))


def test_a_run_directory_loads_its_latest_checkpoint(tmp_path):
    layout = RunLayout(tmp_path / "run")
    for step in (10, 20):
        directory = write_checkpoint_dir(layout.step_dir(step), tiny_policy(seed=step, step=step).save_pretrained)
        layout.mark_latest(directory)
    assert SugarPolicy.from_pretrained(layout.root).step == 20
    assert SugarPolicy.from_pretrained(layout.step_dir(10)).step == 10
    with pytest.raises(FileNotFoundError, match="no checkpoint yet"):
        SugarPolicy.from_pretrained(tmp_path)
    with pytest.raises(FileNotFoundError, match="no policy"):
        SugarPolicy.from_pretrained(tmp_path / "nowhere")


def test_select_action_takes_the_env_observation_and_is_repeatable_per_episode_seed():
    policy = tiny_policy()
    policy.reset(seed=3)
    first = policy.select_action(observation())
    assert first.shape == (8,) and first.dtype == np.float32 and np.isclose(np.linalg.norm(first[3:7]), 1)
    assert first[7] in (0.0, 1.0)
    policy.reset(seed=3)
    assert np.array_equal(policy.select_action(observation()), first)
    policy.reset(seed=4)  # another re-sampling of the 300 points to 64
    assert not np.array_equal(policy.select_action(observation()), first)
    with pytest.raises(ValueError, match="lacks"):
        policy.select_action({"pointcloud": observation()["pointcloud"]})


def test_the_processor_normalises_and_groups_like_training():
    sample = observation_sample(observation(), TINY, np.random.default_rng(0))
    batch = PolicyBatch.collate([sample])
    assert batch.points.shape == (1, 64, 6) and batch.centre_idx.shape == (1, 8)
    assert batch.group_idx.shape == (1, 8, 8) and batch.points[..., :3].norm(dim=-1).max() <= 1 + 1e-6
    assert batch.prev_action.shape == (1, 8) and batch.step.tolist() == [0]
    with pytest.raises(ValueError, match="centre must have shape"):
        PolicyBatch(points=batch.points, centre=torch.zeros(2, 3), radius=batch.radius,
                    prev_action=batch.prev_action, step=batch.step, instruction=["x"])


def legacy_run(tmp_path, policy: SugarPolicy):
    """A run in the layout before saved policies: config.json + checkpoints/last.pt holding a pickled dict."""
    run = tmp_path / "legacy"
    (run / "checkpoints").mkdir(parents=True)
    train = {"tasks": ["SugarReachTarget-v0"], "out": str(run), "text_backend": "minilm", "text_checkpoint": None,
             "text_model_name": None, "text_feature_dim": None}
    env_options = {"observation": OPTIONS.observation.to_dict(), "robot_mesh": "full"}
    torch.save({"model": policy.state_dict(), "step": 7, "train_config": train,
                "model_config": TINY.to_dict(), "env_options": env_options}, run / "checkpoints" / "last.pt")
    (run / "config.json").write_text(json.dumps({"train": train, "model": TINY.to_dict(),
                                                 "env_options": env_options}))
    return run


def test_a_checkpoint_of_the_earlier_layout_says_how_to_convert_it_and_converts(tmp_path):
    policy = tiny_policy()
    run = legacy_run(tmp_path, policy)
    for path in (run, run / "checkpoints" / "last.pt"):
        with pytest.raises(LegacyCheckpointError, match="sugar-bc convert"):
            SugarPolicy.from_pretrained(path)
    converted = SugarPolicy.from_pretrained(convert_legacy(run, tmp_path / "converted"))
    assert converted.step == 7 and converted.env_options == OPTIONS and converted.config == TINY
    assert all(torch.equal(v, converted.state_dict()[k]) for k, v in policy.state_dict().items())


def test_init_loads_parameters_by_name_and_shape_from_a_saved_policy(tmp_path):
    tiny_policy(seed=1).save_pretrained(tmp_path / "source")
    target = tiny_policy(seed=2)
    report = load_matching_parameters(target, tmp_path / "source")
    assert report["shape_mismatch"] == [] and report["not_in_checkpoint"] == [] and report["loaded"]
    assert torch.equal(target.act_token, SugarPolicy.from_pretrained(tmp_path / "source").act_token)
    wider = SugarPolicy(ModelConfig(**{**TINY.to_dict(), "pointnet_widths": (8, 16, 24)}))
    report = load_matching_parameters(wider, tmp_path / "source")
    assert "encoder.tokenizer.local_part.weight" in report["shape_mismatch"]
    assert "encoder.blocks.0.attn.q.weight" in report["loaded"]


def test_init_leaves_skipped_parts_fresh_and_reports_them(tmp_path):
    tiny_policy(seed=1).save_pretrained(tmp_path / "source")
    source = SugarPolicy.from_pretrained(tmp_path / "source")
    target = tiny_policy(seed=2)
    fresh = {k: v.clone() for k, v in target.state_dict().items()}
    report = load_matching_parameters(target, tmp_path / "source", skip=("decoder", "encoder.tokenizer"))
    assert report["skipped"] and all(k.startswith(("decoder.", "encoder.tokenizer.")) for k in report["skipped"])
    assert not any(k.startswith(("decoder.", "encoder.tokenizer.")) for k in report["loaded"])
    state = target.state_dict()
    assert torch.equal(state["decoder.cross_blocks.0.attn.q.weight"], fresh["decoder.cross_blocks.0.attn.q.weight"])
    assert torch.equal(state["encoder.blocks.0.attn.q.weight"], source.state_dict()["encoder.blocks.0.attn.q.weight"])
    # the decoder's final norm is the encoder's: skipping the decoder keeps it fresh, and it is not reported loaded
    # under its other name, nor missing from the checkpoint
    without_decoder = tiny_policy(seed=2)
    report = load_matching_parameters(without_decoder, tmp_path / "source", skip=("decoder",))
    assert "decoder.norm.weight" in report["skipped"] and "encoder.norm.weight" not in report["loaded"]
    assert "decoder.norm.weight" not in report["not_in_checkpoint"] and report["not_in_checkpoint"] == []
    assert torch.equal(without_decoder.decoder.norm.weight, fresh["decoder.norm.weight"])
    # a prefix is a whole dotted part: "encoder.block" skips nothing
    assert load_matching_parameters(tiny_policy(seed=2), tmp_path / "source", skip=("encoder.block",))["skipped"] == []


def test_the_shared_final_norm_can_be_skipped_under_either_name():
    from sugar_policy.bc.train import check_init_skip
    from sugar_policy.model.config import PRESETS
    from sugar_policy.model.pretrained import weight_names

    names = weight_names("sugar-cpu")
    assert "encoder.norm.weight" in names and "decoder.norm.weight" in names
    for prefix in ("encoder.norm", "decoder.norm"):
        check_init_skip("sugar-cpu", (prefix,))
        torch.manual_seed(0)
        policy = SugarPolicy(replace(PRESETS["cpu"], text_dim=384), TextConfig(), EnvOptions(),
                             ("SugarReachTarget-v0",))
        report = load_matching_parameters(policy, "sugar-cpu", skip=(prefix,))
        assert torch.equal(policy.encoder.norm.weight, torch.ones_like(policy.encoder.norm.weight))  # fresh
        assert policy.decoder.norm is policy.encoder.norm and "encoder.tokenizer.stage1.0.weight" in report["loaded"]
    with pytest.raises(ValueError, match="match no tensor"):
        check_init_skip("sugar-cpu", ("encoder.normal",))


def test_a_side_tokenizer_starts_silent_on_loaded_weights_and_then_learns(tmp_path):
    tiny_policy(seed=1).save_pretrained(tmp_path / "source")
    source = SugarPolicy.from_pretrained(tmp_path / "source")
    source.attach_text_encoder(HashTextEncoder())
    torch.manual_seed(2)
    sided = SugarPolicy(replace(TINY, side_tokenizer=True), TextConfig(), OPTIONS, ("SugarReachTarget-v0",))
    sided.attach_text_encoder(HashTextEncoder())
    report = load_matching_parameters(sided, tmp_path / "source")
    side = sorted(k for k in sided.state_dict() if k.startswith("encoder.side_tokenizer."))
    assert side and report["not_in_checkpoint"] == side and report["shape_mismatch"] == []
    batch = PolicyBatch.collate([observation_sample(observation(seed), TINY, np.random.default_rng(seed))
                                 for seed in range(4)])
    sided.eval()
    assert torch.equal(sided(batch).action(), source.eval()(batch).action())  # the side branch adds nothing yet
    # it gets gradients through its zeroed output layer, and a step makes it add something
    sided.train()
    optimiser = torch.optim.SGD(sided.parameters(), lr=0.1)
    policy_loss(sided(batch), torch.rand(4, 8)).total.backward()
    assert sided.encoder.side_tokenizer.stage2[-1].weight.grad.abs().sum() > 0
    optimiser.step()
    sided.eval()
    assert not torch.allclose(sided(batch).position, source(batch).position)
    # saved and loaded again, the policy keeps its side branch
    sided.save_pretrained(tmp_path / "sided")
    again = SugarPolicy.from_pretrained(tmp_path / "sided")
    assert again.config.side_tokenizer and torch.equal(again.encoder.side_tokenizer.stage2[-1].weight,
                                                       sided.encoder.side_tokenizer.stage2[-1].weight)


def test_the_action_head_can_start_as_the_pretrainings_place_head(tmp_path):
    from sugar_policy.model.policy import OFFSET_ROWS
    from sugar_policy.model.pretrained import load_place_head
    from sugar_policy.pretrain.model import PretrainHeadsConfig, SugarPretrainModel
    from sugar_policy.pretrain.run import load_pretrained_model, save_pretrained_model

    torch.manual_seed(3)
    for name in ("places", "no-places"):
        (tmp_path / name).mkdir()
    save_pretrained_model(SugarPretrainModel(TINY, PretrainHeadsConfig(place=True)), tmp_path / "places", 5,
                          TextConfig())
    source = load_pretrained_model(tmp_path / "places")
    policy = tiny_policy(seed=2)
    fresh = {k: v.clone() for k, v in policy.state_dict().items()}
    written = load_place_head(policy, tmp_path / "places")
    assert "act_token" in written
    assert torch.equal(policy.act_token, source.place_token)
    assert torch.equal(policy.prompt_pos[:, :1], source.place_pos)
    assert torch.equal(policy.prompt_pos[:, 1:], fresh["prompt_pos"][:, 1:])  # [pact] and step keep theirs
    assert torch.equal(policy.head[0].weight, source.place_offset[0].weight)
    assert torch.equal(policy.head[2].weight[OFFSET_ROWS], source.place_offset[2].weight)
    assert torch.equal(policy.head[2].bias[OFFSET_ROWS], source.place_offset[2].bias)
    # rotation and openness rows start fresh
    assert torch.equal(policy.head[2].weight[:5], fresh["head.2.weight"][:5])
    # the same head on the same inputs gives the place head's offset
    inputs = torch.randn(4, 2 * TINY.dim)
    assert torch.allclose(policy.head(inputs)[:, OFFSET_ROWS], source.place_offset(inputs))

    save_pretrained_model(SugarPretrainModel(TINY), tmp_path / "no-places", 5, TextConfig())
    with pytest.raises(ValueError, match="no place head"):
        load_place_head(tiny_policy(), tmp_path / "no-places")
    narrower = SugarPolicy(replace(TINY, dim=16, heads=2))
    before = {k: v.clone() for k, v in narrower.state_dict().items()}
    with pytest.raises(ValueError, match="shape"):
        load_place_head(narrower, tmp_path / "places")
    assert all(torch.equal(v, before[k]) for k, v in narrower.state_dict().items())  # nothing half-written
