"""Typed configuration of the SUGAR policy: the point-cloud transformer (``ModelConfig``, presets) and its frozen
text encoder (``TextConfig``)."""

from __future__ import annotations

from dataclasses import asdict, dataclass

from sugar_policy.strict import reject_unknown_keys


@dataclass(frozen=True)
class ModelConfig:
    """Sizes of the point tokenizer, encoder and layer-aligned prompt decoder."""

    num_points: int = 4096
    """Points per input cloud N."""
    num_groups: int = 256
    """Farthest-point-sampled group centres Ne (one token each)."""
    group_size: int = 32
    """Nearest neighbours S per group."""
    dim: int = 384
    """Token width d."""
    depth: int = 12
    """Encoder blocks L (= decoder layers: decoder layer l attends to encoder layer l)."""
    heads: int = 6
    """Attention heads."""
    mlp_ratio: float = 4.0
    """Hidden width of the transformer MLPs relative to d."""
    pointnet_widths: tuple[int, int, int] = (128, 256, 512)
    """Mini-PointNet widths: first conv out, pooled feature, second stage hidden (Point-MAE: 128/256/512)."""
    drop_path: float = 0.2
    """Largest stochastic-depth rate (linspace from 0 over the blocks); 0.2 for the policy, 0.1 in pre-training."""
    text_dim: int = 384
    """Feature size of the text encoder's per-token states (MiniLM: 384)."""
    max_text_tokens: int = 77
    """Longest instruction (in text tokens) the learned text positions cover."""
    max_steps: int = 20
    """Keystep indices the step token can encode."""
    side_tokenizer: bool = False
    """Add a second mini-PointNet's tokens to the patch embedding's. Its output layer starts at zero, so a model
    loaded from weights without it (every pre-training) starts as those weights and learns the side branch from
    its own data."""
    relative_rotation: bool = False
    """Predict the keystep's orientation as a turn from the gripper's current one (the gripper state's quaternion
    times the head's), so that keeping the orientation is the head's output at zero. False: the head predicts the
    orientation itself (SUGAR)."""

    def __post_init__(self) -> None:
        positive = ("num_points", "num_groups", "group_size", "dim", "depth", "heads", "text_dim",
                    "max_text_tokens", "max_steps")
        for name in positive:
            value = getattr(self, name)
            if not isinstance(value, int) or value < 1:
                raise ValueError(f"{name} must be a positive int, got {value!r}")
        if self.dim % self.heads:
            raise ValueError(f"dim {self.dim} must be divisible by heads {self.heads}")
        if self.num_groups > self.num_points or self.group_size > self.num_points:
            raise ValueError(f"num_groups {self.num_groups} and group_size {self.group_size} must not exceed "
                             f"num_points {self.num_points}")
        if len(self.pointnet_widths) != 3 or min(self.pointnet_widths) < 1:
            raise ValueError(f"pointnet_widths must be three positive ints, got {self.pointnet_widths!r}")
        if not 0 <= self.drop_path < 1:
            raise ValueError(f"drop_path must be in [0, 1), got {self.drop_path!r}")
        for name in ("side_tokenizer", "relative_rotation"):
            if not isinstance(getattr(self, name), bool):
                raise ValueError(f"{name} must be a bool, got {getattr(self, name)!r}")
        if self.mlp_ratio <= 0:
            raise ValueError(f"mlp_ratio must be > 0, got {self.mlp_ratio!r}")

    def to_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def from_dict(cls, values: dict) -> ModelConfig:
        """Strict: unknown keys are errors."""
        reject_unknown_keys(cls, values, "model config")
        values = dict(values)
        if "pointnet_widths" in values:
            values["pointnet_widths"] = tuple(values["pointnet_widths"])
        return cls(**values)


TEXT_BACKENDS = ("minilm", "openclip")


@dataclass(frozen=True)
class TextConfig:
    """The frozen text encoder whose per-token states the policy reads (not part of the policy's weights)."""

    backend: str = "minilm"
    """``minilm`` (all-MiniLM-L6-v2, shipped by a package, offline) or ``openclip`` (weights you supply)."""
    checkpoint: str | None = None
    """Weights of the text encoder: a directory for minilm (None = the shipped one), a file for openclip."""
    model_name: str | None = None
    """OpenCLIP model name, e.g. ``ViT-B-32`` (openclip only)."""
    feature_dim: int | None = None
    """OpenCLIP per-token feature size, e.g. 512 (openclip only)."""

    def __post_init__(self) -> None:
        if self.backend not in TEXT_BACKENDS:
            raise ValueError(f"unknown text backend {self.backend!r}; choose one of {list(TEXT_BACKENDS)}")
        if self.feature_dim is not None and self.feature_dim < 1:
            raise ValueError(f"text feature_dim must be >= 1, got {self.feature_dim}")

    def to_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def from_dict(cls, values: dict) -> TextConfig:
        """Strict: unknown keys are errors."""
        reject_unknown_keys(cls, values, "text config")
        return cls(**values)


PRESETS: dict[str, ModelConfig] = {
    # the paper's configuration (~65M parameters for the policy)
    "paper": ModelConfig(),
    # chosen by measurement on a 2-core CPU: ~0.1 s per training iteration at batch 8
    "cpu": ModelConfig(num_groups=128, dim=128, depth=4, heads=4, pointnet_widths=(32, 64, 128)),
}
