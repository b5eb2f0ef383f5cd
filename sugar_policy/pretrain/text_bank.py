"""The text teacher and the expression tokens of pre-training, computed once per set of strings and cached.

Cross-modal learning and the instance features regress a frozen text encoder's *sentence embedding* of each
object's description and of each scene's caption; referring-expression grounding reads the encoder's *per-token
states* of each expression, as the policy reads its instructions. Both come from the policy's text encoder
(``TextConfig``, MiniLM by default), so nothing downloads at run time.

The sentence embedding is the mean of the token states over the real tokens (how sentence-transformers pools
all-MiniLM-L6-v2), L2-normalised and scaled by sqrt(F), so its entries have unit RMS: SmoothL1 on unit vectors
(entries ~0.05) would give the heads almost no gradient. Cosine similarities, which recognition uses, are unchanged.
The bank is cached in ``$SUGAR_CACHE/pretrain_text/<digest>.pt``, keyed by the strings and the encoder config.
"""

from __future__ import annotations

import hashlib
import json
import math
import os
from pathlib import Path

import torch
import torch.nn.functional as F
from tqdm import tqdm

from sugar_envs.cache import cache_dir
from sugar_policy.model.config import TextConfig
from sugar_policy.model.text import CachedTextEncoder, MiniLMTextEncoder, build_text_encoder

BANK_VERSION = 1


def token_states(encoder: CachedTextEncoder, texts: list[str], batch_size: int = 64) -> list[torch.Tensor]:
    """(L_i, D) per-token states of each text (no padding); batched for MiniLM, one at a time otherwise."""
    if not isinstance(encoder, MiniLMTextEncoder):
        return [encoder.encode([t])[0][0] for t in texts]
    out = []
    with torch.no_grad():
        for start in range(0, len(texts), batch_size):
            chunk = texts[start:start + batch_size]
            batch = encoder.tokenizer(chunk, return_tensors="pt", padding=True)
            states = encoder.model(**batch).last_hidden_state
            lengths = batch["attention_mask"].sum(dim=1).tolist()
            out.extend(states[i, :n].float().clone() for i, n in enumerate(lengths))
    return out


def sentence_embedding(states: torch.Tensor) -> torch.Tensor:
    """(D,) teacher feature of (L, D) token states: mean, L2-normalised, times sqrt(D)."""
    return F.normalize(states.mean(dim=0), dim=0) * math.sqrt(states.shape[-1])


class TextBank:
    """Sentence embeddings (F,) of the teacher strings and token states (L, D) of the expressions."""

    def __init__(self, sentences: dict[str, torch.Tensor], tokens: dict[str, torch.Tensor], feature_dim: int):
        self.sentences, self.tokens, self.feature_dim = sentences, tokens, feature_dim

    def sentence(self, text: str) -> torch.Tensor:
        try:
            return self.sentences[text]
        except KeyError:
            raise KeyError(f"text bank has no sentence embedding of {text!r}") from None

    def expression(self, text: str) -> torch.Tensor:
        try:
            return self.tokens[text].float()
        except KeyError:
            raise KeyError(f"text bank has no token states of {text!r}") from None

    @classmethod
    def build(cls, sentences: set[str], expressions: set[str], config: TextConfig,
              encoder: CachedTextEncoder | None = None, cache: Path | None = None) -> TextBank:
        """Encode ``sentences`` (teacher strings) and ``expressions`` (token states), or load them from the cache."""
        sentence_list, expression_list = sorted(sentences), sorted(expressions)
        key = json.dumps({"version": BANK_VERSION, "text": config.to_dict(), "sentences": sentence_list,
                          "expressions": expression_list})
        digest = hashlib.sha256(key.encode()).hexdigest()[:16]
        path = (cache or cache_dir() / "pretrain_text") / f"{digest}.pt"
        if path.exists():
            saved = torch.load(path, map_location="cpu", weights_only=True)
            return cls(dict(zip(sentence_list, saved["sentences"], strict=True)),
                       dict(zip(expression_list, saved["tokens"], strict=True)), int(saved["feature_dim"]))
        encoder = encoder or build_text_encoder(config)
        embeddings, tokens = [], []
        everything = sentence_list + expression_list
        bar = tqdm(total=len(everything), desc="text teacher", unit="text")
        for start in range(0, len(everything), 1024):
            chunk = everything[start:start + 1024]
            for states in token_states(encoder, chunk):
                if len(embeddings) < len(sentence_list):
                    embeddings.append(sentence_embedding(states))
                else:
                    tokens.append(states.half())
            bar.update(len(chunk))
        bar.close()
        feature_dim = int(embeddings[0].shape[0]) if embeddings else encoder.feature_dim
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_name(f".{path.name}.tmp{os.getpid()}")
        torch.save({"sentences": embeddings, "tokens": tokens, "feature_dim": feature_dim}, tmp)
        tmp.replace(path)
        return cls(dict(zip(sentence_list, embeddings, strict=True)), dict(zip(expression_list, tokens, strict=True)),
                   feature_dim)
