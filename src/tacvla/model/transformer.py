"""`PaliGemmaWithExpert`: the backbone and the action expert run layer by layer under joint
attention (see `attention.py`), with an optional prefix KV cache for sampling."""

from __future__ import annotations

from typing import Any

import torch
from torch import nn

from tacvla.model.attention import (
    KVCache,
    joint_layer,
    mask_to_bias,
    rotary_for_heads,
)
from tacvla.model.backbone import PaliGemma
from tacvla.model.configs import ModelConfig
from tacvla.model.expert import GemmaExpert


class PaliGemmaWithExpert(nn.Module):
    """Parameter names: `paligemma.model.*` (backbone) and `gemma_expert.model.*` (expert)."""

    def __init__(self, config: ModelConfig) -> None:
        super().__init__()
        self.paligemma = PaliGemma(config.vision, config.language, config.vocab_size)
        self.gemma_expert = GemmaExpert(config.expert)
        self.head_dim = config.language.head_dim
        self.rope_thetas = config.language.layer_rope_thetas()

    def forward(
        self,
        prefix: torch.Tensor | None,
        suffix: torch.Tensor | None,
        mask: torch.Tensor,
        positions: torch.Tensor,
        cond: torch.Tensor | None = None,
        kv_cache: KVCache | None = None,
        key_bias: torch.Tensor | None = None,
        prefix_output: bool = True,
    ) -> tuple[torch.Tensor | None, torch.Tensor | None, KVCache]:
        """Run the present streams through every layer.

        prefix: (B, P, D) backbone tokens or None; suffix: (B, S, De) action tokens or None.
        mask: (B, P + S, C + P + S) bool, C = cached prefix length (0 without `kv_cache`),
        or (B, 1, C + P + S) when every query attends to the same keys.
        positions: (B, P + S). cond: (B, De) time embedding (needed with a suffix).
        key_bias: (B, C + P + S) additive logits per key, for every query (the graded gate's
        log g on the tactile keys), or None.
        prefix_output=False: the prefix's last layer computes only its keys and values, and
        the prefix output is None. A KV-cache fill reads only the cache (as pi0.5), and
        training only the suffix output, which this leaves unchanged.
        Returns (prefix out, suffix out after the adaptive final norm, per-layer (k, v) of
        everything attended: a prefix-only call's result is the KV cache for later calls).
        """
        backbone_layers = self.paligemma.model.language_model.layers
        expert_layers = self.gemma_expert.model.layers
        hidden = [x for x in (prefix, suffix) if x is not None]
        if not hidden:
            raise ValueError("PaliGemmaWithExpert: got neither a prefix nor a suffix")
        dtype = hidden[0].dtype
        bias = mask_to_bias(mask, dtype)  # (B, 1, T or 1, C + T)
        if key_bias is not None:
            bias = bias + key_bias[:, None, None, :].to(dtype)
        tables = {
            theta: rotary_for_heads(positions, self.head_dim, theta, dtype)
            for theta in set(self.rope_thetas)
        }
        new_cache: KVCache = []
        states: list[torch.Tensor | None] = list(hidden)
        last = len(self.rope_thetas) - 1
        for i, theta in enumerate(self.rope_thetas):
            streams: list[tuple[Any, torch.Tensor, torch.Tensor | None]] = []
            if prefix is not None:
                streams.append((backbone_layers[i], _present(states[0]), None))
            if suffix is not None:
                streams.append((expert_layers[i], _present(states[-1]), cond))
            cached = None if kv_cache is None else kv_cache[i]
            # Without a prefix output, the prefix's last layer gives only keys and values.
            keys_only = int(prefix is not None and not prefix_output and i == last)
            states, kv = joint_layer(streams, bias, *tables[theta], cached, keys_only)
            new_cache.append(kv)
        prefix_out = states[0] if prefix is not None else None
        suffix_out = None
        if suffix is not None:
            assert cond is not None
            suffix_out, _ = self.gemma_expert.model.norm(_present(states[-1]), cond)
        return prefix_out, suffix_out, new_cache


def _present(state: torch.Tensor | None) -> torch.Tensor:
    # A stream's hidden state: None only after its keys-only last layer, read by nothing.
    assert state is not None
    return state
