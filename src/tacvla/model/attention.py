"""Joint attention of the two transformers (pi0 / pi0.5 "mixture of experts" attention).

The language backbone and the action expert have separate weights but share attention in
every layer: each layer projects both streams to q/k/v, concatenates them along the sequence,
applies RoPE at the tokens' positions, runs one attention under one mask, splits the result
and lets each stream finish its own layer (output projection, residual, MLP).

Mask and position rules (openpi: make_attn_mask / pi0.embed_prefix):
- token q may attend to key k when cumsum(ar)[k] <= cumsum(ar)[q] and both are valid;
- positions = cumsum(structural valid) - 1, where "structural" is the padding mask (absent
  cameras, prompt padding), never the contact gate;
- masked logits get a large finite negative value, so a fully masked row stays finite.
"""

from __future__ import annotations

from typing import Any, Protocol

import torch
import torch.nn.functional as F
from einops import rearrange
from torch import nn
from transformers.models.gemma.modeling_gemma import apply_rotary_pos_emb

MASKED_LOGIT = -2.3819763e38  # openpi's value: finite, so softmax of a fully masked row is not NaN

KVCache = list[tuple[torch.Tensor, torch.Tensor]]  # per layer (k, v), each (B, kv_heads, P, hd)


def attention_mask(ar: torch.Tensor, valid: torch.Tensor) -> torch.Tensor:
    """(B, T) ar flags (int or bool), (B, T) valid -> (B, T, T) bool, True = may attend."""
    cum = torch.cumsum(ar.long(), dim=1)  # (B, T)
    causal = cum[:, None, :] <= cum[:, :, None]  # (B, Tq, Tk)
    return causal & valid[:, None, :] & valid[:, :, None]


def positions_from_valid(valid: torch.Tensor) -> torch.Tensor:
    """(B, T) structural valid mask -> (B, T) int64 RoPE positions."""
    return torch.cumsum(valid.long(), dim=1) - 1


def rotary_tables(
    positions: torch.Tensor, head_dim: int, theta: float, dtype: torch.dtype
) -> tuple[torch.Tensor, torch.Tensor]:
    """(B, T) positions -> cos, sin (B, T, head_dim), HF's rotate-half layout."""
    inv_freq = 1.0 / theta ** (
        torch.arange(0, head_dim, 2, dtype=torch.float32, device=positions.device) / head_dim
    )
    freqs = positions.float()[..., None] * inv_freq  # (B, T, hd/2)
    emb = torch.cat([freqs, freqs], dim=-1)  # (B, T, hd)
    return emb.cos().to(dtype), emb.sin().to(dtype)


class JointLayer(Protocol):
    """One transformer layer that can take part in joint attention."""

    self_attn: nn.Module  # q_proj, k_proj, v_proj, o_proj (+ q_norm, k_norm for Gemma 3)

    def attention_input(
        self, x: torch.Tensor, cond: torch.Tensor | None
    ) -> tuple[torch.Tensor, torch.Tensor | None]:
        """Pre-attention norm: (B, T, D) -> normed (B, T, D), residual gate or None."""
        ...

    def attention_output(
        self,
        x: torch.Tensor,
        attended: torch.Tensor,
        gate: torch.Tensor | None,
        cond: torch.Tensor | None,
    ) -> torch.Tensor:
        """Finish the layer from the (B, T, heads * hd) attention result: o_proj, residual, MLP."""
        ...


def _project_qkv(
    layer: JointLayer, normed: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    attn: Any = layer.self_attn
    hd = attn.head_dim
    q = rearrange(attn.q_proj(normed), "b t (h d) -> b h t d", d=hd)  # (B, H, T, hd)
    k = rearrange(attn.k_proj(normed), "b t (h d) -> b h t d", d=hd)  # (B, KV, T, hd)
    v = rearrange(attn.v_proj(normed), "b t (h d) -> b h t d", d=hd)
    if hasattr(attn, "q_norm"):  # Gemma 3 normalizes queries and keys per head
        q, k = attn.q_norm(q), attn.k_norm(k)
    return q, k, v


def joint_layer(
    streams: list[tuple[JointLayer, torch.Tensor, torch.Tensor | None]],
    bias: torch.Tensor,
    cos: torch.Tensor,
    sin: torch.Tensor,
    cached: tuple[torch.Tensor, torch.Tensor] | None,
) -> tuple[list[torch.Tensor], tuple[torch.Tensor, torch.Tensor]]:
    """Run one layer over the present streams [(layer, x (B, T_i, D_i), cond)].

    bias: (B, 1, sum T_i, P + sum T_i) additive mask, P = cached length (0 without a cache).
    cos, sin: (B, sum T_i, hd). Returns the new hidden states and this layer's (k, v) over
    the cached keys and the streams' keys, for a KV cache.
    """
    normed_gates = [layer.attention_input(x, cond) for layer, x, cond in streams]
    qkvs = [
        _project_qkv(layer, n) for (layer, _, _), (n, _) in zip(streams, normed_gates, strict=True)
    ]
    q = torch.cat([t[0] for t in qkvs], dim=2)  # (B, H, T, hd)
    k = torch.cat([t[1] for t in qkvs], dim=2)  # (B, KV, T, hd)
    v = torch.cat([t[2] for t in qkvs], dim=2)
    q, k = apply_rotary_pos_emb(q, k, cos, sin)
    if cached is not None:
        k = torch.cat([cached[0], k], dim=2)  # (B, KV, P + T, hd)
        v = torch.cat([cached[1], v], dim=2)
    # Gemma scales by head_dim ** -0.5 (Gemma 3's query_pre_attn_scalar equals head_dim here).
    out = F.scaled_dot_product_attention(q, k, v, attn_mask=bias, enable_gqa=True)
    out = rearrange(out, "b h t d -> b t (h d)")  # (B, T, H * hd)
    lengths = [x.shape[1] for _, x, _ in streams]
    new_states = [
        layer.attention_output(x, part, gate, cond)
        for (layer, x, cond), part, (_, gate) in zip(
            streams, out.split(lengths, dim=1), normed_gates, strict=True
        )
    ]
    return new_states, (k, v)


def mask_to_bias(mask: torch.Tensor, dtype: torch.dtype) -> torch.Tensor:
    """(B, Tq, Tk) bool -> (B, 1, Tq, Tk) additive bias: 0 where allowed, MASKED_LOGIT else."""
    bias = torch.zeros(mask.shape, dtype=dtype, device=mask.device)
    return bias.masked_fill(~mask, MASKED_LOGIT)[:, None]
