import pytest
import torch

from sugar_policy.model.config import TextConfig
from sugar_policy.model.text import MiniLMTextEncoder, TextEncoderError, build_text_encoder


@pytest.fixture(scope="module")
def minilm():
    return MiniLMTextEncoder()


def test_minilm_gives_per_token_states_with_a_padding_mask(minilm):
    tokens, padding = minilm.encode(["reach the red target", "pick up the maroon block and lift it up to the target"])
    assert tokens.shape[0] == 2 and tokens.shape[2] == 384 and tokens.dtype == torch.float32
    assert padding.shape == tokens.shape[:2] and padding.dtype == torch.bool
    short = int((~padding[0]).sum())
    assert 3 < short < int((~padding[1]).sum()) == tokens.shape[1]
    assert torch.all(tokens[0, short:] == 0) and not padding[0, :short].any()


def test_minilm_distinguishes_colours_and_caches_each_string(minilm):
    red, _ = minilm.encode(["reach the red target"])
    blue, _ = minilm.encode(["reach the blue target"])
    assert not torch.allclose(red, blue)
    assert "reach the red target" in minilm._cache
    again, _ = minilm.encode(["reach the red target"])
    assert torch.equal(red, again)


def test_missing_backends_and_weights_raise_clear_errors(tmp_path):
    with pytest.raises(ValueError, match="unknown text backend"):
        TextConfig(backend="bert")
    with pytest.raises(TextEncoderError, match="does not exist"):
        build_text_encoder(TextConfig("minilm", checkpoint=str(tmp_path / "nowhere")))
    with pytest.raises(TextEncoderError, match="model_name"):
        build_text_encoder(TextConfig("openclip"))
    with pytest.raises(TextEncoderError, match="open-clip-torch|checkpoint"):
        build_text_encoder(TextConfig("openclip", checkpoint=str(tmp_path / "missing.pt"), model_name="ViT-B-32",
                                      feature_dim=512))


def test_handed_over_states_are_served_without_building_an_encoder_and_a_miss_builds_one(monkeypatch, minilm):
    from sugar_policy.model import text

    handed = minilm.states(["reach the red target"])
    received, built = [], []

    def receive():
        received.append(True)
        return handed

    def build(config):
        built.append(config)
        return minilm

    monkeypatch.setattr(text, "build_text_encoder", build)
    encoder = text.HandedOverTextEncoder(TextConfig(), 384, receive)
    tokens, _ = encoder.encode(["reach the red target"])
    assert torch.equal(tokens[0], handed["reach the red target"]) and received == [True] and not built
    other, _ = encoder.encode(["reach the blue target"])
    assert len(built) == 1 and received == [True]  # received once; the miss built the encoder once
    assert torch.equal(other, minilm.encode(["reach the blue target"])[0])


def test_nothing_handed_over_builds_the_encoder_and_a_wrong_size_is_refused(monkeypatch, minilm):
    from sugar_policy.model import text

    monkeypatch.setattr(text, "build_text_encoder", lambda config: minilm)
    encoder = text.HandedOverTextEncoder(TextConfig(), 384, lambda: None)
    assert torch.equal(encoder.encode(["reach the red target"])[0], minilm.encode(["reach the red target"])[0])
    wrong = text.HandedOverTextEncoder(TextConfig(), 512, lambda: None)
    with pytest.raises(TextEncoderError, match="384-d tokens"):
        wrong.encode(["reach the red target"])
