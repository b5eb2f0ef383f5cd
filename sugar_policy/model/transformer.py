"""The SUGAR point-cloud transformer: mini-PointNet tokenizer, encoder, layer-aligned prompt decoder."""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import nn

from sugar_policy.model.config import ModelConfig
from sugar_policy.model.grouping import group_cloud_torch


def init_weights(module: nn.Module) -> None:
    """SUGAR's init: trunc-normal(0.02) for linear layers, LayerNorm weight 1 / bias 0."""
    if isinstance(module, nn.Linear):
        nn.init.trunc_normal_(module.weight, std=0.02)
        if module.bias is not None:
            nn.init.zeros_(module.bias)
    elif isinstance(module, nn.LayerNorm):
        nn.init.ones_(module.weight)
        nn.init.zeros_(module.bias)


class DropPath(nn.Module):
    """Stochastic depth per sample (uses torch's global generator, seeded by the trainer)."""

    def __init__(self, rate: float):
        super().__init__()
        self.rate = rate

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if not self.training or self.rate == 0:
            return x
        keep = torch.rand(x.shape[0], *([1] * (x.dim() - 1)), device=x.device) >= self.rate
        return x * keep / (1 - self.rate)


class Attention(nn.Module):
    """Multi-head attention through ``F.scaled_dot_product_attention``; no qkv bias (as in SUGAR)."""

    def __init__(self, dim: int, heads: int):
        super().__init__()
        self.heads = heads
        self.q = nn.Linear(dim, dim, bias=False)
        self.kv = nn.Linear(dim, 2 * dim, bias=False)
        self.proj = nn.Linear(dim, dim)

    def forward(self, x: torch.Tensor, memory: torch.Tensor, key_padding: torch.Tensor | None = None):
        """X (B, K, d) attends to memory (B, M, d); key_padding (B, M) True = ignore -> (B, K, d)."""
        b, k, d = x.shape
        q = self.q(x).view(b, k, self.heads, -1).transpose(1, 2)  # B h K d/h
        key, value = self.kv(memory).view(b, memory.shape[1], 2, self.heads, -1).permute(2, 0, 3, 1, 4)
        mask = None if key_padding is None else ~key_padding[:, None, None, :]  # B 1 1 M, True = attend
        out = F.scaled_dot_product_attention(q, key, value, attn_mask=mask)
        return self.proj(out.transpose(1, 2).reshape(b, k, d))


class Mlp(nn.Sequential):
    """Linear, GELU, linear: the transformer block's feed-forward part."""

    def __init__(self, dim: int, ratio: float):
        hidden = int(dim * ratio)
        super().__init__(nn.Linear(dim, hidden), nn.GELU(), nn.Linear(hidden, dim))


class Block(nn.Module):
    """Pre-LN block: (self- or cross-) attention then MLP, each residual with stochastic depth."""

    def __init__(self, dim: int, heads: int, mlp_ratio: float, drop_path: float):
        super().__init__()
        self.norm1, self.attn = nn.LayerNorm(dim), Attention(dim, heads)
        self.norm2, self.mlp = nn.LayerNorm(dim), Mlp(dim, mlp_ratio)
        self.drop = DropPath(drop_path)

    def forward(self, x: torch.Tensor, memory: torch.Tensor | None = None,
                key_padding: torch.Tensor | None = None) -> torch.Tensor:
        """X (B, K, d); memory (B, M, d) for cross-attention, None for self-attention -> (B, K, d)."""
        h = self.norm1(x)
        x = x + self.drop(self.attn(h, h if memory is None else memory, key_padding))
        return x + self.drop(self.mlp(self.norm2(x)))


class MiniPointNet(nn.Module):
    """Point-MAE's group encoder with channels-last Linear layers and a split concat (same maths, faster)."""

    def __init__(self, widths: tuple[int, int, int], dim: int):
        super().__init__()
        first, pooled, hidden = widths
        self.stage1 = nn.Sequential(nn.Linear(6, first), nn.BatchNorm1d(first), nn.ReLU(), nn.Linear(first, pooled))
        # W [global; local] = W_g global + W_l local: the expanded global feature is never materialised
        self.global_part = nn.Linear(pooled, hidden, bias=False)
        self.local_part = nn.Linear(pooled, hidden)
        self.stage2 = nn.Sequential(nn.BatchNorm1d(hidden), nn.ReLU(), nn.Linear(hidden, dim))

    @staticmethod
    def _bn(layers: nn.Sequential, x: torch.Tensor) -> torch.Tensor:
        # BatchNorm over every point of every group: on a contiguous (BG*S, C) view (transposes are slow)
        for layer in layers:
            x = layer(x.reshape(-1, x.shape[-1])).view(x.shape) if isinstance(layer, nn.BatchNorm1d) else layer(x)
        return x

    def forward(self, groups: torch.Tensor) -> torch.Tensor:
        """Groups (B, G, S, 6) -> tokens (B, G, d)."""
        b, g, s, c = groups.shape
        local = self._bn(self.stage1, groups.reshape(b * g, s, c))  # BG S pooled
        pooled = local.max(dim=1, keepdim=True).values  # BG 1 pooled
        hidden = self.local_part(local) + self.global_part(pooled)  # BG S hidden
        return self._bn(self.stage2, hidden).max(dim=1).values.view(b, g, -1)


@dataclass
class Encoding:
    """Per-layer encoder outputs, reusable by several prompt sets."""

    centres: torch.Tensor
    """(B, G, 3) group centres (normalised coordinates)."""
    layers: list[torch.Tensor]
    """L tensors (B, G, d): the output of each encoder block."""
    features: torch.Tensor
    """(B, G, d) last layer after the shared final LayerNorm."""


class PointEncoder(nn.Module):
    """Tokenizer + L pre-LN blocks; the centre position embedding is re-added at every block's input."""

    def __init__(self, config: ModelConfig):
        super().__init__()
        self.config = config
        self.tokenizer = MiniPointNet(config.pointnet_widths, config.dim)
        self.side_tokenizer = MiniPointNet(config.pointnet_widths, config.dim) if config.side_tokenizer else None
        self.pos_embed = nn.Sequential(nn.Linear(3, 128), nn.GELU(), nn.Linear(128, config.dim))
        rates = torch.linspace(0, config.drop_path, config.depth).tolist()
        self.blocks = nn.ModuleList(Block(config.dim, config.heads, config.mlp_ratio, r) for r in rates)
        self.norm = nn.LayerNorm(config.dim)

    def silence_side_tokenizer(self) -> None:
        """Zero the side tokenizer's output layer (call after any weight init): it then adds nothing until trained."""
        if self.side_tokenizer is not None:
            last = self.side_tokenizer.stage2[-1]
            nn.init.zeros_(last.weight)
            nn.init.zeros_(last.bias)

    def group(self, points: torch.Tensor, centre_idx: torch.Tensor | None = None,
              group_idx: torch.Tensor | None = None) -> tuple[torch.Tensor, torch.Tensor]:
        """Points (B, N, 6) normalised xyz + rgb; centre_idx (B, G), group_idx (B, G, S) or None to compute ->
        centres (B, G, 3) and groups (B, G, S, 6): xyz relative to the group centre, rgb absolute."""
        if centre_idx is None or group_idx is None:
            centre_idx, group_idx = group_cloud_torch(points[..., :3], self.config.num_groups,
                                                      self.config.group_size)
        b, g, s = group_idx.shape
        centres = torch.gather(points[..., :3], 1, centre_idx[..., None].expand(-1, -1, 3))  # B G 3
        members = torch.gather(points, 1, group_idx.reshape(b, g * s, 1).expand(-1, -1, 6)).view(b, g, s, 6)
        return centres, torch.cat([members[..., :3] - centres[:, :, None], members[..., 3:]], dim=-1)

    def encode(self, centres: torch.Tensor, groups: torch.Tensor) -> Encoding:
        """Tokens of the given groups only, centres (B, G', 3) and groups (B, G', S, 6): all of a cloud's groups,
        or the visible ones in masked point modelling (the masked ones never enter)."""
        x, pos = self.tokenizer(groups), self.pos_embed(centres)
        if self.side_tokenizer is not None:
            x = x + self.side_tokenizer(groups)
        layers = []
        for block in self.blocks:
            x = block(x + pos)
            layers.append(x)
        return Encoding(centres=centres, layers=layers, features=self.norm(x))

    def forward(self, points: torch.Tensor, centre_idx: torch.Tensor | None = None,
                group_idx: torch.Tensor | None = None) -> Encoding:
        """Points (B, N, 6) normalised xyz + rgb; centre_idx (B, G), group_idx (B, G, S) or None to compute."""
        return self.encode(*self.group(points, centre_idx, group_idx))


class PromptDecoder(nn.Module):
    """Per layer l: self-attention over the prompts, then cross-attention to encoder layer l (each with MLP)."""

    def __init__(self, config: ModelConfig, norm: nn.LayerNorm):
        super().__init__()
        rates = torch.linspace(0, config.drop_path, config.depth).tolist()
        self.self_blocks = nn.ModuleList(Block(config.dim, config.heads, config.mlp_ratio, r) for r in rates)
        self.cross_blocks = nn.ModuleList(Block(config.dim, config.heads, config.mlp_ratio, r) for r in rates)
        self.norm = norm  # shared with the encoder's final norm

    def forward(self, prompts: torch.Tensor, prompt_pos: torch.Tensor, encoding: Encoding,
                prompt_padding: torch.Tensor | None = None, return_layers: bool = False):
        """prompts, prompt_pos (B, K, d); prompt_padding (B, K) True = padding -> (B, K, d) (or all layers)."""
        x, outputs = prompts, []
        for self_block, cross_block, memory in zip(self.self_blocks, self.cross_blocks, encoding.layers,
                                                   strict=True):
            x = self_block(x + prompt_pos, key_padding=prompt_padding)
            x = cross_block(x + prompt_pos, memory=memory)
            outputs.append(x)
        final = self.norm(x)
        return (final, outputs) if return_layers else final
