"""SUGAR's pre-training network: the policy's point encoder and layer-aligned prompt decoder with the heads of the
five pre-training tasks.

The encoder, decoder, ``text_proj`` and ``text_pos`` carry the same names and shapes as in ``SugarPolicy``, so a
policy loads them from a pre-trained checkpoint by name and shape; every head here is pre-training only.

- masked point modelling (MPM): the visible groups alone are encoded; a small transformer decoder takes their
  tokens plus a learned mask token at every masked centre and predicts each masked group's S points;
- cross-modal learning (CML): [img] and [txt] prompt tokens through the decoder, each projected to its teacher's
  feature size (the image head exists only when an image teacher is configured);
- grasp pose synthesis (GPS): group tokens interpolated to every point (3-NN), a per-point MLP to a grasp logit,
  an offset to the grasp position and a 6D rotation;
- instance segmentation (INS): learned object queries through the decoder; mask logits are dot products of the
  queries' mask embeddings with the per-point features, plus an objectness logit and a feature per query;
- referring-expression grounding (REG): a [ref] token followed by the expression's text tokens; its output's dot
  products with the per-point features are the target mask's logits;
- place grounding (PLA, not in SUGAR; only with ``PretrainHeadsConfig.place``): a [place] token followed by a
  phrase naming a point beside an object; as the policy finds its next position, a softmax over the groups'
  cosine similarity with its output weighs their centres, and an MLP adds an offset.

Everything works in the network's normalised frame (xyz (p - c) / r, rgb * 2 - 1).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import torch
import torch.nn as nn
import torch.nn.functional as F

from sugar_policy.model.config import ModelConfig
from sugar_policy.model.policy import HEATMAP_TEMPERATURE
from sugar_policy.model.transformer import Block, Encoding, PointEncoder, PromptDecoder, init_weights
from sugar_policy.pretrain.losses import interpolate_features
from sugar_policy.pretrain.masks import mask_iou
from sugar_policy.strict import reject_unknown_keys


@dataclass(frozen=True)
class PretrainHeadsConfig:
    """Sizes of the pre-training heads."""

    mpm_depth: int = 4
    """Blocks of the masked-point decoder (the paper's 4)."""
    num_queries: int = 30
    """Object queries of instance segmentation (the paper's 30)."""
    text_teacher_dim: int = 384
    """Feature size of the text teacher (MiniLM sentence embeddings: 384)."""
    image_teacher_dim: int | None = None
    """Feature size of the image teacher (OpenCLIP ViT-bigG-14: 1280); None: no image head."""
    place: bool = False
    """A place-grounding head (set from ``PretrainConfig.places_per_scene``)."""
    point_refine: bool = False
    """Ours, not in SUGAR: every point's interpolated feature plus an MLP of that feature and the point's own xyz and
    rgb (its last layer starts at zero, so a loaded model starts unchanged). Interpolating 3 of the scene's group
    tokens blurs object borders in the masks and grasps; a point's own colour marks most of them. False: SUGAR's
    plain interpolation."""

    def __post_init__(self) -> None:
        for name in ("mpm_depth", "num_queries", "text_teacher_dim"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or value < 1:
                raise ValueError(f"{name} must be an int >= 1, got {value!r}")
        if self.image_teacher_dim is not None and (isinstance(self.image_teacher_dim, bool)
                                                   or not isinstance(self.image_teacher_dim, int)
                                                   or self.image_teacher_dim < 1):
            raise ValueError(f"image_teacher_dim must be None or an int >= 1, got {self.image_teacher_dim!r}")
        for name in ("place", "point_refine"):
            if not isinstance(getattr(self, name), bool):
                raise ValueError(f"{name} must be True or False, got {getattr(self, name)!r}")

    def to_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def from_dict(cls, values: dict) -> PretrainHeadsConfig:
        reject_unknown_keys(cls, values, "pre-training heads config")
        return cls(**values)


def mlp(dim_in: int, dim_hidden: int, dim_out: int) -> nn.Sequential:
    return nn.Sequential(nn.Linear(dim_in, dim_hidden), nn.GELU(), nn.Linear(dim_hidden, dim_out))


@dataclass
class MaskedPrediction:
    """What masked point modelling predicts and what it must match."""

    pred: torch.Tensor
    """(B, M, S, 6) predicted points of each masked group: xyz relative to its centre, rgb."""
    target: torch.Tensor
    """(B, M, S, 6) the masked groups as they are."""


@dataclass
class InstancePrediction:
    """Per query: mask logits over the points, an objectness logit and a feature."""

    mask_logits: torch.Tensor
    """(B, Q, N)."""
    objectness_logits: torch.Tensor
    """(B, Q)."""
    features: torch.Tensor
    """(B, Q, F) in the text teacher's space."""


def snap_to_instances(ground_logits: torch.Tensor, instance_mask_logits: torch.Tensor) -> torch.Tensor:
    """(B, E, N) grounding masks, each replaced by the instance query's mask that overlaps it most (IoU).

    ``ground_logits`` (B, E, N) from ``ground``; ``instance_mask_logits`` (B, Q, N) from ``instances``. Every
    query takes part, whatever its objectness. A grounding mask that no query's mask overlaps is kept as it is.
    The instance head segments whole objects better than the grounding head outlines them, and the grounding
    head chooses the object."""
    ground = ground_logits > 0  # B E N
    queries = instance_mask_logits > 0  # B Q N
    best_iou, best = mask_iou(ground, queries).max(-1)  # B E
    snapped = torch.gather(queries, 1, best[..., None].expand(-1, -1, ground.shape[-1]))
    return torch.where(best_iou[..., None] > 0, snapped, ground)


@dataclass
class GraspPrediction:
    """Per point: whether it has a grasp, the grasp position relative to the point and its 6D rotation."""

    logit: torch.Tensor
    """(B, N)."""
    offset: torch.Tensor
    """(B, N, 3) normalised coordinates."""
    rot6d: torch.Tensor
    """(B, N, 6): the first two columns of the rotation (``losses.rotation_from_6d``)."""


class SugarPretrainModel(nn.Module):
    """The point encoder and prompt decoder of the policy with SUGAR's five pre-training heads."""

    def __init__(self, config: ModelConfig, heads: PretrainHeadsConfig | None = None):
        super().__init__()
        self.config = config
        self.heads = heads or PretrainHeadsConfig()
        d = config.dim
        self.encoder = PointEncoder(config)
        self.decoder = PromptDecoder(config, self.encoder.norm)
        self.text_proj = nn.Linear(config.text_dim, d)
        self.text_pos = nn.Parameter(torch.zeros(1, config.max_text_tokens, d))
        # masked point modelling
        self.mask_token = nn.Parameter(torch.zeros(1, 1, d))
        self.mpm_pos = mlp(3, 128, d)
        self.mpm_blocks = nn.ModuleList(Block(d, config.heads, config.mlp_ratio, 0.0)
                                        for _ in range(self.heads.mpm_depth))
        self.mpm_norm = nn.LayerNorm(d)
        self.mpm_head = nn.Linear(d, config.group_size * 6)
        # cross-modal learning: [img], [txt]
        self.cml_tokens = nn.Parameter(torch.zeros(1, 2, d))
        self.cml_pos = nn.Parameter(torch.zeros(1, 2, d))
        self.txt_head = nn.Linear(d, self.heads.text_teacher_dim)
        self.img_head = (nn.Linear(d, self.heads.image_teacher_dim) if self.heads.image_teacher_dim else None)
        # grasp pose synthesis
        self.grasp_head = mlp(d, d, 1 + 3 + 6)
        # instance segmentation
        self.queries = nn.Parameter(torch.zeros(1, self.heads.num_queries, d))
        self.query_pos = nn.Parameter(torch.zeros(1, self.heads.num_queries, d))
        self.mask_embed = mlp(d, d, d)
        self.objectness = nn.Linear(d, 1)
        self.query_feature = nn.Linear(d, self.heads.text_teacher_dim)
        # referring-expression grounding
        self.ref_token = nn.Parameter(torch.zeros(1, 1, d))
        self.ref_pos = nn.Parameter(torch.zeros(1, 1, d))
        self.ref_embed = mlp(d, d, d)
        learned = [self.text_pos, self.mask_token, self.cml_tokens, self.cml_pos, self.queries, self.query_pos,
                   self.ref_token, self.ref_pos]
        # place grounding
        if self.heads.place:
            self.place_token = nn.Parameter(torch.zeros(1, 1, d))
            self.place_pos = nn.Parameter(torch.zeros(1, 1, d))
            self.place_offset = mlp(2 * d, d, 3)
            learned += [self.place_token, self.place_pos]
        self.point_refine = mlp(d + 6, d, d) if self.heads.point_refine else None
        self.apply(init_weights)
        for parameter in learned:
            nn.init.trunc_normal_(parameter, std=0.02)
        if self.point_refine is not None:
            nn.init.zeros_(self.point_refine[-1].weight)
            nn.init.zeros_(self.point_refine[-1].bias)

    # ------------------------------------------------------------------ shared
    def encode(self, points: torch.Tensor, centre_idx: torch.Tensor | None = None,
               group_idx: torch.Tensor | None = None) -> Encoding:
        """Every group of points (B, N, 6)."""
        return self.encoder(points, centre_idx, group_idx)

    def point_features(self, points: torch.Tensor, encoding: Encoding) -> torch.Tensor:
        """(B, N, d) from points (B, N, 6): the last layer's group tokens interpolated to every point (3-NN inverse
        distance), refined with the point's own xyz and rgb where the heads have ``point_refine``."""
        features = interpolate_features(points[..., :3], encoding.centres, encoding.features)
        if self.point_refine is None:
            return features
        return features + self.point_refine(torch.cat([features, points[..., :6]], dim=-1))

    # ------------------------------------------------------------------ tasks
    def masked_points(self, points: torch.Tensor, mask: torch.Tensor, centre_idx: torch.Tensor | None = None,
                      group_idx: torch.Tensor | None = None) -> tuple[MaskedPrediction, Encoding]:
        """Masked point modelling of points (B, N, 6) with groups ``mask`` (B, G) True = hidden (the same count
        per sample); also returns the encoding of the visible groups (CML reads it, as SUGAR's code does)."""
        centres, groups = self.encoder.group(points, centre_idx, group_idx)
        counts = mask.sum(dim=1)
        if not bool((counts == counts[0]).all()):
            raise ValueError("every sample must mask the same number of groups")
        b, g = mask.shape
        order = torch.argsort(mask.to(torch.int8), dim=1, stable=True)  # visible first, in group order
        visible_idx, masked_idx = order[:, : g - int(counts[0])], order[:, g - int(counts[0]):]

        def take(values: torch.Tensor, index: torch.Tensor) -> torch.Tensor:
            shape = index.shape + values.shape[2:]
            flat = index.reshape(b, -1, *([1] * (values.dim() - 2))).expand(-1, -1, *values.shape[2:])
            return torch.gather(values, 1, flat).reshape(shape)

        encoding = self.encoder.encode(take(centres, visible_idx), take(groups, visible_idx))
        masked_centres = take(centres, masked_idx)
        tokens = torch.cat([encoding.features, self.mask_token.expand(b, masked_idx.shape[1], -1)], dim=1)
        pos = self.mpm_pos(torch.cat([encoding.centres, masked_centres], dim=1))
        for block in self.mpm_blocks:
            tokens = block(tokens + pos)
        out = self.mpm_head(self.mpm_norm(tokens[:, visible_idx.shape[1]:]))
        pred = out.view(b, masked_idx.shape[1], self.config.group_size, 6)
        return MaskedPrediction(pred=pred, target=take(groups, masked_idx)), encoding

    def cross_modal(self, encoding: Encoding) -> tuple[torch.Tensor | None, torch.Tensor]:
        """([img] projection (B, F_img) or None, [txt] projection (B, F_txt)) of an encoding."""
        b = encoding.features.shape[0]
        out = self.decoder(self.cml_tokens.expand(b, -1, -1), self.cml_pos.expand(b, -1, -1), encoding)
        image = self.img_head(out[:, 0]) if self.img_head is not None else None
        return image, self.txt_head(out[:, 1])

    def grasps(self, point_features: torch.Tensor) -> GraspPrediction:
        """Per-point grasp predictions from point features (B, N, d)."""
        out = self.grasp_head(point_features)
        return GraspPrediction(logit=out[..., 0], offset=out[..., 1:4], rot6d=out[..., 4:10])

    def instances(self, encoding: Encoding, point_features: torch.Tensor) -> InstancePrediction:
        b = point_features.shape[0]
        out = self.decoder(self.queries.expand(b, -1, -1), self.query_pos.expand(b, -1, -1), encoding)
        mask_logits = torch.einsum("bqd,bnd->bqn", self.mask_embed(out), point_features)
        return InstancePrediction(mask_logits=mask_logits, objectness_logits=self.objectness(out)[..., 0],
                                  features=self.query_feature(out))

    def _phrase_outputs(self, token: torch.Tensor, token_pos: torch.Tensor, encoding: Encoding, text: torch.Tensor,
                        text_padding: torch.Tensor) -> torch.Tensor:
        """(B, E, d): the decoder's output at ``token`` (1, 1, d) followed by each of E phrases per cloud (text
        tokens (B, E, L, Dt), padding (B, E, L) True = pad); the E passes share the cloud's encoding."""
        b, e, length = text.shape[:3]
        if length > self.config.max_text_tokens:
            raise ValueError(f"phrase of {length} tokens exceeds max_text_tokens {self.config.max_text_tokens}")
        text, text_padding = text.reshape(b * e, length, -1), text_padding.reshape(b * e, length)
        tokens = torch.cat([token.expand(b * e, -1, -1), self.text_proj(text)], dim=1)
        pos = torch.cat([token_pos.expand(b * e, -1, -1), self.text_pos[:, :length].expand(b * e, -1, -1)], dim=1)
        padding = torch.cat([torch.zeros(b * e, 1, dtype=torch.bool, device=text.device), text_padding], dim=1)
        repeated = Encoding(centres=encoding.centres.repeat_interleave(e, 0),
                            layers=[layer.repeat_interleave(e, 0) for layer in encoding.layers],
                            features=encoding.features.repeat_interleave(e, 0))
        return self.decoder(tokens, pos, repeated, padding)[:, 0].reshape(b, e, -1)

    def ground(self, encoding: Encoding, point_features: torch.Tensor, text: torch.Tensor,
               text_padding: torch.Tensor) -> torch.Tensor:
        """(B, E, N) mask logits of the targets of E expressions per cloud from their text tokens (B, E, L, Dt),
        padding (B, E, L) True = pad."""
        ref = self._phrase_outputs(self.ref_token, self.ref_pos, encoding, text, text_padding)
        return torch.einsum("bed,bnd->ben", self.ref_embed(ref), point_features)

    def locate(self, encoding: Encoding, text: torch.Tensor, text_padding: torch.Tensor) -> torch.Tensor:
        """(B, P, 3) points (normalised frame) named by P place phrases per cloud (tokens (B, P, L, Dt), padding
        (B, P, L)): the heatmap-weighted group centre plus an offset, as the policy predicts its position."""
        if not self.heads.place:
            raise ValueError("this model has no place head (PretrainHeadsConfig.place is False)")
        out = self._phrase_outputs(self.place_token, self.place_pos, encoding, text, text_padding)  # B P d
        features = encoding.features  # B G d
        similarity = F.cosine_similarity(features[:, None], out[:, :, None], dim=-1) / HEATMAP_TEMPERATURE
        heatmap = similarity.softmax(dim=-1)  # B P G
        anchor = torch.einsum("bpg,bgc->bpc", heatmap, encoding.centres)
        pooled = torch.einsum("bpg,bgd->bpd", heatmap, features)
        return anchor + self.place_offset(torch.cat([out, pooled], dim=-1))

    # ------------------------------------------------------------------ one batch
    def forward(self, batch, mask_ratio: float = 0.6,
                tasks: frozenset[str] = frozenset({"mpm", "cml", "ins", "reg", "gps", "pla"})) -> dict:
        """The predictions of the ``tasks`` that ``batch`` (a ``PretrainBatch``) trains by its kind
        (``data.TASKS_OF``):

        - ``mpm`` (``MaskedPrediction``) and ``cml`` ((B, F_img) or None, (B, F_txt)) for single and multi;
        - ``ins`` (``InstancePrediction``) and ``reg`` ((B, E, N) logits) for multi, and ``pla`` ((B, P, 3)
          points) where the model has the place head and the batch holds place phrases;
        - ``gps`` (``GraspPrediction``) for grasp.

        The masked groups (``mask_ratio`` of them, drawn from torch's global generator) differ per sample."""
        points, centre_idx, group_idx = batch.points, batch.centre_idx, batch.group_idx
        out = {}
        wanted = {"single": {"mpm", "cml"}, "multi": {"mpm", "cml", "ins", "reg", "pla"}, "grasp": {"gps"}}[batch.kind]
        wanted &= set(tasks)
        if not (self.heads.place and batch.place_tokens is not None):
            wanted.discard("pla")
        if wanted & {"mpm", "cml"}:
            b, g = centre_idx.shape
            noise = torch.rand(b, g, device=points.device)
            count = round(mask_ratio * g)
            mask = torch.zeros(b, g, dtype=torch.bool, device=points.device)
            mask.scatter_(1, noise.argsort(dim=1)[:, :count], True)
            mpm, visible = self.masked_points(points, mask, centre_idx, group_idx)
            if "mpm" in wanted:
                out["mpm"] = mpm
            if "cml" in wanted:
                out["cml"] = self.cross_modal(visible)
        if wanted & {"ins", "reg", "gps", "pla"}:
            encoding = self.encode(points, centre_idx, group_idx)
            features = self.point_features(points, encoding)
            if "gps" in wanted:
                out["gps"] = self.grasps(features)
            if "ins" in wanted:
                out["ins"] = self.instances(encoding, features)
            if "reg" in wanted:
                out["reg"] = self.ground(encoding, features, batch.expression_tokens, batch.expression_padding)
            if "pla" in wanted:
                out["pla"] = self.locate(encoding, batch.place_tokens, batch.place_padding)
        return out
