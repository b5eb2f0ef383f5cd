"""The shipped pre-trained checkpoint: its weights' hash is the one its provenance records, it is at most 10 MB,
the provenance names its commands, corpus, steps, commit and evaluation, and it loads into the ``cpu`` policy by
name and shape (the encoder, decoder and text projection) and as a pre-training model by name."""

import json

import pytest
import torch

from sugar_envs.options import EnvOptions
from sugar_policy.model.config import PRESETS, TextConfig
from sugar_policy.model.policy import SugarPolicy
from sugar_policy.model.pretrained import load_matching_parameters
from sugar_policy.pretrain.run import load_pretrained_model
from sugar_policy.pretrain.shipped import SHIPPED, provenance, sha256_of, shipped_dir


@pytest.mark.parametrize("name", sorted(SHIPPED))
def test_the_weights_match_their_provenance(name):
    directory = shipped_dir(name)
    record = provenance(name)
    weights = directory / "model.safetensors"
    assert sha256_of(weights) == record["sha256"]
    assert weights.stat().st_size == record["bytes"] <= 10 * 1024 * 1024
    assert record["commands"] and record["commit"] and record["steps"] > 0
    assert {"single", "multi"} <= set(record["corpus"])
    for task in ("recognition", "grounding", "instances", "grasps"):
        assert record["evaluation"][task], task
    assert json.loads((directory / "pretrained.json").read_text())["step"] == record["steps"]


@pytest.mark.parametrize("name", sorted(SHIPPED))
def test_it_loads_into_the_cpu_policy(name):
    policy = SugarPolicy(PRESETS["cpu"], TextConfig(), EnvOptions(), ("SugarReachTarget-v0",))
    report = load_matching_parameters(policy, name)
    assert not report["shape_mismatch"]
    loaded = set(report["loaded"])
    encoder_decoder = {k for k in policy.state_dict() if k.split(".")[0] in ("encoder", "decoder", "text_proj",
                                                                               "text_pos")}
    assert encoder_decoder <= loaded
    model = load_pretrained_model(name)
    assert model.step == provenance(name)["steps"]
    for key in ("encoder.blocks.0.attn.q.weight", "text_proj.weight"):
        assert torch.equal(policy.state_dict()[key], model.state_dict()[key])
