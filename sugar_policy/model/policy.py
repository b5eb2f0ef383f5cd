"""The SUGAR manipulation policy: prompt tokens, heatmap action head and behaviour-cloning loss.

``SugarPolicy`` is self-contained: it carries its model and text configs, the env options and tasks it was
trained for, and acts on a keystep env's observation dict (``select_action``). ``save_pretrained`` /
``from_pretrained`` write and read it as ``policy.json`` + ``model.safetensors`` (``sugar_policy.model.pretrained``).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from sugar_envs.options import EnvOptions
from sugar_policy.model.batch import PolicyBatch
from sugar_policy.model.config import ModelConfig, TextConfig
from sugar_policy.model.processor import observation_sample
from sugar_policy.model.transformer import PointEncoder, PromptDecoder, init_weights

HEATMAP_TEMPERATURE = 0.1
OFFSET_ROWS = slice(5, 8)
"""The outputs of the head that give the position offset (after the quaternion's 4 and the open logit)."""


def quat_to_euler(q: torch.Tensor) -> torch.Tensor:
    """(..., 4) quaternions w x y z -> (..., 3) roll, pitch, yaw (xyz convention)."""
    q = F.normalize(q, dim=-1)
    w, x, y, z = q.unbind(-1)
    roll = torch.atan2(2 * (w * x + y * z), 1 - 2 * (x * x + y * y))
    pitch = torch.asin((2 * (w * y - z * x)).clamp(-1, 1))
    yaw = torch.atan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))
    return torch.stack([roll, pitch, yaw], dim=-1)


def quat_multiply(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """(..., 4) Hamilton product a * b of quaternions w x y z (b's rotation applied first, in a's frame)."""
    aw, ax, ay, az = a.unbind(-1)
    bw, bx, by, bz = b.unbind(-1)
    return torch.stack([aw * bw - ax * bx - ay * by - az * bz, aw * bx + ax * bw + ay * bz - az * by,
                        aw * by - ax * bz + ay * bw + az * bx, aw * bz + ax * by - ay * bx + az * bw], dim=-1)


def sinusoidal_table(length: int, dim: int) -> torch.Tensor:
    position = torch.arange(length, dtype=torch.float32)[:, None]
    frequency = torch.exp(torch.arange(0, dim, 2, dtype=torch.float32) * (-math.log(10000.0) / dim))
    table = torch.zeros(length, dim)
    table[:, 0::2] = torch.sin(position * frequency)
    table[:, 1::2] = torch.cos(position * frequency)[:, : dim // 2]
    return table


@dataclass
class PolicyOutput:
    """The policy's prediction for a batch."""

    position: torch.Tensor
    """(B, 3) predicted tool position, world frame (m)."""
    quaternion: torch.Tensor
    """(B, 4) unit quaternion w x y z."""
    open_logit: torch.Tensor
    """(B,) gripper-open logit."""
    heatmap: torch.Tensor
    """(B, G) attention of the [act] token over the group centres."""
    offset: torch.Tensor | None = None
    """(B, 3) the head's position offset from the heatmap-weighted centre, normalised cloud units."""
    centres: torch.Tensor | None = None
    """(B, G, 3) the group centres the heatmap weighs, world frame (m)."""

    def action(self) -> torch.Tensor:
        """(B, 8) keystep action: position, quaternion, openness in {0, 1}."""
        return torch.cat([self.position, self.quaternion, (self.open_logit > 0).float()[:, None]], dim=1)


ACTION_SEED_SALT = 7
"""Mixed into the episode seed for the point re-sampling of ``select_action`` (kept from the first evaluator)."""


class SugarPolicy(nn.Module):
    """Point encoder + prompt decoder with [act], [pact], step and instruction prompts, and the action head."""

    def __init__(self, config: ModelConfig, text: TextConfig | None = None, env_options: EnvOptions | None = None,
                 tasks: tuple[str, ...] = (), step: int = 0):
        """
        Args:
            config: sizes of the network.
            text: the frozen text encoder it reads (built on first use unless ``attach_text_encoder`` gave one).
            env_options: the env options of the demos it learned from (``gymnasium.make`` them to evaluate it).
            tasks: the tasks it was trained on.
            step: the optimiser step its weights are from.
        """
        super().__init__()
        self.config = config
        self.text_config = text or TextConfig()
        self.env_options = env_options or EnvOptions()
        self.tasks = tuple(tasks)
        self.step = step
        self.source: Path | None = None
        """Where ``from_pretrained`` read it (None for a new policy)."""
        self._rng = np.random.default_rng()
        d = config.dim
        self.encoder = PointEncoder(config)
        self.decoder = PromptDecoder(config, self.encoder.norm)
        self.text_proj = nn.Linear(config.text_dim, d)
        self.text_pos = nn.Parameter(torch.zeros(1, config.max_text_tokens, d))
        self.act_token = nn.Parameter(torch.zeros(1, 1, d))
        self.prompt_pos = nn.Parameter(torch.zeros(1, 3, d))  # [act], [pact], step
        self.pact_embed = nn.Sequential(nn.Linear(3 + 6, d), nn.GELU(), nn.Linear(d, d))
        self.open_embed = nn.Embedding(2, d)
        self.register_buffer("step_table", sinusoidal_table(config.max_steps, d), persistent=False)
        self.step_proj = nn.Linear(d, d)
        self.head = nn.Sequential(nn.Linear(2 * d, d), nn.GELU(), nn.Linear(d, 8))
        self.apply(init_weights)
        for parameter in (self.text_pos, self.act_token, self.prompt_pos):
            nn.init.trunc_normal_(parameter, std=0.02)
        self.encoder.silence_side_tokenizer()

    def prompts(self, prev_action: torch.Tensor, centre: torch.Tensor, radius: torch.Tensor, step: torch.Tensor,
                text: torch.Tensor, text_padding: torch.Tensor):
        """Prompt tokens (B, 3 + L, d), their positions and padding (B, 3 + L) from the gripper state
        prev_action (B, 8, world), the cloud's centre (B, 3) and radius (B,), step (B,) and text (B, L, Dt)."""
        b = prev_action.shape[0]
        if text.shape[1] > self.config.max_text_tokens:
            raise ValueError(f"instruction of {text.shape[1]} tokens exceeds max_text_tokens "
                             f"{self.config.max_text_tokens}")
        if int(step.max()) >= self.config.max_steps:
            raise ValueError(f"step {int(step.max())} exceeds max_steps {self.config.max_steps}")
        position = (prev_action[:, :3] - centre) / radius[:, None]
        euler = quat_to_euler(prev_action[:, 3:7])
        pact = self.pact_embed(torch.cat([position, euler.sin(), euler.cos()], dim=1))
        pact = pact + self.open_embed((prev_action[:, 7] >= 0.5).long())
        step_token = self.step_proj(self.step_table[step])
        tokens = torch.cat([self.act_token.expand(b, -1, -1), pact[:, None], step_token[:, None],
                            self.text_proj(text)], dim=1)
        positions = torch.cat([self.prompt_pos.expand(b, -1, -1), self.text_pos[:, : text.shape[1]].expand(b, -1, -1)],
                              dim=1)
        padding = torch.cat([torch.zeros(b, 3, dtype=torch.bool, device=text.device), text_padding], dim=1)
        return tokens, positions, padding

    # ------------------------------------------------------------------ text
    @property
    def text_encoder(self):
        """The frozen text encoder (built from ``text_config`` on first use)."""
        if self.__dict__.get("_text_encoder") is None:
            from sugar_policy.model.text import build_text_encoder

            self.attach_text_encoder(build_text_encoder(self.text_config))
        return self.__dict__["_text_encoder"]

    def attach_text_encoder(self, encoder) -> None:
        """Use an already built text encoder (its weights stay outside this module's state dict)."""
        if encoder.feature_dim != self.config.text_dim:
            raise ValueError(f"text encoder gives {encoder.feature_dim}-d tokens, the model reads "
                             f"{self.config.text_dim}")
        self.__dict__["_text_encoder"] = encoder  # not a submodule: frozen, shipped by its own package

    # ------------------------------------------------------------------ model
    def forward(self, batch: PolicyBatch) -> PolicyOutput:
        """The next keystep of each of the B observations of ``batch`` (points (B, N, 6), see ``PolicyBatch``)."""
        text, text_padding = batch.text, batch.text_padding
        if text is None:
            text, text_padding = self.text_encoder.encode(batch.instruction, batch.points.device)
        encoding = self.encoder(batch.points, batch.centre_idx, batch.group_idx)
        tokens, positions, padding = self.prompts(batch.prev_action, batch.centre, batch.radius, batch.step, text,
                                                  text_padding)
        act = self.decoder(tokens, positions, encoding, padding)[:, 0]  # B d
        features = encoding.features  # B G d
        similarity = F.cosine_similarity(features, act[:, None], dim=-1) / HEATMAP_TEMPERATURE
        heatmap = similarity.softmax(dim=1)  # B G
        anchor = (heatmap[..., None] * encoding.centres).sum(1)  # B 3, normalised coordinates
        pooled = (heatmap[..., None] * features).sum(1)  # B d
        out = self.head(torch.cat([act, pooled], dim=1))  # B 8
        quaternion, open_logit, offset = F.normalize(out[:, :4], dim=1), out[:, 4], out[:, OFFSET_ROWS]
        if self.config.relative_rotation:  # a turn from the gripper's orientation: the identity at output zero
            turn = F.normalize(out[:, :4] + out.new_tensor([1.0, 0.0, 0.0, 0.0]), dim=1)
            quaternion = quat_multiply(F.normalize(batch.prev_action[:, 3:7], dim=1), turn)
        position = (anchor + offset) * batch.radius[:, None] + batch.centre
        centres = encoding.centres * batch.radius[:, None, None] + batch.centre[:, None]
        return PolicyOutput(position=position, quaternion=quaternion, open_logit=open_logit, heatmap=heatmap,
                            offset=offset, centres=centres)

    # ------------------------------------------------------------------ acting
    def reset(self, seed: int | None = None) -> None:
        """Start an episode: seeds the point re-sampling of ``select_action`` (pass the env's reset seed to
        repeat an evaluation exactly)."""
        self._rng = np.random.default_rng(None if seed is None else [seed, ACTION_SEED_SALT])

    @torch.no_grad()
    def select_action(self, obs: dict) -> np.ndarray:
        """The next keystep action (8,) float32 for one keystep env observation dict, as ``env.step`` takes it."""
        device = next(self.parameters()).device
        batch = PolicyBatch.collate([observation_sample(obs, self.config, self._rng)]).to(device)
        was_training = self.training
        self.eval()
        action = self(batch).action()[0].cpu().numpy()
        self.train(was_training)
        return action

    # ------------------------------------------------------------------ files
    def save_pretrained(self, directory: str | Path) -> Path:
        """Write ``policy.json`` (configs, env options, tasks, step) and ``model.safetensors`` into ``directory``."""
        from sugar_policy.model.pretrained import save_policy

        return save_policy(self, directory)

    @classmethod
    def from_pretrained(cls, path: str | Path, device: str | torch.device = "cpu") -> SugarPolicy:
        """A saved policy directory, a checkpoint directory, or a training run (its latest checkpoint)."""
        from sugar_policy.model.pretrained import load_policy

        return load_policy(path, device)


@dataclass
class PolicyLoss:
    """The terms of SUGAR's keystep loss (scalars)."""

    total: torch.Tensor
    position: torch.Tensor
    rotation: torch.Tensor
    openness: torch.Tensor
    offset: torch.Tensor
    heatmap: torch.Tensor

    def scalars(self) -> dict[str, float]:
        return {name: float(getattr(self, name).detach())
                for name in ("total", "position", "rotation", "openness", "offset", "heatmap")}


def heatmap_loss(output: PolicyOutput, target_position: torch.Tensor, sigma: float) -> torch.Tensor:
    """Cross-entropy of the heatmap (B, G) against a Gaussian of width ``sigma`` (m) around the target position
    (B, 3) over the group centres: it teaches the heatmap where the next keystep is."""
    squared = ((output.centres - target_position[:, None]) ** 2).sum(-1)  # B G
    goal = torch.softmax(-squared / (2 * sigma**2), dim=1)
    return -(goal * output.heatmap.clamp_min(1e-12).log()).sum(1).mean()


def policy_loss(output: PolicyOutput, target: torch.Tensor, offset_penalty: float = 0.0,
                position_weight: float = 1.0, heatmap_weight: float = 0.0, heatmap_sigma: float = 0.02) -> PolicyLoss:
    """SUGAR's loss against target keysteps (B, 8): position MSE (m) + sign-invariant quaternion MSE + BCE.

    ``position_weight`` scales the position term in the total (1 = SUGAR); the reported ``position`` is unscaled.
    ``heatmap_weight`` > 0 adds that weight times ``heatmap_loss`` (not in SUGAR).

    ``offset_penalty`` > 0 adds that weight times the mean squared offset (normalised units), not in SUGAR:
    with a few demos the head can otherwise fit every target through the offset with the heatmap elsewhere.
    """
    position = F.mse_loss(output.position, target[:, :3])
    goal = F.normalize(target[:, 3:7], dim=1)
    rotation = torch.minimum(((output.quaternion - goal) ** 2).sum(1), ((output.quaternion + goal) ** 2).sum(1))
    rotation = rotation.mean()
    openness = F.binary_cross_entropy_with_logits(output.open_logit, (target[:, 7] >= 0.5).float())
    offset = (output.offset ** 2).sum(1).mean() if output.offset is not None else position.new_zeros(())
    if heatmap_weight > 0 and output.centres is None:
        raise ValueError("heatmap_weight > 0 needs the output's group centres (PolicyOutput.centres)")
    heatmap = heatmap_loss(output, target[:, :3], heatmap_sigma) if heatmap_weight > 0 else position.new_zeros(())
    total = position_weight * position + rotation + openness + offset_penalty * offset + heatmap_weight * heatmap
    return PolicyLoss(total, position, rotation, openness, offset, heatmap)


def count_parameters(module: nn.Module) -> int:
    return sum(p.numel() for p in module.parameters())
