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
from torch import nn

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


def rotary_for_heads(
    positions: torch.Tensor, head_dim: int, theta: float, dtype: torch.dtype
) -> tuple[torch.Tensor, torch.Tensor]:
    """(B, T) positions -> the (cos, signed sin) tables `apply_rotary` takes, (B, 1, T, hd)."""
    cos, sin = rotary_tables(positions, head_dim, theta, dtype)
    return cos[:, None], signed_sin(sin)[:, None]


def signed_sin(sin: torch.Tensor) -> torch.Tensor:
    """(..., hd) sin table -> the table `apply_rotary` takes: the first half negated."""
    first, second = sin.chunk(2, dim=-1)
    return torch.cat((-first, second), dim=-1)


def apply_rotary(x: torch.Tensor, cos: torch.Tensor, sin_signed: torch.Tensor) -> torch.Tensor:
    """RoPE of (B, heads, T, hd) `x` with (B, 1, T, hd) tables (`sin_signed = signed_sin(sin)`).

    x * cos + rotate_half(x) * sin, as `transformers`' apply_rotary_pos_emb computes it
    (rotate_half(x) * sin = roll(x) * signed sin exactly), in three kernels instead of six:
    this runs in every layer of every denoising step.
    """
    return torch.addcmul(x * cos, x.roll(x.shape[-1] // 2, dims=-1), sin_signed)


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


def split_heads(x: torch.Tensor, head_dim: int) -> torch.Tensor:
    """(B, T, heads * hd) -> (B, heads, T, hd), a view (einops costs more per call here)."""
    batch, length, _ = x.shape
    return x.view(batch, length, -1, head_dim).transpose(1, 2)


def merge_heads(x: torch.Tensor) -> torch.Tensor:
    """(B, heads, T, hd) -> (B, T, heads * hd)."""
    batch, _, length, _ = x.shape
    return x.transpose(1, 2).reshape(batch, length, -1)


def project_kv(layer: Any, normed: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """(B, T, D) normed input -> k, v (B, KV, T, hd) before RoPE."""
    attn: Any = layer.self_attn
    k = split_heads(attn.k_proj(normed), attn.head_dim)  # (B, KV, T, hd)
    v = split_heads(attn.v_proj(normed), attn.head_dim)
    if hasattr(attn, "k_norm"):  # Gemma 3 normalizes keys (and queries) per head
        k = attn.k_norm(k)
    return k, v


def project_q(layer: Any, normed: torch.Tensor) -> torch.Tensor:
    """(B, T, D) normed input -> q (B, H, T, hd) before RoPE."""
    attn: Any = layer.self_attn
    q = split_heads(attn.q_proj(normed), attn.head_dim)  # (B, H, T, hd)
    return attn.q_norm(q) if hasattr(attn, "q_norm") else q


def joint_layer(
    streams: list[tuple[JointLayer, torch.Tensor, torch.Tensor | None]],
    bias: torch.Tensor,
    cos: torch.Tensor,
    sin: torch.Tensor,
    cached: tuple[torch.Tensor, torch.Tensor] | None,
    keys_only: int = 0,
) -> tuple[list[torch.Tensor | None], tuple[torch.Tensor, torch.Tensor]]:
    """Run one layer over the present streams [(layer, x (B, T_i, D_i), cond)].

    bias: (B, 1, sum T_i, P + sum T_i) additive mask, P = cached length (0 without a cache),
    or (B, 1, 1, P + sum T_i), one row every query shares.
    cos, sin: (B, 1, sum T_i, hd), sin as `signed_sin` makes it. Returns the new hidden
    states and this layer's (k, v) over the cached keys and the streams' keys, for a KV
    cache.

    The first `keys_only` streams give only their keys and values: no queries, attention or
    MLP, and None for their new states. That is the last layer of a call whose prefix output
    nothing reads (a KV-cache fill; training, where only the action expert's output counts),
    and it leaves every other stream's output unchanged.
    """
    normed_gates = [layer.attention_input(x, cond) for layer, x, cond in streams]
    kvs = [
        project_kv(layer, n) for (layer, _, _), (n, _) in zip(streams, normed_gates, strict=True)
    ]
    k = apply_rotary(torch.cat([kv[0] for kv in kvs], dim=2), cos, sin)  # (B, KV, T, hd)
    v = torch.cat([kv[1] for kv in kvs], dim=2)
    if cached is not None:
        k = torch.cat([cached[0], k], dim=2)  # (B, KV, P + T, hd)
        v = torch.cat([cached[1], v], dim=2)
    new_states: list[torch.Tensor | None] = [None] * keys_only
    queried = streams[keys_only:]
    if not queried:
        return new_states, (k, v)
    first = sum(x.shape[1] for _, x, _ in streams[:keys_only])  # the first query's row
    q = torch.cat(
        [
            project_q(layer, n)
            for (layer, _, _), (n, _) in zip(queried, normed_gates[keys_only:], strict=True)
        ],
        dim=2,
    )  # (B, H, T - first, hd)
    q = apply_rotary(q, cos[:, :, first:], sin[:, :, first:])
    # Gemma scales by head_dim ** -0.5 (Gemma 3's query_pre_attn_scalar equals head_dim here).
    query_bias = bias if bias.shape[2] == 1 else bias[:, :, first:]  # a shared row broadcasts
    out = F.scaled_dot_product_attention(q, k, v, attn_mask=query_bias, enable_gqa=True)
    out = merge_heads(out)  # (B, T - first, H * hd)
    lengths = [x.shape[1] for _, x, _ in queried]
    new_states += [
        layer.attention_output(x, part, gate, cond)
        for (layer, x, cond), part, (_, gate) in zip(
            queried, out.split(lengths, dim=1), normed_gates[keys_only:], strict=True
        )
    ]
    return new_states, (k, v)


def mask_to_bias(mask: torch.Tensor, dtype: torch.dtype) -> torch.Tensor:
    """(B, Tq, Tk) bool -> (B, 1, Tq, Tk) additive bias: 0 where allowed, MASKED_LOGIT else."""
    bias = torch.zeros(mask.shape, dtype=dtype, device=mask.device)
    return bias.masked_fill(~mask, MASKED_LOGIT)[:, None]
